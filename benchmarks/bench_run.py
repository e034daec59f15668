"""Wall time per frame by stage for the intersection (ego + 4 CAVs), the real-time
factor, and the speed-up of a re-run at another budget from the perception cache.

    .venv/bin/python benchmarks/bench_run.py [--frames 50]

The first run starts from an empty cache (SUMO, LiDAR and stage 1 all run); the
second, at another budget and loss rate, reads stage-1 outputs back. Both in one
process, one after the other, so the ratio is measured under the same load.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from common import SCENARIO

from cosim.core.config import load_scenario
from cosim.sim.runner import STAGES, run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=50)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["COSIM_CACHE"] = str(Path(tmp) / "cache")
        walls = {}
        tables = {}
        for label, bw, loss in (("cold", 0.5e6, 0.0), ("cached", 0.2e6, 0.1)):
            overrides = {"channel.loss.model": "bernoulli", "channel.loss.probability": loss}
            scenario = load_scenario(SCENARIO, overrides)
            t0 = time.perf_counter()
            result = run(scenario, out=Path(tmp) / label, budget_bits=bw, frames=args.frames)
            walls[label] = time.perf_counter() - t0
            tables[label] = result.timings
        frames = len(tables["cold"])
    print(f"intersection, {frames} frames, ego + up to 4 CAVs, {args.threads} torch threads")
    print(f"{'stage':<10}{'cold ms/frame':>15}{'cached ms/frame':>17}")
    for stage in STAGES:
        cold = tables["cold"][stage].mean() * 1e3
        warm = tables["cached"][stage].mean() * 1e3
        print(f"{stage[:-2]:<10}{cold:>15.1f}{warm:>17.1f}")
    sim_s = frames * 0.1
    print(f"{'wall total':<10}{walls['cold'] / frames * 1e3:>15.1f}{walls['cached'] / frames * 1e3:>17.1f}")
    print(f"real-time factor (sim s / wall s): cold {sim_s / walls['cold']:.2f}, "
          f"cached {sim_s / walls['cached']:.2f}")
    print(f"cached re-run speed-up: {walls['cold'] / walls['cached']:.1f}x")


if __name__ == "__main__":
    main()
