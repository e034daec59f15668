"""Task heads and the box code.

Box code per query, 8 numbers: (cx, cy, cz, log l, log w, log h, sin yaw, cos yaw),
centres in metres of the predicting agent's (or the ego's, after fusion) frame. The
centre is predicted relative to the query's reference point r in [0, 1]^3 as
sigmoid(delta + inverse_sigmoid(r)) scaled to the range, so a head's output can never
leave the range and zero deltas put the box on its reference point.

A head may also be given a prior per query, a box code and logits (the box and score its
sender reported, see :mod:`cocmt.fusion`): its size, rotation and class outputs are then
residuals added to the prior's, and zero residuals return the prior unchanged.
"""

from __future__ import annotations


import torch
from torch import Tensor, nn

CODE_DIM = 8
BOX_DIM = 7
# Prior foreground probability 0.1 at init: -log((1 - 0.1) / 0.1) = -2.19.
CLASS_BIAS_INIT = -2.19


def inverse_sigmoid(x: Tensor, eps: float = 1e-5) -> Tensor:
    x = x.clamp(eps, 1.0 - eps)
    return torch.log(x / (1.0 - x))


def boxes_to_codes(boxes: Tensor) -> Tensor:
    """(..., 7) x, y, z, l, w, h, yaw -> (..., 8) box codes."""
    assert boxes.shape[-1] == BOX_DIM, boxes.shape
    x, y, z, l, w, h, yaw = boxes.unbind(-1)
    size = torch.stack([l, w, h], dim=-1).clamp_min(1e-3).log()
    return torch.cat([torch.stack([x, y, z], -1), size, torch.stack([yaw.sin(), yaw.cos()], -1)], -1)


def codes_to_boxes(codes: Tensor) -> Tensor:
    """(..., 8) box codes -> (..., 7) x, y, z, l, w, h, yaw (yaw in (-pi, pi])."""
    assert codes.shape[-1] == CODE_DIM, codes.shape
    yaw = torch.atan2(codes[..., 6], codes[..., 7])
    return torch.cat([codes[..., :3], codes[..., 3:6].exp(), yaw[..., None]], dim=-1)


def foreground_scores(logits: Tensor, classification: str) -> Tensor:
    """(..., C) logits -> (...,) probability of the best foreground class."""
    if classification == "softmax":
        return logits.softmax(-1)[..., :-1].amax(-1)  # last logit is background
    return logits.sigmoid().amax(-1)


def _mlp(width: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(width, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, out))


class DetectionHead(nn.Module):
    """One layer's head: features (B, Q, D) + references (B, Q, 3) -> codes (B, Q, 8), logits (B, Q, C)."""

    def __init__(self, *, width: int, hidden: int, num_logits: int, range_xy_m: float,
                 z_min_m: float, z_max_m: float, softmax: bool):
        super().__init__()
        self.center = _mlp(width, hidden, 2)
        self.height = _mlp(width, hidden, 1)
        self.size = _mlp(width, hidden, 3)
        self.rotation = _mlp(width, hidden, 2)
        self.cls = _mlp(width, hidden, num_logits)
        self.softmax = softmax
        self.register_buffer("low", torch.tensor([-range_xy_m, -range_xy_m, z_min_m]), persistent=False)
        self.register_buffer("span", torch.tensor([2 * range_xy_m, 2 * range_xy_m, z_max_m - z_min_m]),
                             persistent=False)

    def reset_extra_parameters(self, generator: torch.Generator) -> None:
        """Centre offsets start at 0; foreground logits start at -2.19 (p = 0.1 for sigmoid, and for softmax against a 0 background)."""
        bias = self.cls[-1].bias
        with torch.no_grad():
            # Centre offsets start at zero, so every query's box starts on its reference
            # point: the matcher then pairs each object with the queries around it instead
            # of with whichever prediction a random offset threw nearby (measured: random
            # offsets averaged 7 m in x and 14 m in y and training never recovered).
            self.zero_centre_offsets()
            bias.fill_(CLASS_BIAS_INIT)
            if self.softmax:
                bias[-1] = 0.0

    @torch.no_grad()
    def zero_centre_offsets(self) -> None:
        """Centre and height offsets 0: every box sits on its reference point."""
        for layer in (self.center[-1], self.height[-1]):
            layer.weight.zero_()
            layer.bias.zero_()

    @torch.no_grad()
    def zero_residuals(self) -> None:
        """Every output 0 (centre offsets, sizes, rotation, logits): with a prior, the head
        returns the prior's box on its reference point and the prior's logits."""
        self.zero_centre_offsets()
        for layer in (self.size[-1], self.rotation[-1], self.cls[-1]):
            layer.weight.zero_()
            layer.bias.zero_()

    def forward(self, x: Tensor, reference: Tensor, prior_codes: Tensor | None = None,
                prior_logits: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``prior_codes`` (B, Q, 8) (its centre unused: the reference places the box) and
        ``prior_logits`` (B, Q, C), given together or not at all."""
        assert x.shape[:-1] == reference.shape[:-1] and reference.shape[-1] == 3, (x.shape, reference.shape)
        assert (prior_codes is None) == (prior_logits is None), "a prior needs codes and logits"
        delta = torch.cat([self.center(x), self.height(x)], dim=-1)  # (B, Q, 3)
        centre = torch.sigmoid(delta + inverse_sigmoid(reference)) * self.span + self.low  # metres
        shape, logits = torch.cat([self.size(x), self.rotation(x)], dim=-1), self.cls(x)
        if prior_codes is not None:
            shape, logits = shape + prior_codes[..., 3:], logits + prior_logits
        return torch.cat([centre, shape], dim=-1), logits  # (B, Q, 8), (B, Q, C)


def build_heads(count: int, *, width: int, hidden: int, num_logits: int, range_xy_m: float,
                z_min_m: float, z_max_m: float, softmax: bool) -> nn.ModuleList:
    """One head per decoder / EQFormer layer (deep supervision)."""
    return nn.ModuleList(
        DetectionHead(width=width, hidden=hidden, num_logits=num_logits, range_xy_m=range_xy_m,
                      z_min_m=z_min_m, z_max_m=z_max_m, softmax=softmax) for _ in range(count))


def normalise_centres(centres: Tensor, *, range_xy_m: float, z_min_m: float, z_max_m: float) -> Tensor:
    """(..., 3) metres -> (..., 3) in [0, 1] over the range (clamped: a CAV may see beyond it)."""
    low = centres.new_tensor([-range_xy_m, -range_xy_m, z_min_m])
    span = centres.new_tensor([2 * range_xy_m, 2 * range_xy_m, z_max_m - z_min_m])
    return ((centres - low) / span).clamp(0.0, 1.0)


