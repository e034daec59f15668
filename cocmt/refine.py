"""Point refinement: each query re-reads the raw LiDAR points around its own box.

The decoder reads BEV tokens of 3.2 m (cpu preset), too coarse to place a box edge to
a few centimetres. This last stage of the detector takes each query's predicted box
(detached), gathers up to M points of its cloud inside that box grown by a margin, and
encodes them with a small PointNet (offsets to the box centre in the sensor's axes and
in the box's own frame, intensity), max-pooled. From the pooled feature, the point
count and the box's size an MLP predicts a residual in the box's frame (along, across,
up, log sizes, yaw) and a correction of the foreground logit: the two-stage refinement
of PointRCNN / PV-RCNN, on points instead of RoI grids. The refined boxes and scores
are the detector's last layer, so they are what an agent shares.

The shared query feature carries the refinement too: ``x' = x + f(pooled, residual)``,
read by a detection head (a copy of the decoder's last, see :meth:`PointRefiner.start_from`)
whose predictions are supervised as one more layer, so a co-head copied from it (stage
2's warm start) starts out reading the refined sizes from ``x'``. Every residual starts
at zero: at initialisation the refined boxes equal the decoder's. Point selection is
deterministic: among the points in the grown box, the M with the smallest fixed hash of
their index in the cloud.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from cocmt.heads import CODE_DIM, DetectionHead, codes_to_boxes, normalise_centres

# Point features: offsets to the box centre along the sensor's x, y, z (m), the offset
# in the box's own frame along its length and width (m), and the intensity.
POINT_FEATURES = 6
RESIDUAL = 7  # along, across, up (m), log l, log w, log h, yaw (rad)
_HASH = 2654435761  # Knuth's multiplicative hash: a fixed pseudo-random point order


def apply_residual(codes: Tensor, residual: Tensor) -> Tensor:
    """(..., 8) box codes moved by (..., 7) residuals in each box's own frame -> (..., 8)."""
    assert codes.shape[-1] == CODE_DIM and residual.shape[-1] == RESIDUAL, (codes.shape, residual.shape)
    boxes = codes_to_boxes(codes)
    cos, sin = boxes[..., 6].cos(), boxes[..., 6].sin()
    x = boxes[..., 0] + residual[..., 0] * cos - residual[..., 1] * sin
    y = boxes[..., 1] + residual[..., 0] * sin + residual[..., 1] * cos
    z = boxes[..., 2] + residual[..., 2]
    yaw = boxes[..., 6] + residual[..., 6]
    return torch.cat([torch.stack([x, y, z], -1), codes[..., 3:6] + residual[..., 3:6],
                      torch.stack([yaw.sin(), yaw.cos()], -1)], -1)


