"""What chose the shipped post-processing: CoCMT's NMS and score mask on the validation seeds.

The ego's NMS over CoCMT's fused boxes (plain, or merging duplicates at IoU 0.3-0.6) and
the EQFormer's score mask (theta 0.2 as trained, 0.1, or off), with the shipped
checkpoint at k = 50 over an ideal channel, on validation seeds 100-104 (100 frames
each, AP pooled as in bench_ap.py). Late fusion (plain and merged) and no fusion come
from the first row's run. The test seeds play no part: ``model.merge_iou: 0.5`` and
theta 0.2 were read off this table before bench_ap.py ran with them.

    .venv/bin/python benchmarks/bench_choice.py [--frames 100] [--seeds 100-104]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common import IDEAL_CHANNEL, SCENARIO, parse_seeds, run_seeds

from cosim.core.config import load_scenario

VALIDATION_SEEDS = (100, 101, 102, 103, 104)
PLAIN = {"model.merge_iou": 1.0}
ROWS = ([("plain NMS", PLAIN),
         ("plain NMS, theta 0.1", {**PLAIN, "model.score_threshold": 0.1}),
         ("plain NMS, no score mask", {**PLAIN, "model.use_score_mask": False})]
        + [(f"merged at {m}", {"model.merge_iou": m}) for m in (0.3, 0.4, 0.5, 0.6)]
        + [("merged at 0.5, no score mask", {"model.merge_iou": 0.5,
                                              "model.use_score_mask": False})])
BASELINES = ("no_fusion", "late", "late_merged")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100, help="frames per seed")
    parser.add_argument("--seeds", type=parse_seeds, default=VALIDATION_SEEDS)
    parser.add_argument("--checkpoint", default=None)
    args = parser.parse_args()
    print(f"{'method':<12}{'setting':<30}{'AP@0.3':>8}{'AP@0.5':>8}{'AP@0.7':>8}")
    for i, (label, extra) in enumerate(ROWS):
        methods = [*BASELINES, "cocmt"] if i == 0 else ["cocmt"]
        overrides = {**IDEAL_CHANNEL, "model.k_max": 50, "run.methods": methods, **extra}
        if args.checkpoint:
            overrides["model.checkpoint"] = str(Path(args.checkpoint).resolve())
        summary = run_seeds(load_scenario(SCENARIO, overrides), args.seeds, args.frames)[0]
        for name in methods:
            s = summary["methods"][name]
            setting = label if name == "cocmt" else ("merged at 0.5" if name == "late_merged"
                                                     else "")
            print(f"{name:<12}{setting:<30}{s['ap30']:>8.3f}{s['ap50']:>8.3f}{s['ap70']:>8.3f}",
                  flush=True)


if __name__ == "__main__":
    main()
