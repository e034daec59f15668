"""Feature-map fusion against CoCMT on the held-out frames: what a BEV map costs on the air.

The paper's bandwidth comparison, measured through the simulator: no fusion, late
fusion, CoCMT (k = 50), AttFuse sending the whole BEV map (fp32, fp16, and compressed
x4 / x16 / x64 by the learned compressors) and Where2comm sending its likeliest cells
at 0.05 / 0.1 / 0.2 / 0.5 / 1 / 2 Mb a message, all on the same frames. AP pools the
test seeds' frames; the Mb are the bits each message put on the air (wire format and
fragment headers included, the ITS-G5 stack's headers not). The last lines give the
bandwidth CoCMT saves against the feature-map method whose AP@0.7 lies nearest.

``--channel ideal`` (default) measures the models alone, as bench_ap.py does: no loss,
a collision-free 27 Mbps schedule, a 10 s deadline. ``--channel main`` runs the main
job's channel as the scenario sets it (6 Mbps EDCA shared by every CAV in range,
physical loss, 100 ms deadline, fair-share sizing) and adds the share of each map's
cells that arrived in time (``delivered_share``: items held over items sent, per
message), the shares of fragments late and lost, and the channel busy ratio.

    .venv/bin/python benchmarks/bench_maps.py [--frames 60] [--seeds 200-204] [--channel ideal]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import pandas as pd
from common import IDEAL_CHANNEL, SCENARIO, TEST_SEEDS, parse_seeds

from cocmt.evaluate import APAccumulator
from cosim.core.config import load_scenario
from cosim.sim.runner import run

FIXED = ["no_fusion", "late", "cocmt", "attfuse", "attfuse_fp16", "attfuse_x4", "attfuse_x16",
         "attfuse_x64"]
WHERE2COMM_MB = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0)


def pooled_runs(scenario, seeds, frames, budget_bits, ladder) -> tuple[dict, pd.DataFrame]:
    """Every seed's run at ``budget_bits`` with ``ladder``; (budget -> method -> pooled
    APAccumulator, every seed's links table)."""
    scenario = dataclasses.replace(scenario, run=dataclasses.replace(scenario.run, ladder=ladder))
    pooled: dict[float, dict[str, APAccumulator]] = {}
    links = []
    for seed in seeds:
        with tempfile.TemporaryDirectory() as out:
            result = run(scenario, out=Path(out), budget_bits=budget_bits, frames=frames, seed=seed,
                         progress=True, figures=False)
        for budget, methods in result.ladder.items():
            for name, acc in methods.items():
                pooled.setdefault(round(budget), {}).setdefault(
                    name, APAccumulator(acc.thresholds)).merge(acc)
        links.append(result.links.assign(seed=seed))
    return pooled, pd.concat(links, ignore_index=True)


def row(name: str, budget: float, acc: APAccumulator, links: pd.DataFrame) -> dict:
    ap = acc.ap()
    mine = links[(links.method == name) & (links.budget_bits.round() == budget)]
    messages = mine[mine.fragments > 0]
    delivered = (messages.items_held / messages["items"]).mean() if len(messages) else float("nan")
    fragments = messages.fragments.sum()
    return {"method": name, "budget_mb": budget / 1e6, "ap50": ap[0.5], "ap70": ap[0.7],
            "mb_per_message": messages.bits_sent.mean() / 1e6 if len(messages) else 0.0,
            "delivered_share": delivered,
            "late_share": messages.late.sum() / fragments if fragments else float("nan"),
            "lost_share": messages.lost.sum() / fragments if fragments else float("nan"),
            "cbr": mine.cbr.mean() if len(mine) else float("nan")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60, help="frames per seed")
    parser.add_argument("--seeds", type=parse_seeds, default=TEST_SEEDS)
    parser.add_argument("--channel", choices=("ideal", "main"), default="ideal")
    parser.add_argument("--out", default="runs/maps", help="where the table is written (CSV)")
    args = parser.parse_args()
    overrides = {"model.k_max": 50, **(IDEAL_CHANNEL if args.channel == "ideal" else {})}
    top = max(WHERE2COMM_MB) * 1e6
    fixed = load_scenario(SCENARIO, {**overrides, "run.methods": FIXED})
    sparse = load_scenario(SCENARIO, {**overrides, "run.methods": ["where2comm"]})
    rows = []
    pooled, links = pooled_runs(fixed, args.seeds, args.frames, top, (1.0,))
    for name in FIXED:
        rows.append(row(name, round(top), pooled[round(top)][name], links))
    ladder = tuple(mb * 1e6 / top for mb in WHERE2COMM_MB)
    pooled, links = pooled_runs(sparse, args.seeds, args.frames, top, ladder)
    for budget in sorted(pooled):
        rows.append(row("where2comm", budget, pooled[budget]["where2comm"], links))
    table = pd.DataFrame(rows)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"maps_{args.channel}.csv"
    table.to_csv(path, index=False)
    pd.set_option("display.width", 200)
    print(f"{args.channel} channel, seeds {args.seeds}, {args.frames} frames each (k = 50 for CoCMT)")
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    cocmt = table[table.method == "cocmt"].iloc[0]
    maps = table[table.method.str.startswith(("attfuse", "where2comm"))]
    nearest = maps.iloc[(maps.ap70 - cocmt.ap70).abs().argmin()]
    print(f"\nnearest AP@0.7 to CoCMT's {cocmt.ap70:.3f}: {nearest.method} at "
          f"{nearest.budget_mb:g} Mb ({nearest.ap70:.3f}), {nearest.mb_per_message:.3f} Mb a "
          f"message against CoCMT's {cocmt.mb_per_message:.3f}: "
          f"{nearest.mb_per_message / cocmt.mb_per_message:.1f}x the bits")
    full = table[table.method == "attfuse"].iloc[0]
    print(f"AttFuse's full map: {full.mb_per_message:.3f} Mb a message, "
          f"{full.mb_per_message / cocmt.mb_per_message:.1f}x CoCMT's; AP@0.7 {full.ap70:.3f} "
          f"against {cocmt.ap70:.3f}")
    print(f"written {path}")


if __name__ == "__main__":
    main()