class PointRefiner(nn.Module):
    """Queries (B, Q, D), codes (B, Q, 8) and logits (B, Q, C) + the clouds' points ->
    x' (B, Q, D), the message head's codes and logits on x', the refined codes and logits."""

    def __init__(self, *, width: int, points: int, hidden: int, num_logits: int, range_xy_m: float,
                 z_min_m: float, z_max_m: float, softmax: bool, margin_m: float = 0.5,
                 ground_clearance_m: float = 0.2):
        super().__init__()
        self.points = points
        self.num_logits = num_logits
        self.margin_m = margin_m
        self.ground_clearance_m = ground_clearance_m
        self.range_kwargs = dict(range_xy_m=range_xy_m, z_min_m=z_min_m, z_max_m=z_max_m)
        self.encode = nn.Sequential(nn.Linear(POINT_FEATURES, hidden), nn.ReLU(inplace=True),
                                    nn.Linear(hidden, 2 * hidden), nn.ReLU(inplace=True))
        # Pooled feature, log(1 + points found), the box's log sizes -> residual, logit change.
        summary = 2 * hidden + 1 + 3
        self.residual = nn.Sequential(nn.Linear(summary, 4 * hidden), nn.ReLU(inplace=True),
                                      nn.Linear(4 * hidden, 4 * hidden), nn.ReLU(inplace=True),
                                      nn.Linear(4 * hidden, RESIDUAL + num_logits))
        self.update = nn.Sequential(nn.Linear(summary + RESIDUAL + width, width), nn.ReLU(inplace=True),
                                    nn.Linear(width, width))
        self.head = DetectionHead(width=width, hidden=hidden, num_logits=num_logits, softmax=softmax,
                                  **self.range_kwargs)

    def reset_extra_parameters(self, generator: torch.Generator) -> None:
        """Every residual starts at zero: refined boxes = decoder boxes, x' = x."""
        with torch.no_grad():
            for layer in (self.residual[-1], self.update[-1]):
                layer.weight.zero_()
                layer.bias.zero_()

    @torch.no_grad()
    def start_from(self, head: DetectionHead) -> None:
        """The message head <- ``head`` (the decoder's last) with zero centre offsets."""
        self.head.load_state_dict(head.state_dict())
        self.head.zero_centre_offsets()

    def forward(self, x: Tensor, codes: Tensor, logits: Tensor, points: Tensor,
                batch_index: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        b, q, d = x.shape
        assert codes.shape == (b, q, CODE_DIM) and logits.shape == (b, q, self.num_logits), (codes.shape, x.shape)
        codes, logits = codes.detach(), logits.detach()
        feats, found = self.gather(codes, points, batch_index)  # (B, Q, M, 6), (B, Q, M) True = a point
        encoded = self.encode(feats)  # (B, Q, M, 2h)
        encoded = encoded.masked_fill(~found[..., None], float("-inf")).amax(2)  # (B, Q, 2h)
        count = found.sum(2, keepdim=True)  # (B, Q, 1)
        encoded = torch.where(count > 0, encoded, torch.zeros_like(encoded))  # no point: zeros
        summary = torch.cat([encoded, torch.log1p(count.to(x.dtype)), codes[..., 3:6]], dim=-1)  # (B, Q, S)
        out = self.residual(summary)  # (B, Q, 7 + C)
        residual = out[..., :RESIDUAL]
        refined_codes = apply_residual(codes, residual)
        refined_logits = logits + out[..., RESIDUAL:]
        x = x + self.update(torch.cat([summary, residual, x], dim=-1))
        reference = normalise_centres(refined_codes[..., :3].detach(), **self.range_kwargs)  # (B, Q, 3)
        message_codes, message_logits = self.head(x, reference)
        return x, message_codes, message_logits, refined_codes, refined_logits

    @torch.no_grad()
    def gather(self, codes: Tensor, points: Tensor, batch_index: Tensor) -> tuple[Tensor, Tensor]:
        """Up to M points per box: features (B, Q, M, 6) and (B, Q, M) True where a point was found."""
        b, q, _ = codes.shape
        m = self.points
        boxes = codes_to_boxes(codes)  # (B, Q, 7)
        feats = codes.new_zeros(b, q, m, POINT_FEATURES)
        found = torch.zeros(b, q, m, dtype=torch.bool, device=codes.device)
        for i in range(b):
            cloud_index = (batch_index == i).nonzero()[:, 0]  # (P,) rows of this cloud in ``points``
            if len(cloud_index) == 0:
                continue
            box = boxes[i]  # (Q, 7)
            cloud = points[cloud_index]  # (P, 4)
            candidate, in_window = _candidates(cloud[:, :2], box, self.margin_m)  # (Q, L)
            if candidate.shape[1] == 0:
                continue
            near = cloud[candidate]  # (Q, L, 4)
            offset = near[..., :3] - box[:, None, :3]  # (Q, L, 3) sensor axes
            cos, sin = box[:, 6:7].cos(), box[:, 6:7].sin()  # (Q, 1)
            along = offset[..., 0] * cos + offset[..., 1] * sin  # (Q, L) box frame
            across = -offset[..., 0] * sin + offset[..., 1] * cos
            half = box[:, None, 3:6] / 2  # (Q, 1, 3)
            # The box grown by the margin in length, width and upwards; downwards it stops
            # above the ground its wheels stand on, whose points say nothing of its size.
            inside = (in_window & (along.abs() <= half[..., 0] + self.margin_m)
                      & (across.abs() <= half[..., 1] + self.margin_m)
                      & (offset[..., 2] >= self.ground_clearance_m - half[..., 2])
                      & (offset[..., 2] <= half[..., 2] + self.margin_m))  # (Q, L)
            key = torch.where(inside, (candidate * _HASH) % (2 ** 32), 2 ** 32)  # (Q, L), outside last
            k = min(m, candidate.shape[1])
            picked = key.topk(k, dim=1, largest=False).indices  # (Q, k) columns of L
            take = lambda t: torch.gather(t, 1, picked)  # noqa: E731 - (Q, L) -> (Q, k)
            feats[i, :, :k] = torch.stack([take(offset[..., 0]), take(offset[..., 1]), take(offset[..., 2]),
                                           take(along), take(across), take(near[..., 3])], dim=-1)
            found[i, :, :k] = take(inside)
        return feats * found[..., None], found


# Candidate search: points binned in 0.8 m cells; each box looks only at the cells of
# its bounding square, whose reach is capped (a bus is 12 m: 6.5 m with the margin).
# A square holding more than _MAX_CANDIDATES points (dense ground near the sensor) is
# read at evenly spaced slots of its cell-sorted points.
_CELL_M = 0.8
_MAX_REACH_M = 8.0
_MAX_CANDIDATES = 1024


def _candidates(xy: Tensor, boxes: Tensor, margin_m: float) -> tuple[Tensor, Tensor]:
    """Indices (Q, L) of the points of ``xy`` (P, 2) in each box's bounding square, padded;
    and (Q, L) True where a slot holds one (False: padding, pointing at point 0)."""
    q = len(boxes)
    low = xy.min(0).values  # (2,)
    cells = ((xy - low) / _CELL_M).long()  # (P, 2) column (x), row (y)
    nx, ny = int(cells[:, 0].max()) + 1, int(cells[:, 1].max()) + 1
    cell_id = cells[:, 1] * nx + cells[:, 0]  # (P,)
    sorted_id, order = cell_id.sort()
    count = torch.bincount(sorted_id, minlength=nx * ny)  # (cells,)
    start = count.cumsum(0) - count  # first sorted slot of each cell
    reach = (boxes[:, 3:5].norm(dim=1) / 2 + margin_m).clamp_max(_MAX_REACH_M)  # (Q,)
    first = ((boxes[:, :2] - reach[:, None] - low) / _CELL_M).floor().long()  # (Q, 2)
    last = ((boxes[:, :2] + reach[:, None] - low) / _CELL_M).floor().long()
    w = int((last - first).max()) + 1
    steps = torch.arange(w, device=xy.device)
    cx = first[:, 0:1] + steps  # (Q, W)
    cy = first[:, 1:2] + steps
    ok_x = (cx >= 0) & (cx < nx) & (cx <= last[:, 0:1])
    ok_y = (cy >= 0) & (cy < ny) & (cy <= last[:, 1:2])
    ids = (cy.clamp(0, ny - 1)[:, :, None] * nx + cx.clamp(0, nx - 1)[:, None, :]).flatten(1)  # (Q, W*W)
    ok = (ok_y[:, :, None] & ok_x[:, None, :]).flatten(1)
    n = torch.where(ok, count[ids], 0)  # (Q, W*W) points per window cell
    end = n.cumsum(1)  # (Q, W*W)
    total = end[:, -1]  # (Q,)
    length = min(int(total.max()), _MAX_CANDIDATES)
    slot = torch.arange(length, device=xy.device).expand(q, -1)  # (Q, L)
    crowded = total[:, None] > length
    slot = torch.where(crowded, slot * total[:, None] // max(length, 1), slot).contiguous()
    cell = torch.searchsorted(end, slot, right=True).clamp_max(end.shape[1] - 1)  # (Q, L) window cell
    within = slot - (torch.gather(end, 1, cell) - torch.gather(n, 1, cell))
    sorted_slot = torch.gather(start[ids], 1, cell) + within
    filled = slot < total[:, None]
    index = order[torch.where(filled, sorted_slot, 0).clamp_max(len(order) - 1)]
    return torch.where(filled, index, 0), filled


def build_refiner(*, width: int, points: int, hidden: int, num_logits: int, range_xy_m: float,
                  z_min_m: float, z_max_m: float, softmax: bool) -> PointRefiner:
    return PointRefiner(width=width, points=points, hidden=hidden, num_logits=num_logits,
                        range_xy_m=range_xy_m, z_min_m=z_min_m, z_max_m=z_max_m, softmax=softmax)
