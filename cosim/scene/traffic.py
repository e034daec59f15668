"""SUMO traffic through libsumo: the only module that imports libsumo.

Wraps libsumo's camelCase API and converts SUMO's conventions once: SUMO reports
a vehicle's front-bumper midpoint and a compass angle (degrees, clockwise from
north); everything above this module sees box centres and yaw in radians,
counter-clockwise from +x.
"""

from __future__ import annotations

import hashlib
import logging
import math
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from cosim.core.config import AgentsConfig, Scenario
from cosim.core.errors import SumoError
from cosim.scene.capture import oldest_s
from cosim.scene.network import SceneFiles, build_scene
from cosim.scene.world import WorldState

log = logging.getLogger(__name__)


def sumo_to_box(front_x: float, front_y: float, ground_z: float, angle_deg: float,
                length: float, width: float, height: float) -> tuple[float, ...]:
    """SUMO front-bumper midpoint + compass angle -> box (x, y, z, l, w, h, yaw).

    The compass angle runs clockwise from north (+y), so yaw = 90 deg - angle; the
    centre lies half a length behind the bumper along the heading, and half a height
    above the road.
    """
    yaw = math.radians(90.0 - angle_deg)
    yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    cx = front_x - 0.5 * length * math.cos(yaw)
    cy = front_y - 0.5 * length * math.sin(yaw)
    return (cx, cy, ground_z + 0.5 * height, length, width, height, yaw)


def is_cav(vehicle_id: str, vehicle_class: str, seed: int, share: float,
           classes: tuple[str, ...]) -> bool:
    """Whether a vehicle carries the V2V unit: a stable draw per (seed, id), not global state."""
    if vehicle_class not in classes:
        return False
    digest = hashlib.blake2b(f"{seed}:{vehicle_id}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") / 2**64 < share


def select_cavs(boxes: np.ndarray, cav_flags: np.ndarray, ego: int,
                agents: AgentsConfig) -> tuple[int, ...]:
    """CAVs within communication range of the ego, nearest first: every one of them (at
    most ``max_senders``) when all in range transmit, else the L-1 the ego can fuse."""
    d = np.hypot(boxes[:, 0] - boxes[ego, 0], boxes[:, 1] - boxes[ego, 1])
    candidates = np.flatnonzero(cav_flags & (d <= agents.comm_range_m))
    candidates = candidates[candidates != ego]
    order = candidates[np.lexsort((candidates, d[candidates]))]  # distance, then index
    return tuple(int(i) for i in order[: agents.cav_slots])


@dataclass
class _Snapshot:
    ids: tuple[str, ...]
    classes: tuple[str, ...]
    boxes: np.ndarray
    speeds: np.ndarray
    cav: np.ndarray


