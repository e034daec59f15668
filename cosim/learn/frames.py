"""Dataset frames as model inputs: point clouds, poses and targets per agent.

Reads the format of :mod:`cosim.learn.dataset` and turns one frame into what CoCMT
trains on: a single agent's cloud with the vehicles its LiDAR hit (stage 1), or
every agent's cloud with the union of their objects in the ego frame (stage 2).
Augmentation draws only from the generator it is handed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from cosim.core.errors import ConfigError
from cosim.learn.dataset import load_frame
from cosim.scene.sensing import camera_inputs
from cosim.scene.world import invert_pose, pose_matrix, transform_boxes, transform_points

FLIP_Y = np.diag([1.0, -1.0, 1.0, 1.0])
FLIP_X = np.diag([-1.0, 1.0, 1.0, 1.0])   # a camera's x (image right) mirrored


class FrameStore:
    """All frames of one or more dataset directories, in index order."""

    def __init__(self, directories: list[Path]):
        self.files: list[Path] = []
        self.agents: list[int] = []   # agents per frame, from the index: no archive opened
        for directory in directories:
            directory = Path(directory)
            index = _index(directory)
            self.files += [directory / name for name in index["file"]]
            self.agents += [int(a) for a in index["agents"]]

    def __len__(self) -> int:
        return len(self.files)

    def frame(self, i: int) -> dict[str, np.ndarray]:
        return load_frame(self.files[i])

    def camera_frame(self, i: int, agent: int) -> dict[str, np.ndarray]:
        """What one camera agent's sample needs; a ConfigError names a dataset without images."""
        keys = ["poses", "agent_ids", "world_boxes", "world_ids", f"images_{agent}",
                f"cam_labels_{agent}", f"cam_poses_{agent}", "cam_intrinsics"]
        try:
            return load_frame(self.files[i], keys)
        except KeyError:
            raise ConfigError(f"{self.files[i]}: no camera images (write the dataset with "
                              "--set camera.enabled=true)") from None

    def agent_frame(self, i: int, agent: int) -> dict[str, np.ndarray]:
        """Only what one agent's sample needs (a fifth of the decompression)."""
        keys = ["poses", "agent_ids", "world_boxes", "world_ids", f"points_{agent}",
                f"labels_{agent}"]
        return load_frame(self.files[i], keys)


