"""Speed of the evaluation geometry: rotated BEV IoU, NMS, per-frame AP matching.

Run: .venv/bin/python benchmarks/bench_eval.py
Prints one row per case: median milliseconds over repeated calls (after a warm-up
call that compiles the numba kernels).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np

from cocmt.boxes import bev_iou, nms_bev
from cocmt.evaluate import APAccumulator


def random_cars(rng: np.random.Generator, n: int, half_extent_m: float) -> np.ndarray:
    return np.column_stack([
        rng.uniform(-half_extent_m, half_extent_m, (n, 2)), rng.uniform(0.5, 1.0, n),
        rng.uniform(3.5, 5.0, n), rng.uniform(1.6, 2.1, n), rng.uniform(1.4, 1.9, n),
        rng.uniform(-np.pi, np.pi, n),
    ])


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    fn()  # compile / warm caches
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def main() -> None:
    rng = np.random.default_rng(0)
    scene = random_cars(rng, 300, 50.0)  # 300 decoded queries over a 100 m square
    gt = scene[:100] + rng.normal(0.0, 0.3, (100, 7)) * [1, 1, 0, 0, 0, 0, 0.1]
    crowd = random_cars(rng, 300, 3.0)  # worst case: every pair passes the circle test

    def ap_100_frames() -> None:
        acc = APAccumulator()
        for _ in range(100):
            acc.add(scene[:60], np.linspace(0.9, 0.3, 60), gt[:40])
        acc.ap()

    rows = [
        ("bev_iou 300x100, 100 m scene", median_ms(lambda: bev_iou(scene, gt), 200)),
        ("bev_iou 300x100, all pairs overlap", median_ms(lambda: bev_iou(crowd, crowd[:100]), 20)),
        ("nms_bev 300 boxes, 100 m scene", median_ms(
            lambda: nms_bev(scene, np.linspace(1, 0, 300), 0.15), 50)),
        ("APAccumulator 100 frames x 60 det x 40 gt", median_ms(ap_100_frames, 5)),
    ]
    width = max(len(name) for name, _ in rows)
    print(f"{'case':<{width}}  median ms")
    for name, ms in rows:
        print(f"{name:<{width}}  {ms:9.3f}")


if __name__ == "__main__":
    main()
