"""Late fusion, the paper's baseline: agents share final boxes, the ego merges them.

Every agent post-processes its own detections in its own frame and sends the boxes
with their scores. The ego moves them into its frame, pools them with its own, and
runs rotated BEV NMS once more, so an object seen by several agents is reported
once, by its most confident detection. No fusion is the ego's own post-processed
boxes alone, which is ``late_fusion`` with no messages.

What a message costs: each box is 7 numbers plus its score, each a 32-bit float,
so 256 bit per box (``late_message_bits``). The paper lists late fusion at
0.024 Mb per message, about 94 boxes at this rate.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from cocmt.boxes import BOX_DIM, bev_iou, merge_bev, transform_boxes

BOX_NUMBERS = BOX_DIM + 1  # 7 box numbers and the score
BITS_PER_NUMBER = 32  # float32
BITS_PER_BOX = BOX_NUMBERS * BITS_PER_NUMBER  # 256


class AgentDetections(NamedTuple):
    """One collaborator's message as the ego uses it.

    ``boxes`` (K, 7) and ``scores`` (K,) are in the agent's own frame, already
    post-processed; ``agent_to_ego`` is the 4x4 T(agent -> ego), rotation about z.
    """

    boxes: np.ndarray
    scores: np.ndarray
    agent_to_ego: np.ndarray


def late_message_bits(n_boxes: int, bits_per_box: int = BITS_PER_BOX) -> int:
    """Size in bits of a late-fusion message carrying ``n_boxes`` boxes with scores."""
    if n_boxes < 0 or bits_per_box <= 0:
        raise ValueError(f"need n_boxes >= 0 and bits_per_box > 0, got {n_boxes}, {bits_per_box}")
    return int(n_boxes) * int(bits_per_box)


def late_fusion(
    ego_boxes: np.ndarray,
    ego_scores: np.ndarray,
    messages: Sequence[AgentDetections],
    *,
    nms_iou: float = 0.15,
    range_m: float,
    merge_iou: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Merge the ego's post-processed detections with its collaborators' -> (boxes, scores).

    The ego's boxes come first in the pool, so on an exact score tie the ego's own
    detection is the one kept. Boxes whose centre, in the ego frame, lies outside
    |x|, |y| <= range_m are dropped after NMS, as in ``postprocess``. With ``merge_iou``
    the NMS merges duplicates (``cocmt.boxes.merge_bev``) instead of dropping them.
    """
    pools_b = [np.asarray(ego_boxes, dtype=np.float64).reshape(-1, BOX_DIM)]
    pools_s = [np.asarray(ego_scores, dtype=np.float64).reshape(-1)]
    for message in messages:
        pools_b.append(transform_boxes(np.asarray(message.boxes).reshape(-1, BOX_DIM),
                                       message.agent_to_ego))
        pools_s.append(np.asarray(message.scores, dtype=np.float64).reshape(-1))
    if any(len(b) != len(s) for b, s in zip(pools_b, pools_s)):
        raise ValueError("every agent must send one score per box")
    boxes, scores = np.concatenate(pools_b), np.concatenate(pools_s)

    boxes, scores = merge_bev(boxes, scores, nms_iou, merge_iou)
    inside = (np.abs(boxes[:, 0]) <= range_m) & (np.abs(boxes[:, 1]) <= range_m)
    return boxes[inside], scores[inside]


def fill_gaps(
    boxes: np.ndarray,
    scores: np.ndarray,
    messages: Sequence[AgentDetections],
    *,
    nms_iou: float = 0.15,
    range_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """A fused output ``boxes``/``scores`` (ego frame) with the collaborators' boxes it
    lacks: their boxes, merged among themselves as ``late_fusion`` merges them, join
    only where they overlap no box of the output (BEV IoU above ``nms_iou``), so the
    output's own boxes and scores are kept whatever a box beside them scores."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, BOX_DIM)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    extra_b, extra_s = late_fusion(np.zeros((0, BOX_DIM)), np.zeros(0), messages,
                                   nms_iou=nms_iou, range_m=range_m)
    if len(extra_b) and len(boxes):
        extra = (bev_iou(extra_b, boxes) <= nms_iou).all(axis=1)
        extra_b, extra_s = extra_b[extra], extra_s[extra]
    return np.concatenate([boxes, extra_b]), np.concatenate([scores, extra_s])
