"""Hungarian matching of predictions to ground truth (DETR-style, reference costs).

cost = cls_weight * (-p(target class)) + reg_weight * L1(code-weighted box codes),
with no IoU term. ``-p`` stands in for ``-log p``: it is bounded, so it never dominates
the L1 term the way a log does on confident mistakes. scipy is called in one place.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor, nn

from cocmt.heads import CODE_DIM

CODE_WEIGHTS = (2.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
# Cost of a padded (invalid) prediction: large enough to lose to any real one.
_INVALID_COST = 1e6


def class_probabilities(logits: Tensor, classification: str) -> Tensor:
    """(..., C) logits -> (..., num_classes) foreground class probabilities."""
    if classification == "softmax":
        return logits.softmax(-1)[..., :-1]
    return logits.sigmoid()


class HungarianMatcher(nn.Module):
    def __init__(self, *, cls_weight: float = 2.0, reg_weight: float = 0.25,
                 code_weights: Sequence[float] = CODE_WEIGHTS, classification: str = "softmax"):
        super().__init__()
        assert len(code_weights) == CODE_DIM, code_weights
        self.cls_weight, self.reg_weight = cls_weight, reg_weight
        self.register_buffer("code_weights", torch.tensor(code_weights, dtype=torch.float32), persistent=False)
        self.classification = classification

    @torch.no_grad()
    def forward(self, codes: Tensor, logits: Tensor, target_codes: Sequence[Tensor],
                target_labels: Sequence[Tensor], valid: Tensor | None = None) -> list[tuple[Tensor, Tensor]]:
        """codes (B, Q, 8), logits (B, Q, C); per frame target codes (M_b, 8) and labels (M_b,);
        valid (B, Q) or None. -> per frame (prediction indices, target indices), both (min(Q, M_b),)."""
        b, q, _ = codes.shape
        assert len(target_codes) == b and len(target_labels) == b
        sizes = [len(t) for t in target_codes]
        if sum(sizes) == 0:
            empty = torch.zeros(0, dtype=torch.long)
            return [(empty, empty) for _ in range(b)]
        prob = class_probabilities(logits, self.classification).flatten(0, 1)  # (B*Q, K)
        labels = torch.cat(list(target_labels))  # (sum M,)
        tgt = torch.cat(list(target_codes)) * self.code_weights  # (sum M, 8)
        cost_cls = -prob[:, labels]  # (B*Q, sum M)
        cost_reg = torch.cdist((codes.flatten(0, 1) * self.code_weights), tgt, p=1)  # (B*Q, sum M)
        cost = self.cls_weight * cost_cls + self.reg_weight * cost_reg
        if valid is not None:
            cost = cost + (~valid).flatten()[:, None] * _INVALID_COST
        cost = cost.view(b, q, -1).cpu()
        keep = None if valid is None else valid.cpu()
        out = []
        for i, c in enumerate(cost.split(sizes, dim=-1)):
            rows, cols = linear_sum_assignment(c[i].numpy())
            rows = torch.as_tensor(rows, dtype=torch.long)
            cols = torch.as_tensor(cols, dtype=torch.long)
            if keep is not None:  # more targets than real queries: padding took the rest
                real = keep[i, rows]
                rows, cols = rows[real], cols[real]
            out.append((rows, cols))
        return out
