"""AP table of the shipped checkpoint on the held-out intersection frames, k = 50.

No fusion, late fusion and CoCMT (per-fragment and whole-message) on the same frames,
over an ideal channel, with the Mb each sends per CAV message.

    .venv/bin/python benchmarks/bench_ap.py [--frames 200] [--checkpoint PATH]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from common import IDEAL_CHANNEL, SCENARIO, TEST_SEED

from cosim.cli import format_summary
from cosim.config import load_scenario
from cosim.runner import run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--k", type=int, default=50)
    parser.add_argument("--checkpoint", default=None)
    args = parser.parse_args()
    overrides = {**IDEAL_CHANNEL, "model.k_max": args.k}
    if args.checkpoint:
        overrides["model.checkpoint"] = str(Path(args.checkpoint).resolve())
    scenario = load_scenario(SCENARIO, overrides)
    with tempfile.TemporaryDirectory() as out:
        result = run(scenario, out=Path(out), budget_bits=10e6, frames=args.frames,
                     seed=TEST_SEED, progress=True)
    print(format_summary(result.summary))
    s = result.summary["methods"]
    print(f"\nAP@0.7 order CoCMT > late > none: {s['cocmt']['ap70']:.3f} > "
          f"{s['late']['ap70']:.3f} > {s['no_fusion']['ap70']:.3f}: "
          f"{s['cocmt']['ap70'] > s['late']['ap70'] > s['no_fusion']['ap70']}")
    print(f"floors: CoCMT AP@0.5 {s['cocmt']['ap50']:.3f} (>= 0.85), "
          f"AP@0.7 {s['cocmt']['ap70']:.3f} (>= 0.70)")


if __name__ == "__main__":
    main()
