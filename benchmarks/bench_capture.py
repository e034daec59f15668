"""What interpolating SUMO's states between steps misses, and how far cars jump sideways.

A CAV that captures between two of SUMO's 100 ms steps senses the scene interpolated
between them (cosim/scene/capture.py). Against what: SUMO run at twice the rate gives a
state at every midpoint; interpolating its even steps (100 ms apart) at the odd ones
and comparing with the odd steps themselves is the interpolation's error alone, on one
trajectory. The same trajectories give the largest sideways move of a car in one step
(SUMO's lane changes are instantaneous by default).

    .venv/bin/python benchmarks/bench_capture.py [--frames 400] [--seed 0]
        [--set traffic.warmup=60s ...]
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from common import SCENARIO

from cosim.core.config import load_scenario, parse_override
from cosim.scene.capture import boxes_at
from cosim.scene.traffic import Traffic
from cosim.scene.world import wrap_angle


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=400, help="20 Hz steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], type=parse_override,
                        metavar="KEY.PATH=VALUE")
    args = parser.parse_args()
    scenario = load_scenario(SCENARIO, {"frame_rate": "20Hz", **dict(args.set)})
    with Traffic(scenario, seed=args.seed) as traffic:
        frames = list(traffic.frames(args.frames))
    position, heading, sideways = [], [], []
    for before, mid, after in zip(frames[0::2], frames[1::2], frames[2::2]):
        # the scene at the 100 ms steps either side, and the 20 Hz state between them
        world = dataclasses.replace(after, history=((before.time_s, before.vehicle_ids,
                                                     before.vehicle_boxes),))
        guess = boxes_at(world, mid.time_s)
        ids = [i for i, vid in enumerate(after.vehicle_ids)
               if vid in mid.vehicle_ids and vid in before.vehicle_ids]
        truth = np.array([mid.vehicle_boxes[mid.vehicle_ids.index(after.vehicle_ids[i])]
                          for i in ids]).reshape(-1, 7)
        position.append(np.hypot(*(guess[ids, :2] - truth[:, :2]).T))
        heading.append(np.abs(wrap_angle(guess[ids, 6] - truth[:, 6])))
        # sideways move over one 100 ms step, in the car's own frame at the earlier step
        prev = np.array([before.vehicle_boxes[before.vehicle_ids.index(after.vehicle_ids[i])]
                         for i in ids]).reshape(-1, 7)
        step = after.vehicle_boxes[ids, :2] - prev[:, :2]
        sideways.append(np.abs(-np.sin(prev[:, 6]) * step[:, 0] + np.cos(prev[:, 6]) * step[:, 1]))
    position, heading, sideways = map(np.concatenate, (position, heading, sideways))
    print(f"{len(position)} vehicle-midpoints over {frames[-1].time_s - frames[0].time_s:.1f} s "
          f"(seed {args.seed}):")
    for name, values, unit in (("position error", position, "m"),
                               ("heading error", np.degrees(heading), "deg")):
        print(f"  {name}: median {np.median(values):.4f}, p99 {np.percentile(values, 99):.4f}, "
              f"max {values.max():.4f} {unit}")
    print(f"  largest sideways move in one 100 ms step: {sideways.max():.3f} m "
          f"(p99.9 {np.percentile(sideways, 99.9):.3f} m)")


if __name__ == "__main__":
    main()
