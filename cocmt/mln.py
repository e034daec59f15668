"""Motion-aware layer norm (StreamPETR's MLN, pose only): align CAV queries to the ego.

The 4x4 transform T(cav -> ego) is encoded (top 3 rows, 12 numbers, sin/cos at
frequencies 2^0..2^(F-1) -> 12 * 2F numbers, 144 for F = 6) and produces a per-agent
scale and shift for the LayerNorm'd query features. gamma starts at weight 0 / bias 1
and beta at weight 0 / bias 0, so the module starts as a plain affine-free LayerNorm
and learns to use the pose.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def pose_encoding(transform: Tensor, frequencies: int = 6) -> Tensor:
    """(..., 4, 4) -> (..., 12 * 2 * frequencies): sin then cos of the top 3 rows at 2^f."""
    assert transform.shape[-2:] == (4, 4), transform.shape
    c = transform[..., :3, :].flatten(-2)  # (..., 12)
    scales = 2.0 ** torch.arange(frequencies, dtype=c.dtype, device=c.device)  # (F,)
    x = (c[..., None] * scales).flatten(-2)  # (..., 12 F)
    return torch.cat([x.sin(), x.cos()], dim=-1)  # (..., 24 F)


class MotionLayerNorm(nn.Module):
    """Queries (..., Q, D) of agents with transforms (..., 4, 4) -> aligned (..., Q, D)."""

    def __init__(self, width: int = 256, frequencies: int = 6):
        super().__init__()
        self.width = width
        self.frequencies = frequencies
        self.encode = nn.Sequential(nn.Linear(24 * frequencies, width), nn.ReLU(inplace=True))
        self.gamma = nn.Linear(width, width)
        self.beta = nn.Linear(width, width)

    def reset_extra_parameters(self, generator: torch.Generator) -> None:
        with torch.no_grad():
            self.gamma.weight.zero_()
            self.gamma.bias.fill_(1.0)
            self.beta.weight.zero_()
            self.beta.bias.zero_()

    def forward(self, queries: Tensor, transform: Tensor, agent: Tensor | None = None) -> Tensor:
        """Without ``agent``: queries (..., Q, D) of the agents with transforms (..., 4, 4).
        With it: queries (B, S, D) from the agents ``agent`` (B, S) of transforms (B, L, 4, 4)."""
        h = self.encode(pose_encoding(transform, self.frequencies))  # (..., D)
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
