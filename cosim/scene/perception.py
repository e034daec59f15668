"""Traffic -> LiDAR -> CoCMT stage 1 for every agent of every frame, cached.

Nothing here depends on bandwidth, channel or transport, so the outputs are stored
per (perception settings, seed, checkpoint, frame): a second run at another budget
or loss rate reads them back and skips SUMO, the LiDAR and stage 1 altogether.
The cache lives outside the repository (``$COSIM_CACHE`` or ``~/.cache/cosim``).

Each entry carries its own key (the perception key and the frame) and a check value
over its arrays, so a file that is unreadable, truncated, another frame's or altered
is noticed: it is recomputed, with one warning, and replaced.

Runs of the feature-map methods (``Perception(maps=True)``) also need every agent's BEV
map and centre heatmap and the ego's own points (its map detection refines boxes on
them): 5 MB a frame of five agents, so they sit beside the entry in a file of their own
(``NNNNNN.maps.arrays``, keyed and checked the same way), written only by such runs. A
frame whose maps are missing is recomputed whole; the entry itself stays what it was.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import xxhash

from cocmt.detector import joined_outputs
from cocmt.mapfusion import bev_maps, turned_to
from cocmt.model import CoCMT
from cosim.core.config import Scenario, to_dict
from cosim.core.arrayfile import read_arrays, write_arrays
from cosim.core.errors import ConfigError
from cosim.scene.capture import capture_offsets
from cosim.scene.network import cache_root
from cosim.scene.fleet import BOTH, CAMERA, LIDAR, agent_modalities
from cosim.scene.ground import ground_map
from cosim.scene.sensing import camera_inputs, photograph, sense
from cosim.scene.traffic import Traffic
from cosim.scene.truth import ground_truth
from cosim.scene.world import invert_pose, transform_boxes

log = logging.getLogger(__name__)

CACHE_FORMAT = 5  # 2: the queries' box codes; 3: each entry's key and check value;
#                  4: every vehicle's id and whether it is connected; 5: one memory-mapped
#                  array file per frame (cosim.core.arrayfile), an XXH3-128 check value


@dataclass(frozen=True)
class AgentPerception:
    """What one agent knows after stage 1, in its own sensor frame.

    ``queries`` (Q, D), ``centres`` (Q, 3), ``scores`` (Q,) and the queries' box codes
    ``codes`` (Q, 8; sent as boxes) are the last layer's, sorted by score (highest first);
    ``boxes`` (n, 7) / ``box_scores`` (n,) are its post-processed detections (what late
    fusion sends and no fusion keeps).
    """

    vehicle_id: str
    pose: np.ndarray
    position_m: np.ndarray
    queries: np.ndarray
    centres: np.ndarray
    scores: np.ndarray
    codes: np.ndarray
    boxes: np.ndarray
    box_scores: np.ndarray
    points: int
    # The pose the agent reports (GNSS/INS, with its error: cosim.scene.localisation);
    # None where it reports the true ``pose``. Messages carry it and the ego aligns with
    # it; the agent's sensing and its ground truth use ``pose``.
    reported_pose: np.ndarray | None = None
    # When its LiDAR captured (sim time, s): None at the frame's time. ``pose`` is its
    # pose then (cosim.scene.capture).
    capture_s: float | None = None
    # With maps (the feature-map methods): the BEV map (D, S, S) and centre logits (S, S)
    # it sends, made from its cloud turned to the ego's heading (the ego's: its own).
    bev: np.ndarray | None = None
    heat: np.ndarray | None = None
    # Its sensor (cosim.scene.fleet): "lidar", "camera" (its queries from CMT-C, and
    # ``points`` 0: it has no LiDAR) or "both" (CMT-L's queries and CMT-C's in one set).
    modality: str = "lidar"

    def captured(self, frame_time_s: float) -> float:
        return frame_time_s if self.capture_s is None else self.capture_s

    @property
    def pose_as_reported(self) -> np.ndarray:
        return self.pose if self.reported_pose is None else self.reported_pose


@dataclass(frozen=True)
class FramePerception:
    """One frame: agents (ego first), ground truth in the ego frame, scene geometry."""

    frame: int
    time_s: float
    agents: list[AgentPerception]
    agent_vehicles: np.ndarray      # (A,) indices into vehicle_boxes
    gt_boxes: np.ndarray            # (G, 7) ego frame
    gt_only_cav: np.ndarray         # (G,) the ego's LiDAR missed it, a CAV's hit it
    vehicle_boxes: np.ndarray       # (V, 7) world frame
    building_boxes: np.ndarray      # (B, 7) world frame
    vehicle_ids: tuple[str, ...] = ()                                   # (V,) SUMO ids
    vehicle_connected: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # (V,)
    timings_s: dict = field(default_factory=dict, compare=False)
    ego_points: np.ndarray | None = None   # (P, 4) the ego's cloud, with maps only

    @property
    def own_box(self) -> np.ndarray:
        """The ego's (7,) box in its sensor frame."""
        world = self.vehicle_boxes[int(self.agent_vehicles[0])][None]
        return transform_boxes(world, invert_pose(self.agents[0].pose))[0]


