"""EQFormer attention masks: pure functions over the (B, S) fused sequence, S = L * N.

Convention: True = blocked (as PyTorch's attention masks). The paper combines
allowed = (valid AND near AND confident) OR identity; in blocked terms that is
blocked = (invalid OR far OR unconfident) AND NOT identity. The identity term keeps
every softmax row non-empty, padded queries included.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def validity_mask(valid: Tensor) -> Tensor:
    """(B, S) bool, True = a real query -> (B, S, S), blocked unless both are real (QSM)."""
    assert valid.ndim == 2 and valid.dtype == torch.bool, (valid.shape, valid.dtype)
    return ~(valid[:, :, None] & valid[:, None, :])


def proximity_mask(centres: Tensor, tau_m: float) -> Tensor:
    """(B, S, 3) metres -> (B, S, S), blocked where the 3-D distance exceeds tau (PCM)."""
    assert centres.ndim == 3 and centres.shape[-1] == 3, centres.shape
    return torch.cdist(centres, centres) > tau_m


def score_mask(scores: Tensor, theta: float) -> Tensor:
    """(B, S) probabilities -> (B, S, S), blocked unless both scores exceed theta (SSM)."""
    assert scores.ndim == 2, scores.shape
    confident = scores > theta
    return ~(confident[:, :, None] & confident[:, None, :])


def combine_masks(*blocked: Tensor, size: int | None = None, batch: int | None = None,
                  device: torch.device | None = None) -> Tensor:
    """OR of the blocked masks, then every query unblocked for itself.

    With no masks at all (every mask switched off) nothing is blocked; ``batch`` and
    ``size`` then give the shape.
    """
    if blocked:
        out = blocked[0]
        for m in blocked[1:]:
            out = out | m
        batch, size, device = out.shape[0], out.shape[1], out.device
    else:
        assert batch is not None and size is not None
        out = torch.zeros(batch, size, size, dtype=torch.bool, device=device)
    eye = torch.eye(size, dtype=torch.bool, device=device)
    return out & ~eye


def attention_mask(valid: Tensor, centres: Tensor, scores: Tensor, *, tau_m: float | None = 10.0,
                   theta: float | None = 0.2, use_validity: bool = True,
                   isolated: bool = False) -> Tensor:
    """The EQFormer's M_all (B, S, S); ``tau_m``/``theta`` None (or inf / <0) switch a mask off;
    ``isolated`` blocks every pair but the identity (no slot attends to another)."""
    if isolated:
        b, s = valid.shape
        return ~torch.eye(s, dtype=torch.bool, device=valid.device).expand(b, s, s).clone()
    masks = []
    if use_validity:
        masks.append(validity_mask(valid))
    if tau_m is not None and math.isfinite(tau_m):
        masks.append(proximity_mask(centres, tau_m))
    if theta is not None and theta >= 0.0:
        masks.append(score_mask(scores, theta))
    return combine_masks(*masks, size=valid.shape[1], batch=valid.shape[0], device=valid.device)