class Traffic:
    """One SUMO simulation (libsumo allows one per process); use as a context manager.

    ``frames()`` yields a :class:`WorldState` per 0.1 s step once the warm-up is
    over and an ego is chosen, for as long as the ego stays in the scene.
    """

    _open = False

    def __init__(self, scenario: Scenario, seed: int | None = None):
        self.scenario = scenario
        self.seed = scenario.seed if seed is None else seed
        self.scene: SceneFiles = build_scene(scenario)
        self.time_s = 0.0
        self._libsumo = None

    def __enter__(self) -> "Traffic":
        import libsumo

        if Traffic._open:
            raise SumoError("a SUMO simulation is already open in this process (libsumo "
                            "allows one); close it first")
        args = ["sumo", "-c", str(self.scene.sumocfg), "--seed", str(self.seed),
                "--step-length", f"{self.scenario.dt_s:g}", "--no-step-log", "true",
                "--no-warnings", "true", "--collision.action", "warn",
                "--time-to-teleport", "-1"]
        if self.scenario.traffic.lane_change_duration_s > 0:
            args += ["--lanechange.duration", f"{self.scenario.traffic.lane_change_duration_s:g}"]
        try:
            libsumo.start(args)
        except Exception as exc:  # libsumo raises its own TraCIException types
            raise SumoError(f"SUMO failed to start {self.scene.sumocfg}: {exc}") from None
        Traffic._open = True
        self._libsumo = libsumo
        self.time_s = 0.0
        return self

    def __exit__(self, *exc_info: object) -> None:
        if self._libsumo is not None:
            self._libsumo.close()
            self._libsumo = None
            Traffic._open = False

    # ------------------------------------------------------------ stepping

    def step(self) -> None:
        self._libsumo.simulationStep()
        self.time_s = self._libsumo.simulation.getTime()

    def snapshot(self) -> _Snapshot:
        """Every vehicle in the scene, sorted by id, converted to boxes."""
        vehicle = self._libsumo.vehicle
        ids = tuple(sorted(vehicle.getIDList()))
        agents = self.scenario.agents
        classes, boxes, speeds, cav = [], [], [], []
        for vid in ids:
            x, y, z = vehicle.getPosition3D(vid)
            vclass = vehicle.getTypeID(vid)
            boxes.append(sumo_to_box(x, y, z, vehicle.getAngle(vid), vehicle.getLength(vid),
                                     vehicle.getWidth(vid), vehicle.getHeight(vid)))
            speeds.append(vehicle.getSpeed(vid))
            classes.append(vclass)
            cav.append(is_cav(vid, vclass, self.seed, self.scenario.traffic.cav_share,
                              agents.cav_classes))
        return _Snapshot(ids, tuple(classes), np.asarray(boxes, dtype=np.float64).reshape(-1, 7),
                         np.asarray(speeds, dtype=np.float64), np.asarray(cav, dtype=bool))

    def frames(self, max_frames: int | None = None, *, follow_next_ego: bool = False
               ) -> Iterator[WorldState]:
        """Warm up, choose the ego, then yield frames while the ego is in the scene.

        With ``follow_next_ego`` a new ego is chosen when the current one leaves,
        so a long dataset can span several egos' passes through the scene.
        """
        traffic = self.scenario.traffic
        for _ in range(int(round(traffic.warmup_s / self.scenario.dt_s))):
            self.step()
        limit = int(round(traffic.max_duration_s / self.scenario.dt_s))
        ego_id: str | None = None
        used: set[str] = set()
        inside_before = self._inside(self.snapshot())
        frame = 0
        past: deque = deque(maxlen=self.history_steps)
        for _ in range(limit if not follow_next_ego else 10**9):
            if max_frames is not None and frame >= max_frames:
                return
            self.step()
            snap = self.snapshot()
            history = tuple(past)
            if past.maxlen:
                past.append((self.time_s, snap.ids, snap.boxes))
            if ego_id is not None and ego_id not in snap.ids:
                log.info("ego %s left the scene at t=%.1f s", ego_id, self.time_s)
                if not follow_next_ego:
                    return
                ego_id = None
            inside = self._inside(snap)
            if ego_id is None:
                ego_id = self._choose_ego(snap, inside, inside_before, used)
                if ego_id is not None:
                    used.add(ego_id)
                    log.info("ego %s chosen at t=%.1f s", ego_id, self.time_s)
            inside_before = inside
            if ego_id is None:
                if self._libsumo.simulation.getMinExpectedNumber() == 0:
                    raise SumoError("the scene emptied before an ego could be chosen")
                continue
            ego = snap.ids.index(ego_id)
            yield WorldState(
                frame=frame, time_s=self.time_s, vehicle_ids=snap.ids,
                vehicle_classes=snap.classes, vehicle_boxes=snap.boxes,
                speeds_mps=snap.speeds, is_cav=snap.cav, building_boxes=self.scene.buildings,
                ego=ego, cavs=select_cavs(snap.boxes, snap.cav, ego, self.scenario.agents),
                history=history)
            frame += 1
        if not used:
            raise SumoError(f"no ego found within {traffic.max_duration_s:g} s after warm-up "
                            f"(agents.ego = {self.scenario.agents.ego!r})")

    @property
    def history_steps(self) -> int:
        """SUMO steps a frame keeps of the scene before it: enough for the oldest capture
        the scenario's agents may make (cosim.scene.capture), none when all are aligned."""
        oldest = oldest_s(self.scenario.agents, self.scenario.dt_s)
        return math.ceil(oldest / self.scenario.dt_s - 1e-9) + 1 if oldest > 0 else 0

    def _inside(self, snap: _Snapshot) -> set[str]:
        cx, cy = self.scene.centre_xy
        d = np.hypot(snap.boxes[:, 0] - cx, snap.boxes[:, 1] - cy)
        radius = self.scenario.agents.area_radius_m
        return {vid for vid, di in zip(snap.ids, d) if di <= radius}

    def _choose_ego(self, snap: _Snapshot, inside: set[str], inside_before: set[str],
                    used: set[str]) -> str | None:
        wanted = self.scenario.agents.ego
        if wanted != "auto":
            if wanted in used:
                return None
            return wanted if wanted in snap.ids else None
        entered = sorted(vid for vid, cav in zip(snap.ids, snap.cav)
                         if cav and vid in inside and vid not in inside_before and vid not in used)
        return entered[0] if entered else None