def _not_computed(view, width: int, modality: str = "lidar") -> AgentPerception:
    """An agent whose stage 1 runs in another process: only its pose (and sensor) is known here."""
    return AgentPerception(
        vehicle_id=view.vehicle_id, pose=view.pose, position_m=view.pose[:3, 3].copy(),
        queries=np.zeros((0, width), np.float32), centres=np.zeros((0, 3), np.float32),
        scores=np.zeros(0, np.float32), codes=np.zeros((0, 8), np.float32),
        boxes=np.zeros((0, 7)), box_scores=np.zeros(0),
        points=len(view.points) if modality != CAMERA else 0, modality=modality)


def perception_key(scenario: Scenario, seed: int, checkpoint_hash: str) -> str:
    """What stage-1 outputs depend on: scene, agents, sensor, evaluation, seed, weights."""
    content = {k: to_dict(getattr(scenario, k)) for k in
               ("network", "traffic", "agents", "lidar", "evaluation", "frame_rate_hz")}
    content["evaluation"].pop("drop_self")      # what the ego reports, not what it perceives
    content["agents"].pop("pose_noise")         # what the agents report, not what they sense
    for section, name, default in (("agents", "sync", "aligned"), ("agents", "age_s", 0.0),
                                   ("traffic", "lane_change_duration_s", 0.0)):
        if content[section].get(name) == default:    # in the key only when set, so the
            content[section].pop(name)               # keys of runs without them stay valid
    if scenario.agents.modality.default:
        content["agents"].pop("modality")
    else:                                            # camera agents: what their cameras are
        content["camera"] = to_dict(scenario.camera)
    content.update(seed=seed, checkpoint=checkpoint_hash, format=CACHE_FORMAT)
    if scenario.model.device != "cpu":  # another device rounds differently
        content["device"] = scenario.model.device
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:16]


def file_hash(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:16]


