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
        """Up to M points per box: features (B, Q, M, 6) and (B, Q, M) True where a point was found.

        Every box of every cloud at once, on a flat list of (box, point) candidates
        (:func:`_candidates`); a box's slots hold its picks in ascending hash order.
        """
        b, q, _ = codes.shape
        m = self.points
        boxes = codes_to_boxes(codes).reshape(b * q, 7)  # box n is cloud n // Q
        feats = codes.new_zeros(b * q, m, POINT_FEATURES)
        found = torch.zeros(b * q, m, dtype=torch.bool, device=codes.device)
        if len(batch_index) > 1 and bool((batch_index[1:] < batch_index[:-1]).any()):
            # Clouds as contiguous blocks of rows in their given order (a stable sort).
            by_cloud = torch.sort(batch_index, stable=True).indices
            points, batch_index = points[by_cloud], batch_index[by_cloud]
        sizes = torch.bincount(batch_index, minlength=b)
        box_of, row = _candidates(points[:, :2], sizes.tolist(), boxes.view(b, q, 7), self.margin_m)
        if len(row) == 0:
            return feats.view(b, q, m, POINT_FEATURES), found.view(b, q, m)
        # Per box: centre, half sizes, cos and sin of its yaw; then one row per candidate.
        box = torch.cat([boxes[:, :3], boxes[:, 3:6] / 2, boxes[:, 6:7].cos(), boxes[:, 6:7].sin()], 1)
        box = box.index_select(0, box_of)  # (S, 8)
        near = points.index_select(0, row)  # (S, 4)
        offset = near[:, :3] - box[:, :3]  # (S, 3) sensor axes
        cos, sin = box[:, 6], box[:, 7]
        along = offset[:, 0] * cos + offset[:, 1] * sin  # (S,) box frame
        across = -offset[:, 0] * sin + offset[:, 1] * cos
        # The box grown by the margin in length, width and upwards; downwards it stops
        # above the ground its wheels stand on, whose points say nothing of its size.
        inside = ((along.abs() <= box[:, 3] + self.margin_m)
                  & (across.abs() <= box[:, 4] + self.margin_m)
                  & (offset[:, 2] >= self.ground_clearance_m - box[:, 5])
                  & (offset[:, 2] <= box[:, 5] + self.margin_m)).nonzero()[:, 0]  # (I,)
        box_of, row = box_of[inside], row[inside]
        first_row = sizes.cumsum(0) - sizes  # (B,) a point's number in its cloud: row - first
        key = ((row - first_row[box_of // q]) * _HASH) % (2 ** 32)  # distinct within a cloud
        order = torch.sort(box_of * 2 ** 32 + key).indices  # by box, then by hash
        box_of, inside = box_of[order], inside[order]
        per_box = torch.bincount(box_of, minlength=b * q)
        rank = torch.arange(len(box_of), device=codes.device) - (per_box.cumsum(0) - per_box)[box_of]
        keep = (rank < m).nonzero()[:, 0]
        box_of, rank, pick = box_of[keep], rank[keep], inside[keep]
        feats[box_of, rank] = torch.stack([offset[pick, 0], offset[pick, 1], offset[pick, 2],
                                           along[pick], across[pick], near[pick, 3]], dim=-1)
        found[box_of, rank] = True
        return feats.view(b, q, m, POINT_FEATURES), found.view(b, q, m)


# Candidate search: each cloud's points binned in 0.8 m cells from its own lowest x and
# y; each box looks only at the cells of its bounding square, whose reach is capped (a
# bus is 12 m: 6.5 m with the margin). A square holding more than _MAX_CANDIDATES
# points (dense ground near the sensor) is read at evenly spaced slots of its
# cell-sorted points (cells row-major, a cell's points in cloud order).
_CELL_M = 0.8
_MAX_REACH_M = 8.0
_MAX_CANDIDATES = 1024


def _candidates(xy: Tensor, sizes: list[int], boxes: Tensor, margin_m: float) -> tuple[Tensor, Tensor]:
    """Flat candidates (S,) x 2: the box (row of ``boxes.view(-1, 7)``) and the point (row
    of ``xy``) of each, for every cloud's boxes ``boxes`` (B, Q, 7) over the points ``xy``
    (P, 2) of B clouds in consecutive blocks of ``sizes`` rows. Each box's candidates are
    its bounding square's points, or ``_MAX_CANDIDATES`` evenly spaced of them."""
    b, q, _ = boxes.shape
    device = xy.device
    low = xy.new_zeros(b, 2)
    extent = torch.ones(b, 2, dtype=torch.long, device=device)  # each cloud's nx, ny
    cells = torch.empty(len(xy), 2, dtype=torch.long, device=device)  # column (x), row (y)
    row0 = 0
    for i, size in enumerate(sizes):
        if size:
            part = xy[row0:row0 + size]
            low[i] = part.min(0).values
            cells[row0:row0 + size] = ((part - low[i]) / _CELL_M).long()
            extent[i] = cells[row0:row0 + size].max(0).values + 1
        row0 += size
    nx, ny = int(extent[:, 0].max()), int(extent[:, 1].max())
    cloud = torch.arange(b, device=device).repeat_interleave(torch.tensor(sizes, device=device))
    cell_id = ((cloud * ny + cells[:, 1]) * nx + cells[:, 0]).int()  # (P,)
    order = torch.sort(cell_id, stable=True).indices  # a cell's points in cloud order
    count = torch.bincount(cell_id, minlength=b * ny * nx)  # (cells,)
    start = count.cumsum(0) - count  # first sorted slot of each cell
    boxes = boxes.reshape(b * q, 7)
    low, extent = low.repeat_interleave(q, 0), extent.repeat_interleave(q, 0)  # (N, 2) per box
    reach = (boxes[:, 3:5].norm(dim=1) / 2 + margin_m).clamp_max(_MAX_REACH_M)  # (N,)
    first = ((boxes[:, :2] - reach[:, None] - low) / _CELL_M).floor().long()  # (N, 2)
    last = ((boxes[:, :2] + reach[:, None] - low) / _CELL_M).floor().long()
    w = int((last - first).max()) + 1
    steps = torch.arange(w, device=device)
    cx = first[:, 0:1] + steps  # (N, W)
    cy = first[:, 1:2] + steps
    ok_x = (cx >= 0) & (cx < extent[:, 0:1]) & (cx <= last[:, 0:1])
    ok_y = (cy >= 0) & (cy < extent[:, 1:2]) & (cy <= last[:, 1:2])
    box_cloud = torch.arange(b, device=device).repeat_interleave(q)[:, None]  # (N, 1)
    ids = (((box_cloud * ny + cy.clamp(0, ny - 1)) * nx)[:, :, None]
           + cx.clamp(0, nx - 1)[:, None, :]).flatten(1)  # (N, W*W) window cells
    ok = (ok_y[:, :, None] & ok_x[:, None, :]).flatten(1)
    n = torch.where(ok, count[ids], 0)  # (N, W*W) points per window cell
    total = n.sum(1)  # (N,)
    crowded = total > _MAX_CANDIDATES
    # A box that is not crowded takes every point of its window's cells, in window order.
    n_all = torch.where(crowded[:, None], 0, n).flatten()
    cell = torch.repeat_interleave(torch.arange(len(n_all), device=device), n_all)  # (S1,) window cell
    within = torch.arange(len(cell), device=device) - (n_all.cumsum(0) - n_all)[cell]
    box_of = cell // ids.shape[1]
    sorted_slot = start[ids.flatten()[cell]] + within
    if bool(crowded.any()):
        # A crowded one reads slot s * total // _MAX_CANDIDATES of its window's points.
        heavy = crowded.nonzero()[:, 0]
        end = n[heavy].cumsum(1)  # (H, W*W)
        slot = torch.arange(_MAX_CANDIDATES, device=device) * total[heavy, None] // _MAX_CANDIDATES
        at = torch.searchsorted(end, slot, right=True)  # (H, L) window cell of each slot
        within = slot - (torch.gather(end, 1, at) - torch.gather(n[heavy], 1, at))
        box_of = torch.cat([box_of, heavy.repeat_interleave(_MAX_CANDIDATES)])
        sorted_slot = torch.cat([sorted_slot, (torch.gather(start[ids[heavy]], 1, at) + within).flatten()])
    return box_of, order[sorted_slot]


def build_refiner(*, width: int, points: int, hidden: int, num_logits: int, range_xy_m: float,
                  z_min_m: float, z_max_m: float, softmax: bool) -> PointRefiner:
    return PointRefiner(width=width, points=points, hidden=hidden, num_logits=num_logits,
                        range_xy_m=range_xy_m, z_min_m=z_min_m, z_max_m=z_max_m, softmax=softmax)
