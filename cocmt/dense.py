"""The centre head on the BEV tokens: a heatmap and a box per token (CenterPoint style).

With ``query_init = "heatmap"`` the detector's queries start from this head: the top
heatmap peaks pick the tokens, and each picked token's own box centre (its cell
centre plus a learned offset, and a height) becomes the query's reference point, so
the decoder refines a box that is already near its object instead of a 3.2 m cell
centre. Every token is supervised densely (its heat, and the box of the vehicle whose
centre falls in it), which converges far faster than the decoder's one matched query
per vehicle. Box codes are those of :mod:`cocmt.heads`: (x, y, z, log l, log w, log h,
sin yaw, cos yaw), centres in metres of the sensor frame.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from cocmt.heads import CLASS_BIAS_INIT, CODE_DIM
from cocmt.position import bev_cell_centres

# Where a token's box starts: on its cell centre, 1 m below the sensor (car centres lie
# ~1.05 m below a roof LiDAR), the size of a car, facing +x. A prior, like the class bias.
_PRIOR = (0.0, 0.0, -1.0, math.log(4.5), math.log(1.9), math.log(1.6), 0.0, 1.0)


class CentreHead(nn.Module):
    """Tokens (B, T, D) on a side x side grid -> heat logits (B, side, side), box codes (B, side, side, 8)."""

    def __init__(self, *, width: int, hidden: int, side: int, range_xy_m: float):
        super().__init__()
        self.side = side
        self.cell_m = 2.0 * range_xy_m / side
        self.heat = nn.Sequential(nn.Linear(width, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 1))
        self.box = nn.Sequential(nn.Linear(width, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, CODE_DIM))
        xy = bev_cell_centres(side, side) * (2.0 * range_xy_m) - range_xy_m  # metres, token order
        self.register_buffer("cell_xy", xy.view(side, side, 2), persistent=False)  # (side, side, 2)

    def reset_extra_parameters(self, generator: torch.Generator) -> None:
        """Heat starts at p = 0.1 everywhere, every token's box at the prior."""
        with torch.no_grad():
            self.heat[-1].bias.fill_(CLASS_BIAS_INIT)
            self.box[-1].weight.zero_()
            self.box[-1].bias.copy_(torch.tensor(_PRIOR))

    def forward(self, memory: Tensor) -> tuple[Tensor, Tensor]:
        b, t, _ = memory.shape
        assert t == self.side ** 2, (memory.shape, self.side)
        heat = self.heat(memory).view(b, self.side, self.side)
        raw = self.box(memory).view(b, self.side, self.side, CODE_DIM)
        xy = self.cell_xy + raw[..., :2] * self.cell_m  # offsets in cells from the cell centre
        return heat, torch.cat([xy, raw[..., 2:]], dim=-1)


def centre_cells(boxes: Tensor, side: int, range_xy_m: float) -> tuple[Tensor, Tensor, Tensor]:
    """(M, 7) boxes -> the (row, column) of the cell holding each centre, and which lie on the grid."""
    cell = 2.0 * range_xy_m / side
    ix = torch.floor((boxes[:, 0] + range_xy_m) / cell).long()
    iy = torch.floor((boxes[:, 1] + range_xy_m) / cell).long()
    inside = (ix >= 0) & (ix < side) & (iy >= 0) & (iy < side)
    return iy, ix, inside