class Perception:
    """Yields FramePerception per frame, from the cache where it can."""

    def __init__(self, scenario: Scenario, model: CoCMT, *, seed: int, checkpoint_hash: str,
                 use_cache: bool = True, stage1_slots: set[int] | None = None,
                 maps: bool = False):
        self.scenario, self.model, self.seed = scenario, model, seed
        self.maps = maps    # keep every agent's BEV map, heatmap and the ego's points
        # Agent slots (0 = ego) whose stage 1 runs here; None: all. A process that hosts
        # one agent scans every agent (ground truth needs their hits; a scan costs ms)
        # but runs the detector only for its own.
        self.stage1_slots = stage1_slots
        use_cache = use_cache and stage1_slots is None
        if not scenario.agents.modality.default and model.camera is None:
            raise ConfigError("camera agents need a model with a camera detector (CMT-C)",
                              source=scenario.source, path="agents.modality")
        if not scenario.agents.modality.all_lidar and maps:
            raise ConfigError("the feature-map methods send LiDAR BEV maps: every agent must "
                              "carry a LiDAR", source=scenario.source, path="agents.modality")
        self.key = perception_key(scenario, seed, checkpoint_hash)
        self.directory = cache_root() / "perception" / f"{scenario.name}-{self.key}"
        self.use_cache = use_cache
        self.cache_hits = 0

    def frames(self, count: int) -> Iterator[FramePerception]:
        start = 0   # the first frame the cache cannot serve
        available = self._cached(count) if self.use_cache else None
        if available is not None:
            for i in range(available):
                t0 = time.perf_counter()
                frame = self._load(i)
                if frame is None:
                    break
                frame.timings_s["cache_s"] = time.perf_counter() - t0
                self.cache_hits += 1
                yield frame
                start = i + 1
            else:
                return
        yield from self._computed(count, start)

    def _computed(self, count: int, start: int) -> Iterator[FramePerception]:
        """Frames ``start`` to ``count - 1`` from SUMO, LiDAR and stage 1. SUMO steps
        through the frames before ``start`` (the traffic is sequential); their scans are
        skipped, since every noise stream is keyed by its frame."""
        produced = 0
        ground = None   # the road surface, painted once when some agent has cameras
        with Traffic(self.scenario, seed=self.seed) as traffic:
            t0 = time.perf_counter()
            for world in traffic.frames(count):
                produced += 1
                if world.frame < start:
                    t0 = time.perf_counter()
                    continue
                timings = {"sumo_s": time.perf_counter() - t0}
                t1 = time.perf_counter()
                offsets = capture_offsets(world, self.scenario.agents, self.seed,
                                          self.scenario.dt_s)
                views = sense(world, self.scenario.lidar, self.seed,
                              offsets if offsets.any() else None)
                timings["lidar_s"] = time.perf_counter() - t1
                modalities = agent_modalities(world, self.scenario.agents.modality, self.seed)
                cameras = None
                if CAMERA in modalities or BOTH in modalities:
                    t1 = time.perf_counter()
                    ground = ground or ground_map(traffic.scene.net)
                    cameras = photograph(world, self.scenario.camera, ground, self.seed,
                                         offsets if offsets.any() else None,
                                         only={i for i, m in enumerate(modalities) if m != LIDAR
                                               and (self.stage1_slots is None or i in self.stage1_slots)})
                    timings["camera_s"] = time.perf_counter() - t1
                truth = ground_truth(world, views[0].pose, [v.labels for v in views],
                                     self.scenario.evaluation)
                t2 = time.perf_counter()
                agents = [a if not lag else dataclasses.replace(a, capture_s=world.time_s - lag)
                          for a, lag in zip(self._stage1(views, modalities, cameras), offsets)]
                ego_points = views[0].points if self.maps else None
                timings["stage1_s"] = time.perf_counter() - t2
                frame = FramePerception(
                    frame=world.frame, time_s=world.time_s, agents=agents,
                    agent_vehicles=np.array(world.agents), gt_boxes=truth.boxes,
                    gt_only_cav=truth.only_cav_sees, vehicle_boxes=world.vehicle_boxes,
                    building_boxes=world.building_boxes, vehicle_ids=tuple(world.vehicle_ids),
                    vehicle_connected=np.asarray(world.is_cav, bool), timings_s=timings,
                    ego_points=ego_points)
                if self.use_cache:
                    self._store(frame)
                yield frame
                t0 = time.perf_counter()
        if self.use_cache and produced < count:  # the ego left: the scene has no more frames
            (self.directory / "end.json").write_text(json.dumps({"frames": produced}))

    @torch.inference_mode()  # no autograd state at all: faster than no_grad
    def _stage1(self, views, modalities=None, cameras=None) -> list[AgentPerception]:
        model = self.model
        modalities = modalities or (LIDAR,) * len(views)
        ours = [i for i in range(len(views)) if self.stage1_slots is None or i in self.stage1_slots]
        slots = [i for i in ours if modalities[i] != CAMERA]   # a LiDAR
        shots = [i for i in ours if modalities[i] != LIDAR]    # cameras
        # One batched forward per detector.
        det = _cpu(model.detect([torch.from_numpy(views[i].points) for i in slots])) if slots else None
        seen = _cpu(self._photographed(views, cameras, shots)) if shots else None
        if self.maps:
            bev, heat = self._maps(views, slots, det)
        agents = []
        for i, view in enumerate(views):
            if i not in ours:
                agents.append(_not_computed(view, model.config.width, modalities[i]))
                continue
            if modalities[i] == BOTH:   # one set: CMT-L's queries and CMT-C's, ranked together
                out, row = joined_outputs(det, slots.index(i), seen, shots.index(i)), 0
            else:
                out, row = (det, slots.index(i)) if i in slots else (seen, shots.index(i))
            order = torch.argsort(out.scores[row], descending=True)
            boxes, scores = model.single_boxes(out, row)
            maps = {}
            if self.maps:
                slot = slots.index(i)
                maps = dict(bev=bev[slot].numpy(), heat=heat[slot].numpy())
            agents.append(AgentPerception(
                vehicle_id=view.vehicle_id, pose=view.pose, position_m=view.pose[:3, 3].copy(),
                queries=out.queries[row, order].numpy(), centres=out.centres[row, order].numpy(),
                scores=out.scores[row, order].numpy(), codes=out.layer_codes[-1, row, order].numpy(),
                boxes=boxes, box_scores=scores,
                points=len(view.points) if i in slots else 0, modality=modalities[i], **maps))
        return agents

    def _photographed(self, views, cameras, shots: list[int]):
        """CMT-C on the camera agents ``shots``, their outputs in their sensor frames."""
        images = torch.from_numpy(np.stack([cameras[i].images for i in shots]))
        calibration = [camera_inputs(cameras[i].intrinsics, cameras[i].poses, views[i].pose) for i in shots]
        intrinsics, to_sensor = (torch.from_numpy(np.stack(part)).float() for part in zip(*calibration))
        return self.model.detect_images(images, intrinsics, to_sensor)

    def _maps(self, views, slots: list[int], det) -> tuple[torch.Tensor, torch.Tensor]:
        """Each computed agent's BEV map and centre logits as the feature-map methods send
        them (:mod:`cocmt.mapfusion`): the ego's are its stage 1's; a CAV's are made from
        its cloud turned to the ego's heading, one more BEV pass for the CAVs together."""
        bev, heat = det.tokens.clone(), det.heatmap.clone()
        cavs = [row for row, i in enumerate(slots) if i != 0]
        if cavs:
            clouds = [turned_to(torch.from_numpy(views[slots[row]].points), views[slots[row]].pose,
                                views[0].pose) for row in cavs]
            tokens, logits = bev_maps(self.model.detector, clouds)
            bev[cavs], heat[cavs] = tokens.cpu(), logits.cpu()
        return bev, heat

    # ------------------------------------------------------------ cache files

    def _path(self, i: int) -> Path:
        return self.directory / f"{i:06d}.arrays"

    def _maps_path(self, i: int) -> Path:
        return self.directory / f"{i:06d}.maps.arrays"

    def _entry_key(self, i: int) -> str:
        return f"{self.key}/{i:06d}"

    def _cached(self, count: int) -> int | None:
        """Frames the cache can serve for a request of ``count``, or None on a miss."""
        end = self.directory / "end.json"
        if end.exists():
            try:
                count = min(count, int(json.loads(end.read_text())["frames"]))
            except (OSError, ValueError, KeyError, TypeError) as exc:
                log.warning("perception cache %s unreadable (%s): recomputing", end, exc)
                return None
        def held(i: int) -> bool:
            return self._path(i).exists() and (not self.maps or self._maps_path(i).exists())

        return count if all(held(i) for i in range(count)) else None

    def _store(self, frame: FramePerception) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        arrays = {"frame": np.array(frame.frame), "time_s": np.array(frame.time_s),
                  "agent_vehicles": frame.agent_vehicles, "gt_boxes": frame.gt_boxes,
                  "gt_only_cav": frame.gt_only_cav, "vehicle_boxes": frame.vehicle_boxes,
                  "building_boxes": frame.building_boxes,
                  "agent_ids": np.array([a.vehicle_id for a in frame.agents]),
                  "vehicle_ids": np.array(frame.vehicle_ids, dtype=str),
                  "vehicle_connected": frame.vehicle_connected}
        for i, a in enumerate(frame.agents):
            for name in ("pose", "queries", "centres", "scores", "codes", "boxes", "box_scores"):
                arrays[f"{name}_{i}"] = getattr(a, name)
            arrays[f"points_{i}"] = np.array(a.points)
            if a.capture_s is not None:
                arrays[f"capture_s_{i}"] = np.array(a.capture_s)
            if a.modality != LIDAR:   # entries of LiDAR-only runs stay as they were
                arrays[f"modality_{i}"] = np.array(a.modality)
        arrays["entry_key"] = np.array(self._entry_key(frame.frame))
        arrays["check"] = np.array(check_value(arrays))
        write_arrays(self._path(frame.frame), arrays)
        if self.maps:
            maps = {"ego_points": frame.ego_points,
                    "entry_key": np.array(self._entry_key(frame.frame) + "/maps")}
            for i, a in enumerate(frame.agents):
                maps[f"bev_{i}"], maps[f"heat_{i}"] = a.bev, a.heat
            maps["check"] = np.array(check_value(maps))
            write_arrays(self._maps_path(frame.frame), maps)

    def _load(self, i: int) -> FramePerception | None:
        """Entry ``i``, or None (after one warning) when it is not what ``_store`` wrote
        for this key and frame."""
        path = self._path(i)
        try:
            arrays = read_arrays(path)
            problem = _entry_problem(arrays, self._entry_key(i))
            frame = None if problem else _frame(arrays)
            if frame is not None and self.maps:
                path = self._maps_path(i)
                maps = read_arrays(path)
                problem = _entry_problem(maps, self._entry_key(i) + "/maps")
                frame = None if problem else _with_maps(frame, maps)
        except Exception as exc:  # noqa: BLE001 - whatever a damaged file raises, it is a miss
            problem = f"unreadable ({type(exc).__name__}: {' '.join(str(exc).split())})"
        if problem:
            log.warning("perception cache %s: %s; recomputing from frame %d", path, problem, i)
            return None
        return frame


