"""Position encoding of BEV tokens and of query reference points (CMT style).

A normalised position u in [0, 1] becomes p = 2*pi*u, divided per channel i by
1 + 2*floor(i/2)/F (F = 256 per axis), sin on even and cos on odd channels; the y and x
parts are concatenated (2F = 512) and an MLP 512 -> D -> D maps them to width D. The
same MLP embeds the BEV cell centres and the queries' reference x, y, so a query and the
token under it get matching position codes.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def sine_embed(xy: Tensor, num_feats: int = 256) -> Tensor:
    """(..., 2) positions (x, y) in [0, 1] -> (..., 2 * num_feats), y part first."""
    assert xy.shape[-1] == 2, xy.shape
    i = torch.arange(num_feats, dtype=xy.dtype, device=xy.device)
    dim_t = 1.0 + 2.0 * torch.div(i, 2, rounding_mode="floor") / num_feats  # (F,)
    p = 2.0 * math.pi * xy[..., None] / dim_t  # (..., 2, F)
    emb = torch.where(i % 2 == 0, p.sin(), p.cos())  # sin on even, cos on odd channels
    return torch.cat([emb[..., 1, :], emb[..., 0, :]], dim=-1)  # (..., 2F): (y, x)


def bev_cell_centres(height: int, width: int) -> Tensor:
    """Normalised (x, y) centres of an H x W grid in row-major token order -> (H*W, 2)."""
    ys = (torch.arange(height, dtype=torch.float32) + 0.5) / height
    xs = (torch.arange(width, dtype=torch.float32) + 0.5) / width
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")  # (H, W) each
    return torch.stack([gx, gy], dim=-1).reshape(height * width, 2)


class PositionEmbedding(nn.Module):
    """(..., 2) normalised x, y -> (..., D)."""

    def __init__(self, width: int = 256, num_feats: int = 256):
        super().__init__()
        self.num_feats = num_feats
        self.mlp = nn.Sequential(nn.Linear(2 * num_feats, width), nn.ReLU(inplace=True),
                                 nn.Linear(width, width))

    def forward(self, xy: Tensor) -> Tensor:
        return self.mlp(sine_embed(xy, self.num_feats))
