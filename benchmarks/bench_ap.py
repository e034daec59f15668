"""AP table of the shipped checkpoint on the held-out intersection frames, k = 50.

No fusion, late fusion and CoCMT (per-fragment and whole-message) on the same frames,
over an ideal channel, with the Mb each sends per CAV message. Late fusion is the
paper's (plain NMS); "late_merged" is late fusion whose NMS merges duplicates as
CoCMT's does (``model.merge_iou``), the stronger baseline. The test split is five
seeds (five egos' drives); AP pools their frames, and each seed's own AP follows.

    .venv/bin/python benchmarks/bench_ap.py [--frames 200] [--seeds 200-204] [--checkpoint PATH]
        [--scenario scenarios/highway.yaml]   # another scene than the one trained on
        [--set model.merge_iou=1 ...]         # any scenario setting, as `cosim run --set`
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common import IDEAL_CHANNEL, SCENARIO, TEST_SEEDS, parse_seeds, run_seeds

from cosim.cli import format_summary
from cosim.core.config import load_scenario, parse_override


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200, help="frames per seed")
    parser.add_argument("--seeds", type=parse_seeds, default=TEST_SEEDS)
    parser.add_argument("--k", type=int, default=50)
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--scenario", default=str(SCENARIO))
    parser.add_argument("--set", action="append", default=[], type=parse_override,
                        metavar="KEY.PATH=VALUE", help="a scenario setting (repeatable)")
    args = parser.parse_args()
    overrides = {**IDEAL_CHANNEL, "model.k_max": args.k,
                 "run.methods": ["no_fusion", "late", "late_merged", "cocmt", "cocmt_whole"]}
    overrides.update(args.set)
    if args.checkpoint:
        overrides["model.checkpoint"] = str(Path(args.checkpoint).resolve())
    scenario = load_scenario(args.scenario, overrides)
    summary, per_seed = run_seeds(scenario, args.seeds, args.frames, progress=True)
    print(format_summary(summary))
    print(f"\n{'seed':<6}{'frames':>7}" + "".join(f"{n + ' AP@.5/.7':>23}" for n in summary["methods"]))
    for seed, s in per_seed.items():
        print(f"{seed:<6}{s['frames']:>7}" + "".join(
            f"{m['ap50']:>17.3f}/{m['ap70']:.3f}" for m in s["methods"].values()))
    s = summary["methods"]
    print(f"\nAP@0.7 order CoCMT > late > none: {s['cocmt']['ap70']:.3f} > "
          f"{s['late']['ap70']:.3f} > {s['no_fusion']['ap70']:.3f}: "
          f"{s['cocmt']['ap70'] > s['late']['ap70'] > s['no_fusion']['ap70']}")
    print(f"AP@0.7 CoCMT > merged late fusion: {s['cocmt']['ap70']:.3f} > "
          f"{s['late_merged']['ap70']:.3f}: {s['cocmt']['ap70'] > s['late_merged']['ap70']}")
    print(f"floors: CoCMT AP@0.5 {s['cocmt']['ap50']:.3f} (>= 0.85), "
          f"AP@0.7 {s['cocmt']['ap70']:.3f} (>= 0.70)")


if __name__ == "__main__":
    main()