def _cpu(det):
    return dataclasses.replace(det, **{k: v.cpu() for k, v in vars(det).items() if torch.is_tensor(v)})


def check_value(arrays: dict[str, np.ndarray]) -> str:
    """A hash of every array but the check itself: names, dtypes, shapes and bytes."""
    digest = xxhash.xxh3_128()
    for name in sorted(arrays):
        if name == "check":
            continue
        a = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}:{a.dtype.str}:{a.shape};".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


def _entry_problem(arrays: dict[str, np.ndarray], key: str) -> str | None:
    if "entry_key" not in arrays or "check" not in arrays:
        return "no key or check value (an entry of another format)"
    if str(arrays["entry_key"]) != key:
        return f"holds entry {str(arrays['entry_key'])!r}, not {key!r}"
    if str(arrays["check"]) != check_value(arrays):
        return "check value does not match its content"
    return None


def _with_maps(frame: FramePerception, d: dict[str, np.ndarray]) -> FramePerception:
    """``frame`` with the maps of a verified maps entry (see ``Perception._store``)."""
    agents = [dataclasses.replace(a, bev=d[f"bev_{i}"], heat=d[f"heat_{i}"])
              for i, a in enumerate(frame.agents)]
    return dataclasses.replace(frame, agents=agents, ego_points=d["ego_points"])


