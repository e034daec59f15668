"""From decoded query boxes to final detections: top-k, score threshold, NMS, range.

The order follows the reference evaluation: the range filter comes after NMS, so a
confident box just outside the range can still suppress a weaker duplicate inside
it, exactly as in OpenCOOD's post-processing.
"""

from __future__ import annotations

import math

import numpy as np

from cocmt.boxes import BOX_DIM, bev_iou, merge_bev


def postprocess(
    boxes: np.ndarray,
    scores: np.ndarray,
    *,
    score_threshold: float = 0.2,
    nms_iou: float = 0.15,
    top: int = 300,
    range_m: float,
    merge_iou: float | None = None,
    quality: np.ndarray | None = None,
    quality_power: float = math.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 7) boxes and (N,) scores -> the kept (K, 7) boxes and (K,) scores, best first.

    Steps: the ``top`` highest scores; scores strictly above ``score_threshold``;
    rotated BEV NMS suppressing IoU > ``nms_iou``, where with ``merge_iou`` each kept
    box absorbs the duplicates it suppresses above that IoU (``cocmt.boxes.merge_bev``;
    with ``quality`` (N,), the duplicates' mean weighted by score x quality **
    ``quality_power``, by default its best-placed duplicate's box); centres with |x| <= range_m
    and |y| <= range_m (the square evaluation range).
    """
    b = np.asarray(boxes, dtype=np.float64)
    s = np.asarray(scores, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != BOX_DIM:
        raise ValueError(f"boxes must be (N, {BOX_DIM}), got shape {b.shape}")
    if s.shape != (len(b),):
        raise ValueError(f"scores must be ({len(b)},), got shape {s.shape}")
    if top < 0:
        raise ValueError(f"top must be >= 0, got {top}")

    order = np.argsort(-s, kind="stable")[:top]
    order = order[s[order] > score_threshold]
    b, s = b[order], s[order]
    if quality is not None:
        quality = np.asarray(quality, dtype=np.float64)
        if quality.shape != (len(boxes),):
            raise ValueError(f"quality must be ({len(boxes)},), got shape {quality.shape}")
        quality = quality[order]

    b, s = merge_bev(b, s, nms_iou, merge_iou, quality, quality_power)

    inside = (np.abs(b[:, 0]) <= range_m) & (np.abs(b[:, 1]) <= range_m)
    return b[inside], s[inside]


def drop_own_box(
    boxes: np.ndarray,
    scores: np.ndarray,
    own_box: np.ndarray,
    *,
    iou: float = 0.1,
) -> tuple[np.ndarray, np.ndarray]:
    """The detections without those of the ego itself: BEV IoU with ``own_box`` >= ``iou``.

    CAVs see the ego and report it, yet the ego is not ground truth (an agent is not its
    own object). OpenCOOD scores such boxes as false positives, which charges every
    cooperative method for boxes the ego can discard exactly: no other vehicle can
    overlap its footprint. ``own_box`` is the ego's (7,) box in its sensor frame.
    """
    b = np.asarray(boxes, dtype=np.float64)
    s = np.asarray(scores, dtype=np.float64)
    if s.shape != (len(b),):
        raise ValueError(f"scores must be ({len(b)},), got shape {s.shape}")
    if not len(b):
        return b.reshape(0, BOX_DIM), s
    keep = bev_iou(b, np.asarray(own_box, dtype=np.float64).reshape(1, BOX_DIM))[:, 0] < iou
    return b[keep], s[keep]
