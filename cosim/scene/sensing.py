"""Every agent's LiDAR (and camera) view of one frame: the step between traffic and perception."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cosim.scene import camera, lidar
from cosim.core.config import CameraConfig, LidarConfig
from cosim.core.seeding import stream
from cosim.scene.capture import world_at
from cosim.scene.ground import GroundMap
from cosim.scene.world import WorldState, invert_pose

GROUND = -1     # label of a ground return
BUILDING = -2   # label of a building return


@dataclass(frozen=True)
class AgentView:
    """One agent's scan: ``points`` (P, 4) x, y, z, intensity in its sensor frame,
    ``labels`` (P,) the vehicle index hit (or GROUND / BUILDING), ``pose`` 4x4
    sensor -> world."""

    vehicle: int
    vehicle_id: str
    pose: np.ndarray
    points: np.ndarray
    labels: np.ndarray


def sense(world: WorldState, cfg: LidarConfig, seed: int,
          offsets_s: np.ndarray | None = None) -> list[AgentView]:
    """Scan from the ego and each CAV (ego first); noise streams keyed by (frame, vehicle
    id). ``offsets_s`` (A,): how long before the frame's time each agent captured
    (:func:`cosim.scene.capture.capture_offsets`); it scans the scene as it was then."""
    vehicles = len(world.vehicle_ids)
    reflectivity = lidar.materials(vehicles, len(world.building_boxes))
    views = []
    scenes: dict[float, np.ndarray] = {}    # the scene's boxes per capture offset, once each
    for i, agent in enumerate(world.agents):
        lag = 0.0 if offsets_s is None else float(offsets_s[i])
        if lag not in scenes:
            at = world_at(world, world.time_s - lag)
            scenes[lag] = np.concatenate([at.vehicle_boxes, at.building_boxes], axis=0)
        boxes = scenes[lag]
        pose = lidar.sensor_pose(boxes[agent], cfg.mount_height_m)
        rng = stream(seed, "lidar", world.frame, world.vehicle_ids[agent])
        scan = lidar.scan(boxes, pose, cfg, rng, exclude=agent, reflectivity=reflectivity)
        labels = scan.labels.astype(np.int32, copy=True)
        labels[labels >= vehicles] = BUILDING
        views.append(AgentView(vehicle=agent, vehicle_id=world.vehicle_ids[agent], pose=pose,
                               points=scan.points, labels=labels))
    return views


@dataclass(frozen=True)
class AgentCameras:
    """One agent's camera images, one per mount (``CameraConfig.mounts`` order):
    ``images`` (C, H, W, 3) uint8, ``depth`` (C, H, W) float32 metres along each optical
    axis (inf on sky), ``labels`` (C, H, W) int32 (vehicle index, GROUND, BUILDING or
    camera.SKY), ``poses`` (C, 4, 4) camera -> world, ``intrinsics`` (3, 3), ``names`` the
    mounts'."""

    vehicle: int
    vehicle_id: str
    names: tuple[str, ...]
    images: np.ndarray
    depth: np.ndarray
    labels: np.ndarray
    poses: np.ndarray
    intrinsics: np.ndarray


def camera_inputs(intrinsics: np.ndarray, cam_poses: np.ndarray,
                  sensor_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CMT-C's calibration of one agent: (C, 3, 3) intrinsics and (C, 4, 4) camera ->
    sensor transforms, from its cameras' (3, 3) pinhole matrix, (C, 4, 4) camera -> world
    poses and its sensor -> world pose."""
    count = len(cam_poses)
    return (np.broadcast_to(intrinsics, (count, 3, 3)).copy(),
            invert_pose(sensor_pose) @ cam_poses)


def photograph(world: WorldState, cfg: CameraConfig, ground: GroundMap, seed: int,
               offsets_s: np.ndarray | None = None,
               only: set[int] | None = None) -> list[AgentCameras | None]:
    """Every agent's cameras (ego first), as :func:`sense` scans: the scene as it was at
    each agent's capture; pixel noise keyed by (frame, vehicle id, camera). With ``only``
    (agent positions), the others are None and cost nothing."""
    vehicles = len(world.vehicle_ids)
    colours = np.concatenate([camera.body_colours(world.vehicle_ids),
                              camera.facade_colours(len(world.building_boxes))])
    k = camera.intrinsics(cfg)
    out = []
    scenes: dict[float, np.ndarray] = {}    # the scene's boxes per capture offset, once each
    for i, agent in enumerate(world.agents):
        if only is not None and i not in only:
            out.append(None)
            continue
        lag = 0.0 if offsets_s is None else float(offsets_s[i])
        if lag not in scenes:
            at = world_at(world, world.time_s - lag)
            scenes[lag] = np.concatenate([at.vehicle_boxes, at.building_boxes], axis=0)
        boxes = scenes[lag]
        renders, poses = [], []
        for mount in cfg.mounts:
            pose = camera.camera_pose(boxes[agent], mount)
            rng = stream(seed, "camera", world.frame, world.vehicle_ids[agent], mount.name)
            renders.append(camera.render(boxes, colours, vehicles, pose, cfg, ground, rng, exclude=agent))
            poses.append(pose)
        labels = np.stack([r.labels for r in renders])
        labels[labels >= vehicles] = BUILDING
        out.append(AgentCameras(vehicle=agent, vehicle_id=world.vehicle_ids[agent],
                                names=tuple(m.name for m in cfg.mounts),
                                images=np.stack([r.image for r in renders]),
                                depth=np.stack([r.depth for r in renders]), labels=labels,
                                poses=np.stack(poses), intrinsics=k))
    return out
