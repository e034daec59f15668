"""PointPillars encoder in plain torch: points -> pillars -> pseudo-image.

Each point gets 10 features (x, y, z, intensity, offsets to its pillar's point mean,
offsets to its pillar's centre), a shared Linear+BN+ReLU maps them to C channels, and
a max over the pillar's points gives the pillar feature, scattered into the BEV grid.
The max is taken with ``scatter_reduce`` straight into the grid, so no dense
(N, P, 10) tensor and no cap on the points per pillar P are needed: the result does
not depend on point order and no point is dropped at random. In eval mode the same
function is evaluated in a cheaper order (see ``_eval_forward``).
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

        count = points.new_zeros(cells).index_add_(0, cell, torch.ones_like(ix, dtype=points.dtype))
        mean = points.new_zeros(cells, 3).index_add_(0, cell, points[:, :3])
        mean = mean / count.clamp_min(1.0)[:, None]  # (B*H*W, 3) per-pillar point mean
        if self.training:
            return self._train_forward(points, cell, ix, iy, mean, batch_size)
        return self._eval_forward(points, cell, mean, batch_size)

    def _cell_centres(self, dtype: torch.dtype, device: torch.device) -> Tensor:
        """(H*W, 3) pillar centres in metres, row-major (y, x)."""
        r, g = self.range_xy_m, self.grid
        c = (torch.arange(g, dtype=dtype, device=device) + 0.5) * self.pillar_m - r
        cy, cx = torch.meshgrid(c, c, indexing="ij")
        cz = torch.full_like(cx, (self.z_min_m + self.z_max_m) / 2)
        return torch.stack([cx, cy, cz], dim=-1).view(g * g, 3)

    def _to_grid(self, bev: Tensor, batch_size: int) -> Tensor:
        # (B, H, W, C) viewed as (B, C, H, W): channels-last strides, which the convs take as is.
        g = self.grid
        return bev.view(batch_size, g, g, self.channels).permute(0, 3, 1, 2)

    def _train_forward(self, points: Tensor, cell: Tensor, ix: Tensor, iy: Tensor, mean: Tensor,
                       batch_size: int) -> Tensor:
        """The textbook path: 10 features per point, Linear + BN (batch statistics) + ReLU, max."""
        r = self.range_xy_m
        centre = torch.stack([(ix.to(points.dtype) + 0.5) * self.pillar_m - r,
                              (iy.to(points.dtype) + 0.5) * self.pillar_m - r,
                              torch.full_like(points[:, 2], (self.z_min_m + self.z_max_m) / 2)], dim=1)
        xyz = points[:, :3]
        feats = torch.cat([points, xyz - mean[cell], xyz - centre], dim=1)  # (M, 10)
        feats = torch.relu_(self.norm(self.linear(feats)))  # (M, C), >= 0
        # Max over each pillar's points straight into the grid; empty cells stay 0, which is
        # also the max's identity here because the features are non-negative after ReLU.
        index = cell[:, None].expand(-1, self.channels)  # (M, C) view, no copy
        bev = feats.new_zeros(len(mean), self.channels).scatter_reduce_(0, index, feats, "amax")
        return self._to_grid(bev, batch_size)

    def _eval_forward(self, points: Tensor, cell: Tensor, mean: Tensor, batch_size: int) -> Tensor:
        """The same function, reordered for speed once BN is a fixed affine map.

        With BN folded into the linear layer, W f = W_p xyz + w_i i - W_m mean - W_c centre,
        and the last two terms are constant within a pillar. Since ReLU and adding a
        per-pillar constant are monotonic, max_i relu(a_i + c) = relu(max_i a_i + c): only a
        4 -> C product is computed per point, and the pillar terms once per occupied cell. An empty
        cell holds no point: it is 0, as in the textbook path.
        """
        n = self.norm
        scale = n.weight / torch.sqrt(n.running_var + n.eps)  # (C,)
        w = self.linear.weight * scale[:, None]  # (C, 10): [xyz, i, xyz - mean, xyz - centre]
        bias = n.bias - n.running_mean * scale
        w_point = torch.cat([w[:, 0:3] + w[:, 4:7] + w[:, 7:10], w[:, 3:4]], dim=1)  # (C, 4)
        point_term = points @ w_point.T  # (M, C)
        # Only the pillars that hold points are computed; the rest of the grid stays 0.
        occupied = torch.zeros(len(mean), dtype=torch.bool, device=cell.device).index_fill_(0, cell, True)
        pillars = occupied.nonzero()[:, 0]  # (N,) grid cells with points
        compact = cell.new_zeros(len(mean))
        compact[pillars] = torch.arange(len(pillars), device=cell.device)
        index = compact[cell][:, None].expand(-1, self.channels)  # (M, C) view, no copy
        best = point_term.new_full((len(pillars), self.channels), float("-inf"))
        best = best.scatter_reduce_(0, index, point_term, "amax")  # (N, C)
        centres = self._cell_centres(points.dtype, points.device).repeat(batch_size, 1)[pillars]  # (N, 3)
        cell_term = bias - mean[pillars] @ w[:, 4:7].T - centres @ w[:, 7:10].T  # (N, C)
        bev = point_term.new_zeros(len(mean), self.channels)
        bev[pillars] = torch.relu_(best.add_(cell_term))
        return self._to_grid(bev, batch_size)
