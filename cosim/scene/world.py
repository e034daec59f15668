"""What the simulator knows about one frame: vehicles, buildings, agents, poses.

Boxes are arrays of 7 numbers ``(x, y, z, l, w, h, yaw)``: the box centre in
metres, its length/width/height, and its yaw in radians counter-clockwise from +x.
Poses are 4x4 homogeneous matrices from a local frame to the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Box and pose motion and angle wrapping are the model library's geometry; the simulator
# uses it, so the ego moves a CAV's boxes exactly as the model moves its queries.
from cocmt.boxes import invert_pose, relative_pose, transform_boxes, wrap_angle  # noqa: F401

BOX_DIM = 7  # x, y, z, l, w, h, yaw


@dataclass(frozen=True)
class WorldState:
    """One frame of the scene, in the world frame (SUMO's network coordinates).

    ``vehicle_boxes`` is (V, 7); ``vehicle_ids``/``vehicle_classes`` are length V and
    ``is_cav``/``speeds_mps`` are (V,). ``building_boxes`` is (B, 7), buildings being
    oriented boxes standing on the ground. ``ego`` indexes the ego vehicle and
    ``cavs`` the CAVs on the air (nearest first, :func:`cosim.scene.traffic.select_cavs`), both into the
    vehicle arrays; ``agents`` is ``(ego, *cavs)``.
    """

    frame: int
    time_s: float
    vehicle_ids: tuple[str, ...]
    vehicle_classes: tuple[str, ...]
    vehicle_boxes: np.ndarray
    speeds_mps: np.ndarray
    is_cav: np.ndarray
    building_boxes: np.ndarray
    ego: int
    cavs: tuple[int, ...]
    # The scene at the SUMO steps before this one, oldest first, as (time_s, vehicle ids,
    # (V', 7) boxes): what a CAV that captured earlier saw (cosim.scene.capture)
    history: tuple[tuple[float, tuple[str, ...], np.ndarray], ...] = ()

    def __post_init__(self) -> None:
        v = len(self.vehicle_ids)
        assert self.vehicle_boxes.shape == (v, BOX_DIM), self.vehicle_boxes.shape
        assert self.building_boxes.ndim == 2 and self.building_boxes.shape[1] == BOX_DIM
        assert len(self.vehicle_classes) == v and self.is_cav.shape == (v,)
        assert 0 <= self.ego < v and all(0 <= c < v and c != self.ego for c in self.cavs)

    @property
    def agents(self) -> tuple[int, ...]:
        return (self.ego, *self.cavs)

    @property
    def ego_id(self) -> str:
        return self.vehicle_ids[self.ego]

    def pose(self, vehicle: int) -> np.ndarray:
        """Vehicle body frame (origin at the box centre, on the ground) -> world, 4x4."""
        x, y, z, _, _, h, yaw = self.vehicle_boxes[vehicle]
        return pose_matrix(x, y, z - h / 2.0, yaw)


def pose_matrix(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """4x4 transform of a frame at (x, y, z) rotated by yaw about +z, into its parent."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]])


def transform_points(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, >=3) points; extra columns pass through."""
    out = np.array(points, dtype=np.float64, copy=True)
    out[:, :3] = points[:, :3] @ transform[:3, :3].T + transform[:3, 3]
    return out
