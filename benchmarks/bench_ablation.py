"""Inference-time sweeps of CoCMT with the shipped checkpoint, on the held-out frames.

k in 10, 20, 30, 50, 80, 120; each EQFormer mask switched off in turn; the proximity
threshold tau in 5, 10, 20, 30 m and inf; each query sent with its box or, as in the
paper, with its centre alone; the NMS merging duplicates at IoU 0.4, 0.5 (the default)
and 0.6, or plain (the reference's); over the five test seeds (AP pooled as in
bench_ap.py). Stage 1 runs once per seed (perception cache), so each row re-runs only
messages, channel, transport and fusion: 17 min here for ``--frames 100`` (500 frames),
about twice that for the default 1,000.

    .venv/bin/python benchmarks/bench_ablation.py [--frames 200] [--seeds 200-204]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common import IDEAL_CHANNEL, SCENARIO, TEST_SEEDS, parse_seeds, run_seeds

from cosim.core.config import load_scenario

ROWS = ([("k", f"k={k}", {"model.k_max": k}) for k in (10, 20, 30, 50, 80, 120)]
        + [("masks", "all masks", {"model.k_max": 50}),
           ("masks", "no validity mask", {"model.k_max": 50, "model.use_validity_mask": False}),
           ("masks", "no proximity mask", {"model.k_max": 50, "model.use_proximity_mask": False}),
           ("masks", "no score mask", {"model.k_max": 50, "model.use_score_mask": False}),
           ("masks", "no masks", {"model.k_max": 50, "model.use_validity_mask": False,
                                  "model.use_proximity_mask": False, "model.use_score_mask": False})]
        + [("tau", f"tau={t} m", {"model.k_max": 50, "model.proximity": f"{t}m"})
           for t in (5, 10, 20, 30)]
        + [("tau", "tau=inf", {"model.k_max": 50, "model.use_proximity_mask": False})]
        + [("message", "with boxes", {"model.k_max": 50}),
           ("message", "centres only (paper)", {"model.k_max": 50,
                                                "channel.codec.query_boxes": False})]
        + [("nms", f"merge IoU {m}", {"model.k_max": 50, "model.merge_iou": m}) for m in (0.4, 0.5, 0.6)]
        + [("nms", "plain (reference)", {"model.k_max": 50, "model.merge_iou": 1.0})])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200, help="frames per seed")
    parser.add_argument("--seeds", type=parse_seeds, default=TEST_SEEDS)
    parser.add_argument("--checkpoint", default=None)
    args = parser.parse_args()
    print(f"{'sweep':<9}{'setting':<22}{'AP@0.3':>8}{'AP@0.5':>8}{'AP@0.7':>8}{'Mb/msg':>8}{'k':>6}")
    for group, label, extra in ROWS:
        overrides = {**IDEAL_CHANNEL, "run.methods": ["cocmt"], **extra}
        if args.checkpoint:
            overrides["model.checkpoint"] = str(Path(args.checkpoint).resolve())
        scenario = load_scenario(SCENARIO, overrides)
        s = run_seeds(scenario, args.seeds, args.frames)[0]["methods"]["cocmt"]
        print(f"{group:<9}{label:<22}{s['ap30']:>8.3f}{s['ap50']:>8.3f}{s['ap70']:>8.3f}"
              f"{s['mb_sent_per_message']:>8.3f}{s['items_per_message']:>6.1f}", flush=True)


if __name__ == "__main__":
    main()
