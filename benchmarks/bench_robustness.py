"""AP against message age and against pose error, on the held-out intersection frames.

Ideal channel (as bench_ap.py), k = 50: what the staleness of a CAV's capture and the
error of every agent's reported pose cost no fusion, late fusion (plain, merged, and
compensated for the age) and CoCMT (the shipped fusion, and the fusion fine-tuned with
ages and pose error: ``cocmt_compensated``), and the field's standard noisy
setting (0.2 m / 0.2 deg with 100 ms) beside the perfect one. Age points need their own
perception (a CAV senses the scene at its capture time); pose points share the aligned
one. Every finished setting is appended to OUT/robustness.csv, so a rerun resumes.

    .venv/bin/python benchmarks/bench_robustness.py [--frames 200] [--seeds 200-204]
        [--ages 0,50,100,200,300] [--poses none,0.2/0.2,0.4/0.4,0.6/0.6] [--out DIR]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from common import IDEAL_CHANNEL, ROOT, SCENARIO, TEST_SEEDS, parse_seeds, run_seeds

from cosim.core.config import load_scenario, parse_pose_noise
from cosim.core.files import write_text

METHODS = ["no_fusion", "late", "late_merged", "late_compensated", "cocmt", "cocmt_compensated"]


def settings(ages: list[float], poses: list[tuple[float, float]]) -> list[dict]:
    """(axis, age ms, pose m, pose deg) of every run: the age axis at no pose error, the
    pose axis at age 0, and the standard noisy setting."""
    rows = [{"axis": "age", "age_ms": a, "pose_m": 0.0, "pose_deg": 0.0} for a in ages]
    rows += [{"axis": "pose", "age_ms": 0.0, "pose_m": m, "pose_deg": d} for m, d in poses]
    rows.append({"axis": "standard", "age_ms": 100.0, "pose_m": 0.2, "pose_deg": 0.2})
    return rows


def key(row: dict) -> str:
    return f"{row['axis']}-{row['age_ms']:g}ms-{row['pose_m']:g}m-{row['pose_deg']:g}deg"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200, help="frames per seed")
    parser.add_argument("--seeds", type=parse_seeds, default=TEST_SEEDS)
    parser.add_argument("--ages", default="0,50,100,200,300", help="ms, comma-separated")
    parser.add_argument("--poses", default="none,0.2/0.2,0.4/0.4,0.6/0.6")
    parser.add_argument("--out", default=str(ROOT / "runs" / "robustness"))
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = out / "robustness.csv"
    done = pd.read_csv(table) if table.exists() else pd.DataFrame()
    todo = settings([float(a) for a in args.ages.split(",")],
                    [parse_pose_noise(p) for p in args.poses.split(",")])
    for row in todo:
        if len(done) and key(row) in set(done.key):
            continue
        overrides = {**IDEAL_CHANNEL, "model.k_max": 50, "run.methods": METHODS,
                     "agents.age": f"{row['age_ms']:g}ms",
                     "agents.pose_noise.xy": f"{row['pose_m']:g}m",
                     "agents.pose_noise.yaw": f"{row['pose_deg']:g}deg"}
        summary, _ = run_seeds(load_scenario(SCENARIO, overrides), args.seeds, args.frames)
        new = pd.DataFrame([{"key": key(row), **row, "frames": summary["frames"], "method": m,
                             "ap50": v["ap50"], "ap70": v["ap70"]}
                            for m, v in summary["methods"].items()])
        done = pd.concat([done, new], ignore_index=True)
        write_text(table, done.to_csv(index=False))
        print(f"{key(row)}: " + ", ".join(f"{m} {v['ap70']:.3f}"
                                          for m, v in summary["methods"].items()), flush=True)
    report(done, out)


def report(done: pd.DataFrame, out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for axis, x, label in (("age", "age_ms", "age of the CAVs' captures [ms]"),
                           ("pose", "pose_m", "pose error sigma [m on x, y; deg of yaw alike]")):
        rows = done[done.axis == axis]
        if rows.empty:
            continue
        wide = rows.pivot_table(index=x, columns="method", values="ap70")[METHODS]
        print(f"\nAP@0.7 against {axis} ({int(rows.frames.iloc[0])} frames a point):")
        print(wide.round(3).to_string())
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for method in METHODS:     # dashed where it would hide a line it equals
            ax.plot(wide.index, wide[method], marker="o", label=method,
                    linestyle="--" if method.endswith("_compensated") else "-")
        ax.set_xlabel(label)
        ax.set_ylabel("AP@0.7")
        ax.set_ylim(0, 1)
        ax.grid(True, alpha=0.3)
        ax.legend()
        ax.set_title(f"AP@0.7 vs {axis} (test seeds, ideal channel)")
        fig.savefig(out / f"ap_vs_{axis}.png", dpi=120, bbox_inches="tight")
        plt.close(fig)
    perfect = done[(done.axis == "age") & (done.age_ms == 0)]
    noisy = done[done.axis == "standard"]
    if len(perfect) and len(noisy):
        print("\nAP@0.5 / AP@0.7, perfect against 0.2 m / 0.2 deg with 100 ms:")
        for method in METHODS:
            p = perfect[perfect.method == method].iloc[0]
            n = noisy[noisy.method == method].iloc[0]
            print(f"  {method:<17} {p.ap50:.3f} / {p.ap70:.3f}   {n.ap50:.3f} / {n.ap70:.3f}")


if __name__ == "__main__":
    main()
