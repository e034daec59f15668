"""``cosim dataset``: frames of a scenario written for training and analysis.

Layout of a dataset directory::

    index.csv                 one row per frame (pandas-readable), columns below
    frames/NNNNNN.npz         one numpy archive per frame (np.load, no pickle)
    scenario.yaml             the resolved scenario (SI units, for the record)

Arrays of ``frames/NNNNNN.npz`` (A agents, ego first; G ground-truth objects;
V vehicles in the scene):

    points_<a>     (P_a, 4) float32  x, y, z, intensity in agent a's sensor frame
    labels_<a>     (P_a,)   int32    vehicle index hit, -1 ground, -2 building
    poses          (A, 4, 4) float64 sensor -> world of each agent, at its capture
    capture_s      (A,)     float64  each agent's capture time (sim s): the frame's time
                                     unless ``agents.sync`` / ``agents.age`` make a CAV's
                                     earlier (cosim.scene.capture); ``poses`` are exact
                                     (``agents.pose_noise`` applies to runs, not here)
    agent_ids      (A,)     str      SUMO vehicle ids of the agents
    gt_boxes       (G, 7)   float64  x, y, z, l, w, h, yaw in the ego sensor frame
    gt_ids         (G,)     str
    gt_classes     (G,)     str      car / van / truck / bus
    gt_points      (G, A)   int32    LiDAR points agent a got on object g
    world_boxes    (V, 7)   float64  every vehicle in the world frame (box centres)
    world_ids      (V,)     str
    world_classes  (V,)     str

With ``camera.enabled`` (C cameras of H x W pixels per agent, ``camera.mounts`` order):

    images_<a>      (C, H, W, 3) uint8    RGB of agent a's cameras
    depth_<a>       (C, H, W)    float16  metres along each optical axis (inf on sky)
    cam_labels_<a>  (C, H, W)    int16    vehicle index seen, -1 ground, -2 building, -3 sky
    cam_poses_<a>   (C, 4, 4)    float64  camera -> world (x right, y down, z forward)
    cam_intrinsics  (3, 3)       float64  the pinhole matrix of every camera
    cam_names       (C,)         str      the cameras' mount names

and ``cameras.png`` (``cosim dataset``) shows the first frame's ego views with the
ground truth projected.
Depth and labels are targets for training and checks; runs never send them.

``index.csv`` columns: ``file, seed, frame, time_s, ego_id, agents, vehicles, gt,
gt_visible, gt_only_cav, points`` (``points`` = total over agents). Ground truth
follows the scenario's ``evaluation`` section; ``gt_only_cav`` counts objects the
ego's LiDAR misses and a CAV's hits. The same scenario and seed write identical
arrays.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from cosim.core.config import Scenario, to_dict
from cosim.core.files import replacing, writable_directory, write_bytes
from cosim.scene.capture import capture_offsets
from cosim.scene.ground import ground_map
from cosim.scene.sensing import photograph, sense
from cosim.scene.traffic import Traffic
from cosim.scene.truth import ground_truth

log = logging.getLogger(__name__)

FORMAT_VERSION = 1


@dataclass(frozen=True)
class DatasetSummary:
    directory: Path
    frames: int
    multi_agent_frames: int     # frames with 3 or more agents
    only_cav_objects: int       # objects over all frames seen by a CAV and not the ego
    index: pd.DataFrame


def export(scenario: Scenario, out: Path, frames: int, seed: int | None = None,
           progress: bool = False, camera_figure: Callable | None = None) -> DatasetSummary:
    """Simulate ``frames`` frames (following a new ego when one leaves) and write them.

    With cameras on, ``camera_figure(cameras, vehicle_boxes, path)`` (the CLI passes
    ``cosim.sim.plots.camera_views``) draws the first frame's ego views to ``cameras.png``.
    """
    seed = scenario.seed if seed is None else seed
    out = writable_directory(Path(out))  # before the simulation, not after it
    (out / "frames").mkdir(exist_ok=True)
    write_bytes(out / "scenario.yaml", yaml.safe_dump(
        {"format": FORMAT_VERSION, "seed": seed, "scenario": to_dict(scenario)}).encode())
    if scenario.agents.pose_noise.enabled:
        log.warning("agents.pose_noise applies to runs, not datasets: poses are written exact")
    rows = []
    bar = _progress(frames, progress)
    with Traffic(scenario, seed=seed) as traffic:
        ground = ground_map(traffic.scene.net) if scenario.camera.enabled else None
        for world in traffic.frames(frames, follow_next_ego=True):
            offsets = capture_offsets(world, scenario.agents, seed, scenario.dt_s)
            views = sense(world, scenario.lidar, seed, offsets if offsets.any() else None)
            truth = ground_truth(world, views[0].pose, [v.labels for v in views],
                                 scenario.evaluation)
            name = f"frames/{world.frame:06d}.npz"
            arrays = {f"points_{a}": v.points for a, v in enumerate(views)}
            arrays.update({f"labels_{a}": v.labels for a, v in enumerate(views)})
            arrays.update(
                poses=np.stack([v.pose for v in views]), capture_s=world.time_s - offsets,
                agent_ids=np.array([v.vehicle_id for v in views]),
                gt_boxes=truth.boxes, gt_ids=np.array(truth.ids, dtype=str),
                gt_classes=np.array(truth.classes, dtype=str), gt_points=truth.points,
                world_boxes=world.vehicle_boxes, world_ids=np.array(world.vehicle_ids),
                world_classes=np.array(world.vehicle_classes))
            if ground is not None:
                cameras = photograph(world, scenario.camera, ground, seed, offsets if offsets.any() else None)
                arrays.update(_camera_arrays(cameras))
                if not rows and camera_figure is not None:
                    camera_figure(cameras[0], world.vehicle_boxes, out / "cameras.png")
            _atomic_npz(out / name, arrays)
            rows.append({
                "file": name, "seed": seed, "frame": world.frame, "time_s": world.time_s,
                "ego_id": world.ego_id, "agents": len(views),
                "vehicles": len(world.vehicle_ids), "gt": len(truth.ids),
                "gt_visible": int((truth.points.sum(axis=1) > 0).sum()),
                "gt_only_cav": int(truth.only_cav_sees.sum()),
                "points": int(sum(len(v.points) for v in views))})
            bar.update(1)
    bar.close()
    index = pd.DataFrame(rows)
    write_bytes(out / "index.csv", index.to_csv(index=False).encode())
    return DatasetSummary(directory=out, frames=len(index),
                          multi_agent_frames=int((index["agents"] >= 3).sum()) if rows else 0,
                          only_cav_objects=int(index["gt_only_cav"].sum()) if rows else 0,
                          index=index)


def describe(directory: Path) -> dict:
    """What a dataset is, by what made it, never by where it lies: the scenario's name,
    the seed, the frame count and a hash of the resolved scenario, which tells two
    datasets of one name apart when their scenario files differ."""
    directory = Path(directory)
    meta = yaml.safe_load((directory / "scenario.yaml").read_text())
    scenario = meta["scenario"]
    digest = hashlib.sha256(yaml.safe_dump(scenario, sort_keys=True).encode()).hexdigest()
    frames = len(pd.read_csv(directory / "index.csv"))
    return {"scenario": scenario.get("name"), "seed": meta.get("seed"), "frames": frames,
            "scenario_sha256": digest[:16]}


def load_frame(path: Path, keys: list[str] | None = None) -> dict[str, np.ndarray]:
    """One frame's arrays (see the module docstring), or only ``keys`` of them."""
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in (data.files if keys is None else keys)}


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="frame", disable=not enabled, desc="dataset")


def _camera_arrays(cameras) -> dict[str, np.ndarray]:
    arrays = {"cam_intrinsics": cameras[0].intrinsics, "cam_names": np.array(cameras[0].names)}
    for a, c in enumerate(cameras):
        arrays.update({f"images_{a}": c.images, f"depth_{a}": c.depth.astype(np.float16),
                       f"cam_labels_{a}": c.labels.astype(np.int16), f"cam_poses_{a}": c.poses})
    return arrays


def _atomic_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with replacing(path) as tmp:
        np.savez_compressed(tmp, **arrays)
