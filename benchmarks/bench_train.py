"""Training throughput of both stages, fp32 against bf16 autocast, and the validation AP a
short run reaches in each.

    .venv/bin/python benchmarks/bench_train.py [--steps 12] [--frames 12] [--threads 2]

Writes a small dataset (train seed 0, validation seed 100, ``--frames`` frames each) to a
temporary directory, then trains every (stage, precision) from the shipped checkpoint
with the same seed and steps: stage 1 fine-tunes the whole detector (batch 4 clouds),
stage 2 the fusion on the frozen detector (batch 2 frames; its stage-1 messages are
computed once a frame, in the run's own precision, then cached). Prints the median
samples/s over the steps after the first two and the validation AP after the last
step, both precisions side by side, with the CPU's matrix extensions.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import pandas as pd
import torch
from bench_model import matrix_flags
from common import ROOT, SCENARIO

from cosim.core.config import load_scenario
from cosim.learn.dataset import export
from cosim.learn.training import TrainConfig, train

CHECKPOINT = ROOT / "checkpoints" / "cocmt-cpu.pt"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=12)
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        scenario = load_scenario(SCENARIO, {})
        data, val = Path(tmp) / "train", Path(tmp) / "val"
        export(scenario, data, frames=args.frames, seed=0)
        export(scenario, val, frames=args.frames, seed=100)
        for stage, batch in ((1, 4), (2, 2)):
            for precision in ("fp32", "bf16"):
                cfg = TrainConfig(stage=stage, steps=args.steps, batch=batch, warmup_steps=2,
                                  val_every=args.steps, val_frames=args.frames, seed=0,
                                  threads=args.threads, precision=precision)
                out = Path(tmp) / f"s{stage}-{precision}"
                train(cfg, [data], out, val=[val], init=CHECKPOINT)
                log = pd.read_csv(out / "log.csv")
                last = log.iloc[-1]
                rows.append({"stage": stage, "precision": precision,
                             "samples/s": log.samples_per_s.iloc[2:].median(),
                             "loss (last)": last.loss,
                             **{c: last[c] for c in ("val_ap30", "val_ap50", "val_ap70")}})
    table = pd.DataFrame(rows)
    print(f"torch {torch.__version__}, {args.threads} threads; matrix extensions: {matrix_flags()}")
    print(f"{args.steps} steps from the shipped checkpoint, seed 0; {args.frames} train / "
          f"{args.frames} validation frames")
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    for stage in (1, 2):
        s = table[table.stage == stage].set_index("precision")["samples/s"]
        print(f"stage {stage}: bf16 / fp32 samples/s = {s['bf16'] / s['fp32']:.2f}")


if __name__ == "__main__":
    main()
