"""The gains of late_compensated's tracking filter, on a validation seed.

AP@0.7 of late fusion and of compensated late fusion for each (alpha, beta), at message
ages of 100 and 200 ms and at the standard noisy setting (0.2 m / 0.2 deg, 100 ms);
ideal channel, k = 50. Gains 1 / 1 are the difference of the last two positions.

    .venv/bin/python benchmarks/bench_compensation.py [--seed 100] [--frames 60]
        [--gains 1/1,0.5/0.2,0.3/0.05]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from common import IDEAL_CHANNEL, SCENARIO

from cosim.core.config import load_scenario
from cosim.sim import compensation
from cosim.sim.runner import run

SETTINGS = {"age 100 ms": {"agents.age": "100ms"},
            "age 200 ms": {"agents.age": "200ms"},
            "0.2 m / 0.2 deg, 100 ms": {"agents.age": "100ms", "agents.pose_noise.xy": "0.2m",
                                        "agents.pose_noise.yaw": "0.2deg"}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--gains", default="1/1,0.5/0.2,0.3/0.05", help="alpha/beta, ...")
    args = parser.parse_args()
    for text in args.gains.split(","):
        alpha, beta = (float(x) for x in text.split("/"))
        compensation.ALPHA, compensation.BETA = alpha, beta   # what new Tracks take
        cells = []
        for name, extra in SETTINGS.items():
            scenario = load_scenario(SCENARIO, {**IDEAL_CHANNEL, "model.k_max": 50,
                                                "run.ladder": [1.0],
                                                "run.methods": ["late", "late_compensated"],
                                                **extra})
            with tempfile.TemporaryDirectory() as out:
                summary = run(scenario, out=Path(out), budget_bits=10e6, frames=args.frames,
                              seed=args.seed, figures=False).summary["methods"]
            cells.append(f"{name}: late {summary['late']['ap70']:.3f}, compensated "
                         f"{summary['late_compensated']['ap70']:.3f}")
        mean = sum(float(c.rsplit(" ", 1)[1]) for c in cells) / len(cells)
        print(f"gains {alpha:g} / {beta:g}: " + "; ".join(cells) + f"; mean {mean:.3f}",
              flush=True)


if __name__ == "__main__":
    main()