def _frame(d: dict[str, np.ndarray]) -> FramePerception:
    """A FramePerception from the arrays of a verified entry (see ``Perception._store``)."""
    agents = [AgentPerception(
        vehicle_id=str(vid), pose=d[f"pose_{a}"], position_m=d[f"pose_{a}"][:3, 3].copy(),
        queries=d[f"queries_{a}"], centres=d[f"centres_{a}"], scores=d[f"scores_{a}"],
        codes=d[f"codes_{a}"],
        boxes=d[f"boxes_{a}"], box_scores=d[f"box_scores_{a}"],
        points=int(d[f"points_{a}"]),
        capture_s=float(d[f"capture_s_{a}"]) if f"capture_s_{a}" in d else None,
        modality=str(d[f"modality_{a}"]) if f"modality_{a}" in d else LIDAR)
        for a, vid in enumerate(d["agent_ids"])]
    return FramePerception(
        frame=int(d["frame"]), time_s=float(d["time_s"]), agents=agents,
        agent_vehicles=d["agent_vehicles"], gt_boxes=d["gt_boxes"],
        gt_only_cav=d["gt_only_cav"], vehicle_boxes=d["vehicle_boxes"],
        building_boxes=d["building_boxes"],
        vehicle_ids=tuple(str(v) for v in d["vehicle_ids"]),
        vehicle_connected=d["vehicle_connected"].astype(bool))