def _index(directory: Path) -> pd.DataFrame:
    """A dataset's ``index.csv``; a directory without a readable one is a ConfigError."""
    path = directory / "index.csv"
    if not path.is_file():
        raise ConfigError(f"{directory}: not a dataset directory (no index.csv; "
                          "`cosim dataset` writes one)")
    try:
        index = pd.read_csv(path)
    except pd.errors.EmptyDataError:
        return pd.DataFrame({"file": [], "agents": []})
    except (OSError, pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: unreadable index ({exc})") from None
    if not {"file", "agents"} <= set(index.columns):
        raise ConfigError(f"{path}: not a dataset index (no file/agents columns)")
    return index


def agent_targets(frame: dict[str, np.ndarray], agent: int, range_m: float,
                  min_points: int = 1) -> np.ndarray:
    """Vehicles agent ``agent`` got >= ``min_points`` LiDAR points on, in its sensor frame."""
    counts = np.bincount(frame[f"labels_{agent}"][frame[f"labels_{agent}"] >= 0],
                         minlength=len(frame["world_ids"]))
    boxes = transform_boxes(frame["world_boxes"], invert_pose(frame["poses"][agent]))
    keep = (counts >= min_points) & (np.abs(boxes[:, 0]) <= range_m) & (np.abs(boxes[:, 1]) <= range_m)
    return boxes[keep]


def stage1_sample(frame: dict[str, np.ndarray], agent: int, range_m: float,
                  rng: np.random.Generator | None) -> tuple[np.ndarray, np.ndarray]:
    """One agent's cloud (P, 4) and targets (M, 7), flipped/rotated/scaled when ``rng`` is given."""
    points = frame[f"points_{agent}"].astype(np.float32, copy=True)
    boxes = agent_targets(frame, agent, range_m * 1.1)  # margin: rotation brings some inside
    if rng is not None:
        if rng.random() < 0.5:
            points[:, 1] *= -1
            boxes = boxes.copy()
            boxes[:, 1] *= -1
            boxes[:, 6] *= -1
        angle = rng.uniform(-np.pi / 4, np.pi / 4)
        scale = rng.uniform(0.95, 1.05)
        motion = pose_matrix(0.0, 0.0, 0.0, angle)
        points[:, :3] = transform_points(points[:, :3], motion)[:, :3] * scale
        boxes = transform_boxes(boxes, motion)
        boxes[:, :6] *= scale
    inside = (np.abs(boxes[:, 0]) <= range_m) & (np.abs(boxes[:, 1]) <= range_m)
    return points, boxes[inside]


MIN_PIXELS = 4   # a vehicle covering fewer pixels of a camera is not one it sees


@dataclass(frozen=True)
class CameraSample:
    """One camera agent's input and targets: ``images`` (C, H, W, 3) float32 in [0, 1],
    ``intrinsics`` (C, 3, 3), ``cam_to_sensor`` (C, 4, 4), ``targets`` (M, 7) in its sensor
    frame (the vehicles some camera sees within the range), ``visible`` (M, C) bool,
    ``owners`` (C, H, W) int: the target each pixel shows, -1 for none."""

    images: np.ndarray
    intrinsics: np.ndarray
    cam_to_sensor: np.ndarray
    targets: np.ndarray
    visible: np.ndarray
    owners: np.ndarray


def camera_sample(frame: dict[str, np.ndarray], agent: int, range_m: float,
                  rng: np.random.Generator | None = None) -> CameraSample:
    """Agent ``agent``'s cameras and the vehicles they see (>= MIN_PIXELS pixels each);
    with ``rng``, a photometric jitter (a gain in [0.8, 1.2] per camera and channel)."""
    labels = frame[f"cam_labels_{agent}"]                                    # (C, H, W)
    vehicles = len(frame["world_ids"])
    cams = labels.shape[0]
    pixels = np.stack([np.bincount(labels[c][labels[c] >= 0].astype(np.int64), minlength=vehicles)[:vehicles]
                       for c in range(cams)], axis=1)                        # (V, C)
    sensor = frame["poses"][agent]
    boxes = transform_boxes(frame["world_boxes"], invert_pose(sensor))
    seen = pixels >= MIN_PIXELS
    keep = seen.any(1) & (np.abs(boxes[:, 0]) <= range_m) & (np.abs(boxes[:, 1]) <= range_m)
    images = frame[f"images_{agent}"].astype(np.float32) / 255.0
    if rng is not None:
        images = np.clip(images * rng.uniform(0.8, 1.2, (cams, 1, 1, 3)), 0.0, 1.0).astype(np.float32)
    intrinsics, to_sensor = camera_inputs(frame["cam_intrinsics"], frame[f"cam_poses_{agent}"], sensor)
    target_of = np.full(vehicles + 1, -1, np.int64)                          # world vehicle -> target
    target_of[np.flatnonzero(keep)] = np.arange(int(keep.sum()))
    owners = target_of[np.where((labels >= 0) & (labels < vehicles), labels, vehicles)]
    return CameraSample(images=images, intrinsics=intrinsics, cam_to_sensor=to_sensor,
                        targets=boxes[keep], visible=seen[keep], owners=owners)


@dataclass(frozen=True)
class FrameSample:
    clouds: list[np.ndarray]   # per agent (P_a, 4), ego first
    poses: list[np.ndarray]    # per agent 4x4 sensor -> world
    targets: np.ndarray        # (G, 7) in the ego frame
    own_box: np.ndarray        # (7,) the ego's own vehicle in its frame (never a target)
    ages: list[float]          # per agent, seconds its capture precedes the ego's (0: ego)
    seen: np.ndarray           # (G, agents) bool: which agents' LiDAR hit each target


def own_box(frame: dict[str, np.ndarray]) -> np.ndarray:
    """The ego's (7,) box in its sensor frame, from the frame's world boxes."""
    (index,) = np.flatnonzero(frame["world_ids"] == frame["agent_ids"][0])
    return transform_boxes(frame["world_boxes"][index:index + 1], invert_pose(frame["poses"][0]))[0]


def stage2_sample(frame: dict[str, np.ndarray], range_m: float, max_agents: int,
                  targets: str = "seen") -> FrameSample:
    """Every agent's cloud and the ego-frame targets: ``"seen"`` keeps objects some agent's
    LiDAR hit (the union of the agents' objects), ``"all"`` the full ground truth."""
    agents = min(len(frame["agent_ids"]), max_agents)
    boxes, points = frame["gt_boxes"], frame["gt_points"][:, :agents]
    keep = (np.abs(boxes[:, 0]) <= range_m) & (np.abs(boxes[:, 1]) <= range_m)
    if targets == "seen":
        keep &= points.sum(axis=1) > 0
    return FrameSample(clouds=[frame[f"points_{a}"].astype(np.float32) for a in range(agents)],
                       poses=[frame["poses"][a] for a in range(agents)], targets=boxes[keep],
                       own_box=own_box(frame), ages=capture_ages(frame)[:agents],
                       seen=points[keep] > 0)


def capture_ages(frame: dict[str, np.ndarray]) -> list[float]:
    """Seconds each agent's capture precedes the ego's (``capture_s``; a dataset written
    before capture times existed captured every agent at once: all 0)."""
    agents = len(frame["agent_ids"])
    if "capture_s" not in frame:
        return [0.0] * agents
    capture = np.asarray(frame["capture_s"], dtype=np.float64)
    return [float(capture[0] - capture[a]) for a in range(agents)]


def flip_frame(frame: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The frame's world mirrored across the ego's x-z plane, seen by every agent.

    Each agent's cloud flips y in its own frame and its pose becomes M T F (M the
    mirror in the world, F = diag(1, -1, 1)), so world points stay consistent:
    T' p' = M T F F p = M T p. Images (a dataset with cameras) flip left to right, each
    camera's pose becoming M C X (X mirroring its x, image right) and the principal point
    cx becoming W - cx, so a world point still lands on its own pixel.
    """
    ego = frame["poses"][0]
    mirror = ego @ FLIP_Y @ invert_pose(ego)
    out = dict(frame)
    agents = len(frame["agent_ids"])
    for a in range(agents):
        pts = frame[f"points_{a}"].copy()
        pts[:, 1] *= -1
        out[f"points_{a}"] = pts
    out["poses"] = np.stack([mirror @ frame["poses"][a] @ FLIP_Y for a in range(agents)])
    for a in range(agents):
        if f"images_{a}" in frame:
            out[f"images_{a}"] = frame[f"images_{a}"][:, :, ::-1].copy()
            out[f"cam_labels_{a}"] = frame[f"cam_labels_{a}"][:, :, ::-1].copy()
            out[f"cam_poses_{a}"] = mirror @ frame[f"cam_poses_{a}"] @ FLIP_X
            if f"depth_{a}" in frame:
                out[f"depth_{a}"] = frame[f"depth_{a}"][:, :, ::-1].copy()
    if "cam_intrinsics" in frame:
        k = frame["cam_intrinsics"].copy()
        k[0, 2] = frame["images_0"].shape[2] - k[0, 2]
        out["cam_intrinsics"] = k
    gt = frame["gt_boxes"].copy()
    gt[:, 1] *= -1
    gt[:, 6] *= -1
    out["gt_boxes"] = gt
    world = transform_points(frame["world_boxes"], mirror)
    world[:, 6] = -frame["world_boxes"][:, 6] + 2 * np.arctan2(ego[1, 0], ego[0, 0])
    out["world_boxes"] = world
    return out
