"""EQFormer: masked self-attention over the fused query sequence, with co-heads per layer.

Post-norm encoder layers (masked self-attention, norm, FFN, norm), no positional
encoding: position enters through MLN and through the reference points the co-heads
decode against. The mask is built once from the stage-1 predictions and used by every
layer; every layer's output goes to its own co-head (synergistic deep supervision).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from cocmt.decoder import FeedForward, MultiHeadAttention
from cocmt.heads import build_heads
from cocmt.masks import attention_mask


@dataclass(frozen=True)
class EQFormerOutput:
    """``layer_features`` (layers, B, S, D); ``layer_codes`` (layers, B, S, 8, metres, ego frame);
    ``layer_logits`` (layers, B, S, C); ``blocked`` (B, S, S) the attention mask used."""

    layer_features: Tensor
    layer_codes: Tensor
    layer_logits: Tensor
    blocked: Tensor


class EncoderLayer(nn.Module):
    def __init__(self, width: int, heads: int, ffn_dim: int, dropout: float, attention_dropout: float):
        super().__init__()
        self.attn = MultiHeadAttention(width, heads, attention_dropout)
        self.ffn = FeedForward(width, ffn_dim, dropout)
        self.norm1, self.norm2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, blocked: Tensor) -> Tensor:
        x = self.norm1(x + self.drop(self.attn(x, x, x, blocked)))
        return self.norm2(x + self.drop(self.ffn(x)))


class EQFormer(nn.Module):
    def __init__(self, *, width: int = 256, heads: int = 8, ffn_dim: int = 1024, dropout: float = 0.1,
                 attention_dropout: float = 0.1,
                 layers: int = 3, head_hidden: int = 64, num_logits: int = 2, range_xy_m: float,
                 z_min_m: float, z_max_m: float, softmax: bool = True, tau_m: float | None = 10.0,
                 theta: float | None = 0.2, use_validity: bool = True, isolated: bool = False):
        super().__init__()
        self.layers = nn.ModuleList(EncoderLayer(width, heads, ffn_dim, dropout, attention_dropout)
                                    for _ in range(layers))
        self.heads = build_heads(layers, width=width, hidden=head_hidden, num_logits=num_logits,
                                 range_xy_m=range_xy_m, z_min_m=z_min_m, z_max_m=z_max_m, softmax=softmax)
        self.tau_m, self.theta, self.use_validity = tau_m, theta, use_validity
        self.isolated = isolated  # no slot attends to another (the "no EQFormer" ablation)

    def forward(self, queries: Tensor, reference: Tensor, valid: Tensor, centres: Tensor,
                scores: Tensor, prior_codes: Tensor | None = None,
                prior_logits: Tensor | None = None,
                last_prior: Callable[[Tensor], tuple[Tensor, Tensor]] | None = None) -> EQFormerOutput:
        """queries (B, S, D); reference (B, S, 3) in [0, 1]; valid (B, S); centres (B, S, 3) metres;
        scores (B, S): the aligned stage-1 predictions the masks are built from. With
        ``prior_codes`` (B, S, 8) and ``prior_logits`` (B, S, C), every co-head predicts
        residuals on them (see :class:`cocmt.heads.DetectionHead`). ``last_prior`` maps the
        last layer's features to the reference points and prior codes its co-head reads
        instead (``cocmt.viewmerge``)."""
        b, s, _ = queries.shape
        assert reference.shape == (b, s, 3) and centres.shape == (b, s, 3), (reference.shape, centres.shape)
        assert valid.shape == (b, s) and scores.shape == (b, s), (valid.shape, scores.shape)
        blocked = attention_mask(valid, centres.detach(), scores.detach(), tau_m=self.tau_m,
                                 theta=self.theta, use_validity=self.use_validity,
                                 isolated=self.isolated)  # (B, S, S)
        x = queries
        features, codes, logits = [], [], []
        for i, (layer, head) in enumerate(zip(self.layers, self.heads)):
            x = layer(x, blocked)
            if last_prior is not None and i == len(self.layers) - 1:
                reference, prior_codes = last_prior(x)
            c, l = head(x, reference, prior_codes, prior_logits)
            features.append(x)
            codes.append(c)
            logits.append(l)
        return EQFormerOutput(torch.stack(features), torch.stack(codes), torch.stack(logits), blocked)
