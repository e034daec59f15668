"""What one agent shares in a frame: its top-k queries, their boxes and scores, its pose."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor

from cocmt.detector import DetectorOutput
from cocmt.heads import CODE_DIM


@dataclass(frozen=True)
class QueryMessage:
    """k selected queries of one agent, sorted by score (highest first).

    ``queries`` (k, D), ``centres`` (k, 3, metres, the sender's sensor frame),
    ``scores`` (k,) foreground probabilities; ``pose`` (4, 4) sender sensor frame ->
    world, float64 (numpy or tensor). k may be 0 (nothing worth sending or nothing
    arrived). ``codes`` (k, 8) are the queries' box codes in the sender's frame, the
    boxes it refined (their centres are ``centres``); they travel with the queries, and
    a message without them (None) leaves the fusion to read sizes and yaw from the queries.
    ``age_s`` is how long before the fusion its sender captured what it describes (the
    receiver's fusion time less the message's capture time; 0 for the ego's own).
    """

    queries: Tensor
    centres: Tensor
    scores: Tensor
    pose: np.ndarray | Tensor
    agent_id: str | int
    frame: int
    codes: Tensor | None = None
    age_s: float = 0.0

    def __post_init__(self) -> None:
        k = self.queries.shape[0]
        if (self.queries.ndim != 2 or self.centres.shape != (k, 3) or self.scores.shape != (k,)
                or (self.codes is not None and self.codes.shape != (k, CODE_DIM))):
            codes = None if self.codes is None else tuple(self.codes.shape)
            raise ValueError(f"inconsistent message shapes: queries {tuple(self.queries.shape)}, "
                             f"centres {tuple(self.centres.shape)}, scores {tuple(self.scores.shape)}, "
                             f"codes {codes}")
        if tuple(self.pose.shape) != (4, 4):
            raise ValueError(f"pose must be 4x4, got {tuple(self.pose.shape)}")

    @property
    def k(self) -> int:
        return self.queries.shape[0]

    def to(self, device: torch.device | str) -> QueryMessage:
        """The message with its tensors on ``device`` (itself where they already are)."""
        if self.queries.device == torch.device(device):
            return self
        return replace(self, queries=self.queries.to(device), centres=self.centres.to(device),
                       scores=self.scores.to(device),
                       codes=None if self.codes is None else self.codes.to(device))

    def pose_matrix(self) -> np.ndarray:
        """The pose as a float64 numpy array (a tensor is detached and copied)."""
        if isinstance(self.pose, Tensor):
            return self.pose.detach().cpu().to(torch.float64).numpy()
        return np.asarray(self.pose, dtype=np.float64)


def select_top_k(output: DetectorOutput, index: int, k: int, *, pose: np.ndarray | Tensor,
                 agent_id: str | int, frame: int) -> QueryMessage:
    """The ``k`` highest-scoring queries of cloud ``index`` of a detector batch, with the
    last layer's box codes.

    Gradients flow through the selected tensors, so the same message serves training.
    """
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    scores = output.scores[index]  # (Q,)
    k = min(k, scores.shape[0])
    top = torch.topk(scores, k, sorted=True).indices  # (k,)
    return QueryMessage(queries=output.queries[index, top], centres=output.centres[index, top],
                        scores=scores[top], pose=pose, agent_id=agent_id, frame=frame,
                        codes=output.layer_codes[-1, index, top])
