"""Wall time per frame by stage for the intersection (the ego and every CAV in range),
the real-time factor, the speed-up of a re-run from the perception cache, and what the budget
ladder (AP against bandwidth from one run) costs against a single budget.

    .venv/bin/python benchmarks/bench_run.py [--frames 50]

Four runs in one process, one after the other, so every ratio is measured under the
same load: a single budget from an empty cache (SUMO, LiDAR and stage 1 all run), the
default ladder of five budgets from another empty cache, then both again at another
budget and loss rate, reading stage-1 outputs back. The runs write their tables, not
their figures, as a sweep's points do (``--figures`` draws them too); drawing a run's
figures is timed once on its own.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from common import SCENARIO

from cosim.core.config import load_scenario
from cosim.sim.plots import plot_run
from cosim.sim.runner import STAGES, run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=50)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--figures", action="store_true", help="every run draws its figures too")
    parser.add_argument("--camera-share", type=float, default=0.5,
                        help="the mixed fleet's share of camera agents (0: no mixed run)")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        walls, tables = {}, {}
        for label, bw, loss in (("cold", 0.5e6, 0.0), ("cached", 0.2e6, 0.1)):
            for ladder in ((1.0,), None):
                kind = "single" if ladder else "ladder"
                name = f"{label} {kind}"
                os.environ["COSIM_CACHE"] = str(Path(tmp) / f"cache-{kind}")
                overrides = {"channel.loss.model": "bernoulli", "channel.loss.probability": loss}
                if ladder:
                    overrides["run.ladder"] = list(ladder)
                scenario = load_scenario(SCENARIO, overrides)
                t0 = time.perf_counter()
                result = run(scenario, out=Path(tmp) / name.replace(" ", "-"), budget_bits=bw,
                             frames=args.frames, figures=args.figures)
                walls[name] = time.perf_counter() - t0
                if name == "cold ladder":
                    t0 = time.perf_counter()
                    plot_run(result, scenario)
                    figures_s = time.perf_counter() - t0
                tables[name] = result.timings
                senders = float(result.frames.agents.mean()) - 1
        if args.camera_share:
            os.environ["COSIM_CACHE"] = str(Path(tmp) / "cache-mixed")
            share = args.camera_share
            scenario = load_scenario(SCENARIO, {"agents.modality.camera": share,
                                                "agents.modality.lidar": 1.0 - share,
                                                "agents.modality.ego": "fleet"})
            t0 = time.perf_counter()
            result = run(scenario, out=Path(tmp) / "mixed", budget_bits=0.5e6, frames=args.frames,
                         figures=args.figures)
            walls["mixed single"] = time.perf_counter() - t0
            tables["mixed single"] = result.timings
        frames = len(tables["cold single"])
    budgets = len(scenario.run.ladder)
    print(f"intersection, {frames} frames, the ego and {senders:.1f} CAVs in range a frame, "
          f"{args.threads} torch threads; ladder of {budgets} budgets")
    print(f"{'stage':<10}" + "".join(f"{n + ' ms/frame':>23}" for n in walls))
    for stage in STAGES:
        print(f"{stage[:-2]:<10}" + "".join(f"{t[stage].mean() * 1e3:>23.1f}"
                                             for t in tables.values()))
    sim_s = frames * 0.1
    print(f"{'wall total':<10}" + "".join(f"{w / frames * 1e3:>23.1f}" for w in walls.values()))
    print("real-time factor (sim s / wall s): " + ", ".join(
        f"{n} {sim_s / w:.2f}" for n, w in walls.items()))
    print(f"drawing a run's figures (the ladder's): {figures_s:.1f} s, "
          f"{'in' if args.figures else 'not in'} the wall times above")
    print(f"cached re-run speed-up (single budget): "
          f"{walls['cold single'] / walls['cached single']:.1f}x")
    print(f"ladder / single wall time: cold {walls['cold ladder'] / walls['cold single']:.2f}x, "
          f"cached {walls['cached ladder'] / walls['cached single']:.2f}x")
    extra = {label: (walls[f"{label} ladder"] / walls[f"{label} single"] - 1) / (budgets - 1)
             for label in ("cold", "cached")}
    print(f"each of the ladder's {budgets - 1} extra budgets costs, of a single-budget run: "
          f"cold {extra['cold']:.0%}, cached {extra['cached']:.0%}")
    if args.camera_share:
        mixed = tables["mixed single"]
        print(f"mixed fleet ({args.camera_share:.0%} on cameras): render "
              f"{mixed['camera_s'].mean() * 1e3:.1f} ms/frame, "
              f"stage 1 {mixed['stage1_s'].mean() * 1e3:.1f} ms/frame against "
              f"{tables['cold single']['stage1_s'].mean() * 1e3:.1f} all on LiDAR; wall "
              f"{walls['mixed single'] / walls['cold single']:.2f}x the all-LiDAR cold run")

if __name__ == "__main__":
    main()
