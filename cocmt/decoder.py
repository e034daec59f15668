"""Transformer decoder of stage 1 (CMT): queries attend to themselves, then to BEV tokens.

Post-norm layers (self-attn, norm, cross-attn, norm, FFN, norm) as in the reference.
Positions are added to queries and keys, never to values. The attention module is
shared with the EQFormer; its ``blocked`` mask follows the project's convention,
True = blocked, and is inverted once here for ``scaled_dot_product_attention``, whose
boolean masks mean True = attend.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class MultiHeadAttention(nn.Module):
    """Multi-head attention on (B, S, D) with an optional (B, Sq, Sk) blocked mask."""

    def __init__(self, width: int, heads: int, dropout: float = 0.0):
        super().__init__()
        assert width % heads == 0, (width, heads)
        self.heads = heads
        self.dropout = dropout
        self.q_proj = nn.Linear(width, width)
        self.k_proj = nn.Linear(width, width)
        self.v_proj = nn.Linear(width, width)
        self.out_proj = nn.Linear(width, width)

    def forward(self, query: Tensor, key: Tensor, value: Tensor, blocked: Tensor | None = None) -> Tensor:
        b, sq, d = query.shape
        sk = key.shape[1]
        h = self.heads
        q = self.q_proj(query).view(b, sq, h, d // h).transpose(1, 2)  # (B, h, Sq, D/h)
        k = self.k_proj(key).view(key.shape[0], sk, h, d // h).transpose(1, 2)  # (B, h, Sk, D/h)
        v = self.v_proj(value).view(value.shape[0], sk, h, d // h).transpose(1, 2)  # (B, h, Sk, D/h)
        allowed = None
        if blocked is not None:
            assert blocked.shape == (b, sq, sk) and blocked.dtype == torch.bool, blocked.shape
            allowed = ~blocked[:, None]  # (B, 1, Sq, Sk), True = attend
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed,
                                             dropout_p=self.dropout if self.training else 0.0)
        return self.out_proj(out.transpose(1, 2).reshape(b, sq, d))  # (B, Sq, D)


class FeedForward(nn.Module):
    def __init__(self, width: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(width, ffn_dim), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                 nn.Linear(ffn_dim, width))

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class DecoderLayer(nn.Module):
    def __init__(self, width: int, heads: int, ffn_dim: int, dropout: float, attention_dropout: float):
        super().__init__()
        self.self_attn = MultiHeadAttention(width, heads, attention_dropout)
        self.cross_attn = MultiHeadAttention(width, heads, attention_dropout)
        self.ffn = FeedForward(width, ffn_dim, dropout)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(width), nn.LayerNorm(width), nn.LayerNorm(width)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, query_pos: Tensor, memory: Tensor, memory_pos: Tensor) -> Tensor:
        q = x + query_pos
        x = self.norm1(x + self.drop(self.self_attn(q, q, x)))
        x = self.norm2(x + self.drop(self.cross_attn(x + query_pos, memory + memory_pos, memory)))
        return self.norm3(x + self.drop(self.ffn(x)))


class TransformerDecoder(nn.Module):
    """Queries (B, Q, D) + BEV tokens (B, T, D) -> every layer's queries (layers, B, Q, D)."""

    def __init__(self, *, width: int = 256, heads: int = 8, ffn_dim: int = 1024,
                 dropout: float = 0.1, attention_dropout: float = 0.1, layers: int = 6):
        super().__init__()
        self.layers = nn.ModuleList(DecoderLayer(width, heads, ffn_dim, dropout, attention_dropout)
                                    for _ in range(layers))

    def forward(self, x: Tensor, query_pos: Tensor, memory: Tensor, memory_pos: Tensor) -> list[Tensor]:
        assert x.shape == query_pos.shape and memory.shape == memory_pos.shape, (x.shape, memory.shape)
        outs = []
        for layer in self.layers:
            x = layer(x, query_pos, memory, memory_pos)
            outs.append(x)
        return outs
