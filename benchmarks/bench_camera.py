"""Camera render cost per frame on the intersection, beside the LiDAR's, in one run.

SUMO drives the scenario; every frame, every agent (the ego and each CAV on the air) is
scanned by its LiDAR (``cosim.scene.sensing.sense``) and photographed by its cameras
(``cosim.scene.sensing.photograph``, the scenario's ``camera`` section with
``enabled: true``), one after the other, so their ratio is measured under the same load.
The road-surface raster (``cosim.scene.ground``) is built once per scene and timed apart.
The first frame compiles the kernels and is not counted.

    .venv/bin/python benchmarks/bench_camera.py [--frames 30] [--seed 0]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from common import SCENARIO

from cosim.core.config import load_scenario
from cosim.scene.ground import ground_map
from cosim.scene.sensing import photograph, sense
from cosim.scene.traffic import Traffic


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    scenario = load_scenario(SCENARIO, {"camera.enabled": True})
    cfg = scenario.camera
    lidar_ms, camera_ms, agents = [], [], []
    with Traffic(scenario, seed=args.seed) as traffic:
        t0 = time.perf_counter()
        ground = ground_map(traffic.scene.net)
        ground_s = time.perf_counter() - t0
        for i, world in enumerate(traffic.frames(args.frames + 1)):
            t0 = time.perf_counter()
            sense(world, scenario.lidar, args.seed)
            t1 = time.perf_counter()
            shots = photograph(world, cfg, ground, args.seed)
            t2 = time.perf_counter()
            if i == 0:
                continue   # compiles the kernels
            lidar_ms.append(1e3 * (t1 - t0))
            camera_ms.append(1e3 * (t2 - t1))
            agents.append(len(shots))
    rays = cfg.width * cfg.height * len(cfg.mounts)
    per_agent = np.array(camera_ms) / np.array(agents)
    print(f"{len(camera_ms)} frames of {SCENARIO.name}, seed {args.seed}; {statistics.mean(agents):.1f} "
          f"agents a frame; {len(cfg.mounts)} cameras of {cfg.width} x {cfg.height} px each "
          f"({rays:,} rays an agent)")
    print(f"road-surface raster: {ground.materials.shape[1]} x {ground.materials.shape[0]} cells "
          f"of {ground.cell_m} m, built in {ground_s:.2f} s once per scene")
    print(f"cameras, every agent: {statistics.mean(camera_ms):7.1f} ms a frame "
          f"(median {statistics.median(camera_ms):.1f}); {per_agent.mean():.1f} ms an agent, "
          f"{rays / per_agent.mean() / 1e3:.2f} M rays/s")
    print(f"LiDAR, every agent:   {statistics.mean(lidar_ms):7.1f} ms a frame "
          f"(median {statistics.median(lidar_ms):.1f})")
    print(f"cameras / LiDAR: {statistics.mean(camera_ms) / statistics.mean(lidar_ms):.2f}x")


if __name__ == "__main__":
    main()
