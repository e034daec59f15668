"""When each agent's LiDAR captures, and the scene as it was at that instant.

The ego captures at the frame's time t. A CAV captures ``agents.age`` earlier, and with
``agents.sync: random_phase`` earlier still by the offset of its own LiDAR's phase
behind the ego's: each vehicle's phase is drawn once (per seed and vehicle) in
[0, frame period), so a CAV's latest sweep is (phase_ego - phase_cav) mod period old.

SUMO moves the traffic in steps of one frame period. The scene at a time between two
steps is the linear interpolation of the two: positions along the line, the heading
along the shorter turn. A vehicle that entered the scene between the two steps is in
the sweep from their midpoint on; before, it is left out (moved far below the ground).
``benchmarks/bench_capture.py`` measures what the interpolation misses against SUMO
stepped at the capture instants.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cosim.core.config import AgentsConfig
from cosim.core.seeding import stream
from cosim.scene.world import WorldState, wrap_angle

# Where a vehicle that was not in the scene at a capture time goes: no ray reaches it.
ABSENT_Z_M = -1.0e4


def oldest_s(agents: AgentsConfig, period_s: float) -> float:
    """The longest a CAV's capture may precede the frame's time."""
    return agents.age_s + (period_s if agents.sync == "random_phase" else 0.0)


def phase_s(seed: int, vehicle_id: str, period_s: float) -> float:
    """The vehicle's LiDAR phase in [0, period): when in each frame period it captures."""
    return float(stream(seed, "lidar-phase", vehicle_id).uniform(0.0, period_s))


def capture_offsets(world: WorldState, agents: AgentsConfig, seed: int,
                    period_s: float) -> np.ndarray:
    """(A,) how long before the frame's time each agent captured, ego first (0)."""
    offsets = np.zeros(len(world.agents))
    if agents.sync == "random_phase":
        ego = phase_s(seed, world.ego_id, period_s)
        for i, vehicle in enumerate(world.cavs, start=1):
            lag = (ego - phase_s(seed, world.vehicle_ids[vehicle], period_s)) % period_s
            offsets[i] = lag
    offsets[1:] += agents.age_s
    return offsets


def boxes_at(world: WorldState, time_s: float) -> np.ndarray:
    """(V, 7) the frame's vehicles as they were at ``time_s`` (at most the frame's time),
    interpolated between the steps of ``world.history``; vehicles not yet in the scene
    then lie at ``ABSENT_Z_M``. Past the oldest step kept, the oldest step's boxes."""
    steps = [*world.history, (world.time_s, world.vehicle_ids, world.vehicle_boxes)]
    if time_s >= world.time_s - 1e-9 or len(steps) == 1:
        return world.vehicle_boxes.copy()
    times = np.array([s[0] for s in steps])
    later = int(np.searchsorted(times, time_s - 1e-9))
    if later == 0:
        return _aligned(world, steps[0])
    before, after = _aligned(world, steps[later - 1]), _aligned(world, steps[later])
    w = (time_s - times[later - 1]) / (times[later] - times[later - 1])
    out = before + w * (after - before)
    out[:, 6] = wrap_angle(before[:, 6] + w * wrap_angle(after[:, 6] - before[:, 6]))
    # a vehicle found in one of the two steps only is as the nearer of them has it
    one = (before[:, 2] == ABSENT_Z_M) | (after[:, 2] == ABSENT_Z_M)
    out[one] = after[one] if w > 0.5 else before[one]
    return out


def _aligned(world: WorldState, step) -> np.ndarray:
    """A step's boxes in the order of the frame's vehicles (absent ones below ground)."""
    _, ids, boxes = step
    if ids == world.vehicle_ids:
        return boxes.copy()
    out = world.vehicle_boxes.copy()
    out[:, 2] = ABSENT_Z_M
    where = {vid: i for i, vid in enumerate(ids)}
    for i, vid in enumerate(world.vehicle_ids):
        j = where.get(vid)
        if j is not None:
            out[i] = boxes[j]
    return out


def world_at(world: WorldState, time_s: float) -> WorldState:
    """The frame's scene at ``time_s``: the same vehicles and agents, moved."""
    if time_s >= world.time_s - 1e-9:
        return world
    return dataclasses.replace(world, time_s=time_s, vehicle_boxes=boxes_at(world, time_s),
                               history=())
