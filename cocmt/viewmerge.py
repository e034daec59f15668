"""View merging: each fused slot's box as a learned weighted mean of the boxes its object's views sent.

Several agents see one car, and each sends its own box of it, placed from the faces its
LiDAR saw. The co-heads refine a slot's box from its features, but those encode other
slots' boxes only loosely (a reference point over a 100 m range), and their residuals
stay near zero. Here, after the last EQFormer layer, slot i looks at every valid slot j
whose sent centre lies within ``radius_m`` of its own, whose heading agrees with its own
within ``MAX_TURN`` modulo pi and whose sent score is at least ``min_score`` (itself
always), and weighs it by

    e_ij = v . relu(A f_i + B f_j + C p_ij) + self_bias [j = i]

where f are the slots' last-layer features and p_ij is j's sent box relative to i's
(offset in i's box frame, size ratios, yaw difference modulo pi), j's sent score and
its sender's distance. The softmax of e over the candidates averages their centres and
log sizes, and i's yaw moves by the weighted mean of the yaw differences (each folded
into [-pi/2, pi/2): a box's heading is ambiguous by pi). The last co-head then refines
this merged box as it refined the sent one. ``v`` starts at zero and ``self_bias`` at
``SELF_BIAS_INIT``, so a new merge keeps a slot's own box with weight e / (e + n - 1)
over n candidates: a lean to the slot's own view that Adam's steps (about the learning
rate each) can undo within the few thousand steps of a fine-tune. It learns from the
co-head's box losses, through the weights alone: the sent boxes are detached. One-to-one
matching supervises only the view already placed best, for which a mean with others is
rarely better; ``cocmt.losses.view_box_loss`` teaches every view its object's box.

The heading test keeps out what is not a view of the same car: a neighbour in a queue
or across a junction, or a box placed across its car, towards which a slot's yaw could
otherwise turn by a radian.

Measured (checkpoints/README.md, "The shipped fusion"): trained with the view box loss
the merge raises the mean BEV IoU of the confident views near an object (0.828 -> 0.886
on the validation frames) but lowers AP@0.7 (0.840 against 0.896 without it), because it
pulls an object's best view towards its worse ones. It is off by default.

This is weighted box fusion (Solovyev et al., 2021) with the weights learned from what
each view's query knows of its own evidence: the scores that rank views by class do not
rank them by placement.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from cocmt.heads import CODE_DIM

SELF_BIAS_INIT = 1.0
MAX_TURN = math.pi / 6  # rad: views of one object agree on its heading (modulo pi) within it
PAIR_FEATURES = 11  # along, across, up (m), 3 log size ratios, sin/cos of 2 dyaw, score, far, self


class ViewMerge(nn.Module):
    """Features (B, S, D), sent codes (B, S, 8), scores (B, S), sender ranges (B, S),
    valid (B, S) -> merged codes (B, S, 8) and weights (B, S, S)."""

    def __init__(self, *, width: int, hidden: int, radius_m: float, range_xy_m: float,
                 min_score: float = 0.0):
        super().__init__()
        self.radius_m, self.range_xy_m, self.min_score = radius_m, range_xy_m, min_score
        self.query = nn.Linear(width, hidden)
        self.key = nn.Linear(width, hidden, bias=False)
        self.pair = nn.Linear(PAIR_FEATURES, hidden, bias=False)
        self.out = nn.Linear(hidden, 1, bias=False)
        self.self_bias = nn.Parameter(torch.tensor(SELF_BIAS_INIT))

    def reset_extra_parameters(self, generator: torch.Generator) -> None:
        """Start leaning to each slot's own box: the pairwise term zero, the self bias
        ``SELF_BIAS_INIT``."""
        with torch.no_grad():
            self.out.weight.zero_()
            self.self_bias.fill_(SELF_BIAS_INIT)

    def forward(self, features: Tensor, codes: Tensor, scores: Tensor, sender_range: Tensor,
                valid: Tensor) -> tuple[Tensor, Tensor]:
        b, s, _ = features.shape
        assert codes.shape == (b, s, CODE_DIM) and valid.shape == (b, s), (codes.shape, valid.shape)
        codes = codes.detach()
        centre, log_size = codes[..., :3], codes[..., 3:6]
        yaw = torch.atan2(codes[..., 6], codes[..., 7])  # (B, S)
        offset = centre[:, None, :, :] - centre[:, :, None, :]  # (B, i, j, 3): j's centre - i's
        cos, sin = yaw.cos()[..., None], yaw.sin()[..., None]  # i's axes
        along = offset[..., 0] * cos + offset[..., 1] * sin
        across = -offset[..., 0] * sin + offset[..., 1] * cos
        turn = _folded(yaw[:, None, :] - yaw[:, :, None])  # (B, i, j) in [-pi/2, pi/2)
        eye = torch.eye(s, dtype=torch.bool, device=codes.device).expand(b, s, s)
        pair = torch.stack([along, across, offset[..., 2],
                            *(log_size[:, None, :, :] - log_size[:, :, None, :]).unbind(-1),
                            (2 * turn).sin(), (2 * turn).cos(),
                            scores[:, None, :].expand(b, s, s).detach(),
                            (sender_range / self.range_xy_m).clamp(0.0, 4.0)[:, None, :].expand(b, s, s),
                            eye.to(codes.dtype)], dim=-1)  # (B, i, j, PAIR_FEATURES)
        hidden = self.query(features)[:, :, None, :] + self.key(features)[:, None, :, :] + self.pair(pair)
        logits = self.out(torch.relu(hidden))[..., 0] + self.self_bias * eye
        near = offset[..., :2].norm(dim=-1) <= self.radius_m
        sure = valid & (scores.detach() >= self.min_score)  # (B, S): views worth reading
        aligned = turn.abs() <= MAX_TURN
        candidate = (near & aligned & valid[:, :, None] & sure[:, None, :]) | eye
        weights = torch.softmax(logits.masked_fill(~candidate, float("-inf")), dim=-1)  # (B, i, j)
        merged_centre = weights @ centre
        merged_size = weights @ log_size
        merged_yaw = yaw + (weights * turn).sum(-1)
        merged = torch.cat([merged_centre, merged_size, merged_yaw.sin()[..., None],
                            merged_yaw.cos()[..., None]], dim=-1)
        return merged, weights


def _folded(angle: Tensor) -> Tensor:
    """``angle`` folded into [-pi/2, pi/2): the turn from one heading to the nearer of the
    other's two directions."""
    return torch.remainder(angle + math.pi / 2, math.pi) - math.pi / 2
