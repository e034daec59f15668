"""Average precision in bird's-eye view, computed the way OpenCOOD computes it.

Per frame, detections in descending score order are matched greedily: each takes
the still-unmatched ground-truth box of highest rotated BEV IoU, and is a true
positive when that IoU is >= the threshold (the ground truth is then consumed),
otherwise a false positive. Over all frames, detections are sorted by score,
cumulative TP/FP give precision and recall = TP / (all ground truth), and AP is the
VOC2010 all-point area under the precision envelope.

Definitions at the edges, chosen so that a sweep never crashes on a sparse frame:

- No ground truth in any frame: AP is ``nan`` (recall has no denominator; a
  number here would be invented).
- Ground truth but no detection at all: AP is 0.0.
- A frame without ground truth contributes its detections as false positives.
- Equal scores keep the order in which detections were added (stable sort);
  OpenCOOD's unstable sort leaves that order unspecified.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np

from cocmt.boxes import BOX_DIM, bev_iou

DEFAULT_THRESHOLDS = (0.3, 0.5, 0.7)


@dataclass(frozen=True)
class FrameMatch:
    """One frame's detections after matching: what AP needs, small enough to store.

    ``scores`` is (D,) in descending order; ``tp[t]`` is (D,) bool aligned with it,
    True where the detection is a true positive at IoU threshold ``t``; ``n_gt`` is
    the frame's ground-truth count.
    """

    scores: np.ndarray
    tp: dict[float, np.ndarray]
    n_gt: int


def match_frame(
    pred_boxes: np.ndarray,
    pred_scores: np.ndarray,
    gt_boxes: np.ndarray,
    thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS,
) -> FrameMatch:
    """Greedy OpenCOOD matching of one frame's (D, 7) detections to (G, 7) ground truth."""
    pred = np.asarray(pred_boxes, dtype=np.float64).reshape(-1, BOX_DIM)
    gt = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, BOX_DIM)
    scores = np.asarray(pred_scores, dtype=np.float64)
    if scores.shape != (len(pred),):
        raise ValueError(f"pred_scores must be ({len(pred)},), got shape {scores.shape}")

    order = np.argsort(-scores, kind="stable")
    iou = bev_iou(pred[order], gt)  # (D, G), rows in score order
    flags = _greedy_match(iou, np.asarray(thresholds, dtype=np.float64))  # (T, D)
    tp = {float(t): flags[k] for k, t in enumerate(thresholds)}
    return FrameMatch(scores=scores[order], tp=tp, n_gt=len(gt))


@numba.njit(cache=True)
def _greedy_match(iou: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """(D, G) IoU with rows in descending score order -> (T, D) true-positive flags.

    Ties in IoU go to the lowest ground-truth index, as an argmax would.
    """
    n_det, n_gt = iou.shape
    flags = np.zeros((thresholds.shape[0], n_det), dtype=np.bool_)
    for k in range(thresholds.shape[0]):
        consumed = np.zeros(n_gt, dtype=np.bool_)
        left = n_gt
        for d in range(n_det):
            if left == 0:
                break  # every later detection is a false positive
            best, g_best = -1.0, -1
            for g in range(n_gt):
                if not consumed[g] and iou[d, g] > best:
                    best, g_best = iou[d, g], g
            if best >= thresholds[k]:
                flags[k, d] = True
                consumed[g_best] = True
                left -= 1
    return flags


def voc_ap(recall: np.ndarray, precision: np.ndarray) -> float:
    """VOC2010 all-point AP of a precision/recall curve (points in score order).

    The curve is padded with recall 0 and 1 and precision 0 at both ends, the
    precision is made non-increasing from the right (the envelope), and the area
    is summed over the steps where recall changes.
    """
    mrec = np.concatenate([[0.0], np.asarray(recall, dtype=np.float64), [1.0]])
    mpre = np.concatenate([[0.0], np.asarray(precision, dtype=np.float64), [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    step = np.flatnonzero(mrec[1:] != mrec[:-1]) + 1
    return float(np.sum((mrec[step] - mrec[step - 1]) * mpre[step]))


def average_precision(scores: np.ndarray, tp: np.ndarray, n_gt: int) -> float:
    """AP of pooled detections: (D,) scores, (D,) TP flags, ``n_gt`` ground-truth boxes."""
    if n_gt == 0:
        return float("nan")
    if len(scores) == 0:
        return 0.0
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    hits = np.asarray(tp, dtype=bool)[order]
    cum_tp = np.cumsum(hits)
    cum_fp = np.cumsum(~hits)
    return voc_ap(cum_tp / n_gt, cum_tp / (cum_tp + cum_fp))


@dataclass
class APAccumulator:
    """Collects matched frames and reports AP at each IoU threshold.

    ``add`` matches one frame and returns its ``FrameMatch`` (to store per-frame
    records); ``add_match`` takes such a record back, so AP over any subset of
    frames can be recomputed; ``merge`` pools another accumulator into this one.
    """

    thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS
    _matches: list[FrameMatch] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        self.thresholds = tuple(float(t) for t in self.thresholds)

    def add(self, pred_boxes: np.ndarray, pred_scores: np.ndarray,
            gt_boxes: np.ndarray) -> FrameMatch:
        match = match_frame(pred_boxes, pred_scores, gt_boxes, self.thresholds)
        self._matches.append(match)
        return match

    def add_match(self, match: FrameMatch) -> None:
        missing = set(self.thresholds) - set(match.tp)
        if missing:
            raise ValueError(f"frame record lacks thresholds {sorted(missing)}")
        self._matches.append(match)

    def merge(self, other: APAccumulator) -> APAccumulator:
        """Pool ``other``'s frames into this accumulator; returns self."""
        if other.thresholds != self.thresholds:
            raise ValueError(f"thresholds differ: {self.thresholds} vs {other.thresholds}")
        self._matches.extend(other._matches)
        return self

    def counts(self) -> tuple[int, int]:
        """(ground-truth boxes, detections) over all frames added so far."""
        return (sum(m.n_gt for m in self._matches), sum(len(m.scores) for m in self._matches))

    def ap(self) -> dict[float, float]:
        """AP per threshold; nan when no ground truth was seen (see the module docstring)."""
        n_gt, _ = self.counts()
        scores = np.concatenate([m.scores for m in self._matches] or [np.zeros(0)])
        out = {}
        for t in self.thresholds:
            tp = np.concatenate([m.tp[t] for m in self._matches] or [np.zeros(0, dtype=bool)])
            out[t] = average_precision(scores, tp, n_gt)
        return out
