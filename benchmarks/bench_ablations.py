"""The paper's fusion ablations retrained, one model per row, and their table.

Every row is a fusion trained afresh on the shipped detector (frozen), on the same
data, steps and seed, with one setting changed (``ROWS``):

    no EQFormer          no slot attends to another (``eqformer_attention: false``)
    no masks             every slot attends to every slot, padding included
    + validity           the validity mask alone (QSM)
    + proximity          validity and proximity (QSM + PCM, tau 10 m)
    + score (CoCMT)      all three masks (+ SSM, theta 0.2): the full model
    no deep supervision  all three masks, the loss on the last EQFormer layer only

``train`` trains the rows a run directory lacks (each resumable: rerun it after a
stop); ``table`` scores each row's model.pt on dataset frames with the merging NMS
(``bench_fusion.evaluate``), beside the paper's V2V4Real figures.

    .venv/bin/python benchmarks/bench_ablations.py train --runs runs/ablations \\
        --data data/intersection/train-s{0,1,2,3,4,5} [--steps 1500] [--detections DIR] [--rows DIR ...]
    .venv/bin/python benchmarks/bench_ablations.py table --runs runs/ablations \\
        DATA_DIR [DATA_DIR ...] [--frames 1000] [--detections DIR]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bench_fusion import evaluate
from common import ROOT

from cocmt.checkpoint import detector_digest, load_checkpoint
from cosim.core.runtime import flush_denormals
from cosim.learn.frames import FrameStore
from cosim.learn.stagecache import DetectionStore
from cosim.learn.training import load_train_config, train

NO_MASKS = {"use_validity_mask": False, "use_proximity_mask": False, "use_score_mask": False}
# (directory, label, model settings, training options beyond the recipe, paper AP50/AP70)
ROWS = (
    ("no-eqformer", "no EQFormer", {"eqformer_attention": False}, {}, (0.622, 0.345)),
    ("no-masks", "EQFormer, no masks", NO_MASKS, {}, (0.691, 0.437)),
    ("validity", "+ validity (QSM)", {**NO_MASKS, "use_validity_mask": True}, {}, (0.691, 0.440)),
    ("proximity", "+ proximity (PCM)", {"use_score_mask": False}, {}, (0.721, 0.465)),
    ("full", "+ score (SSM): CoCMT", {}, {}, (0.710, 0.471)),
    ("no-deep", "without deep supervision", {}, {"deep_supervision": False}, (0.698, 0.422)),
)
# The recipe every row shares: the shipped stage 2's (checkpoints/README.md, box-led matching,
# messages with their boxes, CAV dropout and random k) from a fresh fusion.
RECIPE = {"fresh_fusion": True, "match_reg_weight": 2.0, "batch": 2, "lr": 4e-4, "warmup_steps": 100,
          "cav_k": 50, "cav_dropout": 0.25, "cav_k_min": 10, "val_every": 0}


def train_rows(args: argparse.Namespace) -> None:
    flush_denormals()   # as `cosim train` does: denormal floats slow the steps several times
    for directory, label, model, options, _ in ROWS:
        if args.rows and directory not in args.rows:
            continue
        out = args.runs / directory
        if (out / "model.pt").exists():
            print(f"{label}: {out / 'model.pt'} exists")
            continue
        cfg = load_train_config({"stage": 2, **RECIPE, "steps": args.steps, **options,
                                 **({"detections_dir": str(args.detections)} if args.detections else {})},
                                model)
        print(f"{label}: training {out}", flush=True)
        train(cfg, args.data, out, init=args.init, resume=True, progress=args.progress)


def table(args: argparse.Namespace) -> None:
    flush_denormals()
    store = FrameStore(args.data)
    print(f"{min(args.frames, len(store))} frames of {', '.join(map(str, args.data))}; k = 50; "
          "AP with the merging NMS (0.5)")
    print(f"{'row':28s} {'AP@0.5':>7s} {'AP@0.7':>7s}   paper (V2V4Real) AP@0.5 / AP@0.7")
    bypass = None
    for directory, label, _, _, paper in ROWS:
        path = args.runs / directory / "model.pt"
        if not path.exists():
            print(f"{label:28s} {'(not trained)':>15s}   {paper[0]:.3f} / {paper[1]:.3f}")
            continue
        model = load_checkpoint(path).model.eval()
        disk = DetectionStore(args.detections, detector_digest(model)) if args.detections else None
        acc, _ = evaluate(model, store, frames=args.frames, k=50, disk=disk, merge_iou=0.5)
        ap = acc["fused"].ap()
        bypass = bypass or acc["bypass"].ap()
        print(f"{label:28s} {ap[0.5]:7.3f} {ap[0.7]:7.3f}   {paper[0]:.3f} / {paper[1]:.3f}", flush=True)
    if bypass:
        print(f"{'senders boxes merged (bypass)':28s} {bypass[0.5]:7.3f} {bypass[0.7]:7.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train")
    t.add_argument("--runs", type=Path, required=True)
    t.add_argument("--data", type=Path, nargs="+", required=True)
    t.add_argument("--init", type=Path, default=ROOT / "checkpoints" / "cocmt-cpu.pt")
    t.add_argument("--steps", type=int, default=1500)
    t.add_argument("--detections", type=Path, default=None)
    t.add_argument("--progress", action="store_true")
    t.add_argument("--rows", nargs="+", default=None, metavar="DIR",
                   help="train only these rows (their directories), in the table's order")
    s = sub.add_parser("table")
    s.add_argument("data", type=Path, nargs="+")
    s.add_argument("--runs", type=Path, required=True)
    s.add_argument("--frames", type=int, default=1000)
    s.add_argument("--detections", type=Path, default=None)
    args = parser.parse_args()
    (train_rows if args.command == "train" else table)(args)


if __name__ == "__main__":
    main()
