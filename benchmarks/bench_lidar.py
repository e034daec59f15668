"""LiDAR speed: the compiled, culled kernel against the naive numpy cast, one core.

Builds an 80-box scene (76 vehicles on the arms of a 4-way junction, two lanes each
way, and a building on each corner), sweeps it from a car approaching the junction,
and prints rays/s and ms per scan for both, after checking that both find the same
hits with noise and dropout off.

    .venv/bin/python benchmarks/bench_lidar.py [--repeats 50] [--naive-repeats 3]
"""

from __future__ import annotations

import os

# One core: pin every thread pool before numpy/numba load.
for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numba  # noqa: E402
import numpy as np  # noqa: E402

from cosim import lidar  # noqa: E402
from cosim.core.config import LidarConfig  # noqa: E402

LANE_WIDTH_M = 3.2
SIZES = {"car": (4.5, 1.8, 1.5), "van": (5.0, 2.0, 2.2), "truck": (8.0, 2.5, 3.5),
         "bus": (12.0, 2.5, 3.2)}
MIX = {"car": 0.7, "van": 0.15, "truck": 0.1, "bus": 0.05}


def junction_scene(rng: np.random.Generator, n_vehicles: int = 76) -> tuple[np.ndarray, int, int]:
    """(boxes, ego index, building count): vehicles first, then four corner buildings.

    Right-hand traffic on two crossing roads (x and y axes), two lanes each way; the
    ego is a car in the inner eastbound lane, 20 m before the junction centre.
    """
    classes, shares = list(MIX), np.array(list(MIX.values()))
    lanes = []   # (heading yaw, lateral offset): driving towards or away from the centre
    for yaw in (0.0, np.pi / 2, np.pi, -np.pi / 2):
        for k in (0.5, 1.5):
            lanes.append((yaw, -k * LANE_WIDTH_M))     # right of the heading
    ego = [-20.0, -0.5 * LANE_WIDTH_M, 0.75, 4.5, 1.8, 1.5, 0.0]
    candidates = []
    for yaw, lateral in lanes:
        for side in (-1.0, 1.0):       # the arm before and after the junction
            s = 14.0 + rng.uniform(0.0, 6.0)
            while s < 100.0:
                l, w, h = SIZES[classes[rng.choice(len(classes), p=shares / shares.sum())]]
                s += l / 2
                along, c, sn = side * s, np.cos(yaw), np.sin(yaw)
                x, y = along * c - lateral * sn, along * sn + lateral * c
                clear_of_ego = abs(x - ego[0]) > (l + ego[3]) / 2 + 1.0 or abs(y - ego[1]) > 1.0
                if clear_of_ego:
                    candidates.append([x, y, h / 2, l, w, h, yaw])
                s += l / 2 + rng.uniform(3.0, 15.0)
    pick = rng.choice(len(candidates), size=n_vehicles - 1, replace=False)
    vehicles = np.array([ego] + [candidates[i] for i in sorted(pick)])
    edge = 2 * LANE_WIDTH_M + 4.0 + 20.0     # road edge + setback + half a 40 m block
    buildings = np.array([[sx * edge, sy * edge, 7.5, 40.0, 40.0, 15.0, 0.0]
                          for sx in (-1, 1) for sy in (-1, 1)])
    return np.concatenate([vehicles, buildings]), 0, len(buildings)


def timed(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--naive-repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    numba.set_num_threads(1)

    rng = np.random.default_rng(args.seed)
    boxes, ego, n_buildings = junction_scene(rng)
    cfg = LidarConfig()
    clean = dataclasses.replace(cfg, range_noise_m=0.0, dropout=0.0)
    pose = lidar.sensor_pose(boxes[ego], cfg.mount_height_m)
    refl = lidar.materials(len(boxes) - n_buildings, n_buildings)

    t0 = time.perf_counter()
    lidar.scan(boxes, pose, cfg, rng, exclude=ego, reflectivity=refl)
    first_s = time.perf_counter() - t0

    fast = lidar.cast(boxes, pose, clean, exclude=ego)
    naive = lidar.cast_naive(boxes, pose, clean, exclude=ego)
    same_label = float(np.mean(fast.labels == naive.labels))
    both = (fast.labels != lidar.MISS) & (naive.labels != lidar.MISS)
    range_err = float(np.max(np.abs(fast.ranges[both] - naive.ranges[both]), initial=0.0))

    cast_s = timed(lambda: lidar.cast(boxes, pose, clean, exclude=ego), args.repeats)
    scan_s = timed(lambda: lidar.scan(boxes, pose, cfg, rng, exclude=ego, reflectivity=refl),
                   args.repeats)
    naive_s = timed(lambda: lidar.cast_naive(boxes, pose, clean, exclude=ego),
                    args.naive_repeats)

    sweep = lidar.scan(boxes, pose, cfg, rng, exclude=ego, reflectivity=refl)
    seen = sweep.points_per_box(len(boxes))
    rays = cfg.rays
    print(f"scene: {len(boxes)} boxes ({len(boxes) - n_buildings} vehicles, {n_buildings} "
          f"buildings), {rays:,} rays ({cfg.beams} x {cfg.azimuth_steps}), range {cfg.range_m:g} m,"
          f" numba threads {numba.get_num_threads()}")
    print(f"first scan (numba compile, or load from its disk cache): {first_s * 1e3:.0f} ms")
    print(f"{'method':34s} {'ms/scan (median)':>17s} {'min ms':>8s} {'rays/s':>14s} {'n':>4s}")
    for name, times in (("numba kernel, culled (cast)", cast_s),
                        ("full scan (cast+noise+dropout)", scan_s),
                        ("naive numpy, every box (cast)", naive_s)):
        med = statistics.median(times)
        print(f"{name:34s} {med * 1e3:17.2f} {min(times) * 1e3:8.2f} {rays / med:14,.0f} "
              f"{len(times):4d}")
    speedup = statistics.median(naive_s) / statistics.median(cast_s)
    print(f"speed-up of the kernel over naive: {speedup:.0f}x")
    print(f"agreement (noise 0, dropout 0): same label on {same_label * 100:.4f} % of rays, "
          f"max range difference {range_err:.2e} m")
    print(f"one scan: {len(sweep.points):,} points, {int(np.sum(sweep.labels == lidar.GROUND)):,} "
          f"ground, {int(np.count_nonzero(seen[:len(boxes) - n_buildings]))} of "
          f"{len(boxes) - n_buildings - 1} other vehicles seen")
    if same_label < 0.999 or range_err > 1e-4:
        raise SystemExit("kernel and naive cast disagree")


if __name__ == "__main__":
    main()
