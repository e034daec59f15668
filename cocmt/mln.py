"""Motion-aware layer norm (StreamPETR's MLN): align CAV queries to the ego.

The 4x4 transform T(cav -> ego) is encoded (top 3 rows, 12 numbers, sin/cos at
frequencies 2^0..2^(F-1) -> 12 * 2F numbers, 144 for F = 6) and produces a per-agent
scale and shift for the LayerNorm'd query features. gamma starts at weight 0 / bias 1
and beta at weight 0 / bias 0, so the module starts as a plain affine-free LayerNorm
and learns to use the pose.

With ``time`` the message's age (the ego's fusion time less the sender's capture time)
enters beside the pose, as StreamPETR's MLN takes the time interval between frames: its
encoding passes through a linear layer of its own, added to the pose's before the ReLU.
That layer starts at zero, so a model trained without ages starts out unchanged.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# Ages are encoded in units of the frame period (100 ms), at frequencies 2^-2 .. 2^1 of
# that unit: the slowest completes a period over 2.5 s, the fastest resolves ~15 ms.
TIME_UNIT_S = 0.1
TIME_FREQUENCIES = (0.25, 0.5, 1.0, 2.0)
TIME_FEATURES = 1 + 2 * len(TIME_FREQUENCIES)


def pose_encoding(transform: Tensor, frequencies: int = 6) -> Tensor:
    """(..., 4, 4) -> (..., 12 * 2 * frequencies): sin then cos of the top 3 rows at 2^f."""
    assert transform.shape[-2:] == (4, 4), transform.shape
    c = transform[..., :3, :].flatten(-2)  # (..., 12)
    scales = 2.0 ** torch.arange(frequencies, dtype=c.dtype, device=c.device)  # (F,)
    x = (c[..., None] * scales).flatten(-2)  # (..., 12 F)
    return torch.cat([x.sin(), x.cos()], dim=-1)  # (..., 24 F)


def time_encoding(age_s: Tensor) -> Tensor:
    """(...) ages in seconds -> (..., TIME_FEATURES): the age in frame periods, then the
    sin and cos of it at each of ``TIME_FREQUENCIES``."""
    a = age_s / TIME_UNIT_S
    x = a[..., None] * torch.tensor(TIME_FREQUENCIES, dtype=a.dtype, device=a.device)
    return torch.cat([a[..., None], x.sin(), x.cos()], dim=-1)


class MotionLayerNorm(nn.Module):
    """Queries (..., Q, D) of agents with transforms (..., 4, 4) -> aligned (..., Q, D)."""

    def __init__(self, width: int = 256, frequencies: int = 6, time: bool = False):
        super().__init__()
        self.width = width
        self.frequencies = frequencies
        self.encode = nn.Sequential(nn.Linear(24 * frequencies, width), nn.ReLU(inplace=True))
        self.gamma = nn.Linear(width, width)
        self.beta = nn.Linear(width, width)
        self.time = nn.Linear(TIME_FEATURES, width) if time else None

    def reset_extra_parameters(self, generator: torch.Generator) -> None:
        with torch.no_grad():
            self.gamma.weight.zero_()
            self.gamma.bias.fill_(1.0)
            self.beta.weight.zero_()
            self.beta.bias.zero_()
            if self.time is not None:
                self.time.weight.zero_()
                self.time.bias.zero_()

    def forward(self, queries: Tensor, transform: Tensor, agent: Tensor | None = None,
                age_s: Tensor | None = None) -> Tensor:
        """Without ``agent``: queries (..., Q, D) of the agents with transforms (..., 4, 4).
        With it: queries (B, S, D) from the agents ``agent`` (B, S) of transforms (B, L, 4, 4).
        ``age_s`` (the transforms' shape less (4, 4)) is each agent's message age; a module
        built without ``time`` ignores it, one built with it takes None as age 0."""
        # encode[0] then the ReLU by hand, so the age's term joins before it (the
        # Sequential keeps the weights' names of checkpoints stored before the age input)
        h = self.encode[0](pose_encoding(transform, self.frequencies))  # (..., D)
        if self.time is not None:
            if age_s is None:
                age_s = transform.new_zeros(transform.shape[:-2])
            h = h + self.time(time_encoding(age_s.to(h.dtype)))
        h = torch.relu(h)
        gamma, beta = self.gamma(h), self.beta(h)
        if agent is None:
            assert queries.shape[-1] == self.width and queries.shape[:-2] == transform.shape[:-2], \
                (queries.shape, transform.shape)
            gamma, beta = gamma[..., None, :], beta[..., None, :]
        else:
            assert queries.shape[:2] == agent.shape and transform.shape[0] == queries.shape[0], \
                (queries.shape, agent.shape, transform.shape)
            index = agent[..., None].expand(-1, -1, self.width)  # (B, S, D)
            gamma, beta = torch.gather(gamma, 1, index), torch.gather(beta, 1, index)
        normed = F.layer_norm(queries, (self.width,))  # no affine: gamma/beta come from the pose
        return gamma * normed + beta
