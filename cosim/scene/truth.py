"""Ground truth of one frame, in the ego's sensor frame, as OpenCOOD builds it.

OpenCOOD takes the union of every agent's object list, de-duplicated by id, in the
ego frame, inside the evaluation range. With the whole SUMO scene at hand that union
is every vehicle but the ego whose centre lies inside the ego's evaluation square;
each object also records how many LiDAR points each agent got on it, so that
"visible" ground truth and "only a CAV sees it" statistics are exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cosim.core.config import EvaluationConfig
from cosim.scene.world import WorldState, invert_pose, transform_boxes


@dataclass(frozen=True)
class GroundTruth:
    """``boxes`` (G, 7) in the ego sensor frame; ``points`` (G, A) LiDAR hits per agent."""

    boxes: np.ndarray
    ids: tuple[str, ...]
    classes: tuple[str, ...]
    points: np.ndarray
    vehicle_index: np.ndarray  # (G,) index into the WorldState's vehicles

    @property
    def seen_by(self) -> np.ndarray:
        """(G, A) bool: agent a got at least one point on object g."""
        return self.points > 0

    @property
    def only_cav_sees(self) -> np.ndarray:
        """(G,) objects the ego's LiDAR misses but some CAV's hits: what fusion can add."""
        return ~self.seen_by[:, 0] & self.seen_by[:, 1:].any(axis=1)


def points_per_vehicle(labels: list[np.ndarray], vehicles: int) -> np.ndarray:
    """(V, A) counts of LiDAR points per vehicle from each agent's hit labels."""
    counts = np.zeros((vehicles, len(labels)), dtype=np.int32)
    for a, lab in enumerate(labels):
        hit = lab[(lab >= 0) & (lab < vehicles)]
        counts[:, a] = np.bincount(hit, minlength=vehicles)[:vehicles]
    return counts


def ground_truth(world: WorldState, ego_pose: np.ndarray, labels: list[np.ndarray],
                 cfg: EvaluationConfig) -> GroundTruth:
    """Objects of the frame in the ego frame; ``labels`` are per agent, ego first."""
    vehicles = len(world.vehicle_ids)
    counts = points_per_vehicle(labels, vehicles)
    boxes = transform_boxes(world.vehicle_boxes, invert_pose(ego_pose))
    keep = (np.abs(boxes[:, 0]) <= cfg.range_m) & (np.abs(boxes[:, 1]) <= cfg.range_m)
    keep[world.ego] = False
    if cfg.visible_only:
        keep &= counts.sum(axis=1) >= cfg.min_points
    index = np.flatnonzero(keep)
    return GroundTruth(boxes=boxes[index], ids=tuple(world.vehicle_ids[i] for i in index),
                       classes=tuple(world.vehicle_classes[i] for i in index),
                       points=counts[index], vehicle_index=index)
