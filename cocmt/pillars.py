"""PointPillars encoder in plain torch: points -> pillars -> pseudo-image.

Each point gets 10 features (x, y, z, intensity, offsets to its pillar's point mean,
offsets to its pillar's centre), a shared Linear+BN+ReLU maps them to C channels, and
a max over the pillar's points gives the pillar feature, scattered into the BEV grid.
The max is taken with ``scatter_reduce`` straight into the grid, so no dense
(N, P, 10) tensor and no cap on the points per pillar P are needed: the result does
not depend on point order and no point is dropped at random.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

POINT_DIM = 4  # x, y, z, intensity
PILLAR_INPUT_DIM = 10


def collate_points(clouds: Sequence[Tensor | np.ndarray]) -> tuple[Tensor, Tensor, int]:
    """A list of (P_i, 4) clouds -> points (sum P_i, 4), batch_index (sum P_i,), B.

    The batch size is returned explicitly so an empty last cloud still counts.
    """
    tensors = [torch.as_tensor(c, dtype=torch.float32) for c in clouds]
    for t in tensors:
        if t.ndim != 2 or t.shape[1] != POINT_DIM:
            raise ValueError(f"a point cloud must be (P, {POINT_DIM}), got {tuple(t.shape)}")
    if not tensors:
        return torch.zeros(0, POINT_DIM), torch.zeros(0, dtype=torch.long), 0
    index = torch.cat([torch.full((len(t),), b, dtype=torch.long) for b, t in enumerate(tensors)])
    return torch.cat(tensors), index, len(tensors)


class PillarEncoder(nn.Module):
    """Points of B clouds -> BEV pseudo-image (B, C, H, W); row = y cell, column = x cell."""

    def __init__(self, *, range_xy_m: float, z_min_m: float, z_max_m: float, pillar_m: float,
                 channels: int = 64):
        super().__init__()
        self.range_xy_m = range_xy_m
        self.z_min_m, self.z_max_m = z_min_m, z_max_m
        self.pillar_m = pillar_m
        self.grid = round(2 * range_xy_m / pillar_m)
        self.channels = channels
        self.linear = nn.Linear(PILLAR_INPUT_DIM, channels, bias=False)
        self.norm = nn.BatchNorm1d(channels, eps=1e-3, momentum=0.01)

    def forward(self, points: Tensor, batch_index: Tensor, batch_size: int) -> Tensor:
        assert points.ndim == 2 and points.shape[1] == POINT_DIM, points.shape
        assert batch_index.shape == points.shape[:1], (batch_index.shape, points.shape)
        r, g = self.range_xy_m, self.grid
        x, y, z = points[:, 0], points[:, 1], points[:, 2]
        inside = ((x >= -r) & (x < r) & (y >= -r) & (y < r)
                  & (z >= self.z_min_m) & (z < self.z_max_m))
        points, batch_index = points[inside], batch_index[inside]
        ix = ((points[:, 0] + r) / self.pillar_m).long().clamp_(0, g - 1)
        iy = ((points[:, 1] + r) / self.pillar_m).long().clamp_(0, g - 1)
        cell = (batch_index * g + iy) * g + ix  # (M,) flat index into (B, H, W)
        cells = batch_size * g * g
        if len(points) == 0:  # BatchNorm cannot normalise zero points; an empty grid is the answer
            return points.new_zeros(batch_size, self.channels, g, g)

        # Per-pillar point mean, gathered back to the points.
        count = torch.zeros(cells, dtype=points.dtype).index_add_(0, cell, torch.ones_like(ix, dtype=points.dtype))
        xyz_sum = torch.zeros(cells, 3, dtype=points.dtype).index_add_(0, cell, points[:, :3])
        mean = xyz_sum[cell] / count[cell, None]
        centre = torch.stack([(ix.to(points.dtype) + 0.5) * self.pillar_m - r,
                              (iy.to(points.dtype) + 0.5) * self.pillar_m - r,
                              torch.full_like(points[:, 2], (self.z_min_m + self.z_max_m) / 2)], dim=1)
        feats = torch.cat([points, points[:, :3] - mean, points[:, :3] - centre], dim=1)  # (M, 10)

        feats = self._point_net(feats)  # (M, C), >= 0
        # Max over each pillar's points straight into the grid; empty cells stay 0, which is
        # also the max's identity here because the features are non-negative after ReLU.
        index = cell[:, None].expand(-1, self.channels)  # (M, C) view, no copy
        bev = feats.new_zeros(cells, self.channels).scatter_reduce_(0, index, feats, "amax")  # (B*H*W, C)
        # (B, H, W, C) viewed as (B, C, H, W): channels-last strides, which the convs take as is.
        return bev.view(batch_size, g, g, self.channels).permute(0, 3, 1, 2)

    def _point_net(self, feats: Tensor) -> Tensor:
        """Linear + BN + ReLU per point; in eval the BN is folded into the linear layer, which
        saves a pass over the (M, C) point features, the largest tensor of stage 1."""
        if self.training:
            return torch.relu_(self.norm(self.linear(feats)))
        n = self.norm
        scale = n.weight / torch.sqrt(n.running_var + n.eps)  # (C,)
        weight = self.linear.weight * scale[:, None]  # (C, 10)
        bias = n.bias - n.running_mean * scale
        return torch.relu_(torch.addmm(bias, feats, weight.T))
