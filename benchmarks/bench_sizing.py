"""Channel-aware senders, measured: how each sizing policy and precision choice does on
the default channel (6 Mbps EDCA, physical errors, 100 ms deadline) unless a table says.

Four tables, each its own sub-command:

* ``sweep``: medium rate {3, 6, 12, 27 Mbps} x CAV share {0.25, 0.5, 1.0}, fixed
  against adaptive sizing, on held-out seeds: AP@0.7, Mb delivered per message, late
  share and CBR per method; a table and ``sizing_sweep.png``.
* ``dcc``: ETSI DCC (LIMERIC) with the standard's delta_max (3 %) and raised ones:
  items per message, Mb delivered, AP@0.7 per method.
* ``precision``: CoCMT at k = 50 with fp32, fp16 and int8 queries on an ideal channel
  (AP@0.5/0.7, Mb per message), then what the adaptive choice of precision picks at
  0.1 / 0.2 / 0.5 Mb on the default channel, under fixed and fair-share sizing.
* ``boxes``: the main job (the scenario's defaults) with ``channel.codec.box_tail``
  none, uncovered and all: CoCMT per-fragment and whole-message.
* ``low``: AP@0.7 at 0.02 / 0.05 / 0.1 Mb: late fusion against CoCMT with fp32 only,
  with the precision chosen per message, and with the mixed messages (the precision
  chosen, and boxes beside the queries: ``box_tail`` uncovered or all).

Every run is the simulator's own (``cosim.sim.runner.run``) on one budget per run
(no ladder unless the table is over budgets); AP pools every seed's frames.

    .venv/bin/python benchmarks/bench_sizing.py sweep [--seeds 100,101] [--frames 60] [--bw 0.5Mb]
    .venv/bin/python benchmarks/bench_sizing.py dcc [--seeds 0] [--frames 100]
    .venv/bin/python benchmarks/bench_sizing.py precision [--seeds 200-204] [--frames 100]
    .venv/bin/python benchmarks/bench_sizing.py low [--seeds 100,101] [--frames 40]
    .venv/bin/python benchmarks/bench_sizing.py boxes [--seeds 0] [--frames 100] [--bw 0.5Mb]
        [--out DIR] [--set KEY.PATH=VALUE ...]   # any scenario setting, on every run
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import pandas as pd

from common import IDEAL_CHANNEL, SCENARIO, parse_seeds

from cocmt.evaluate import APAccumulator
from cosim.core.config import load_scenario, parse_override
from cosim.core.files import write_text
from cosim.core.units import rate_bps, size_bits
from cosim.sim.runner import run

RATES = ("3Mbps", "6Mbps", "12Mbps", "27Mbps")
SHARES = (0.25, 0.5, 1.0)
PRECISIONS = ("fp32", "fp16", "int8")
ALL_PRECISIONS = ["fp32", "fp16", "int8"]
METHODS = ["no_fusion", "late", "cocmt", "cocmt_whole"]


def pooled(overrides: dict, seeds: tuple[int, ...], frames: int, budget_bits: float,
           ladder: tuple[float, ...] = (1.0,)) -> dict[float, dict[str, dict]]:
    """Budget -> method -> figures over ``seeds``: AP pooled over every frame, the rest
    means over the messages (or frames) of all seeds."""
    scenario = load_scenario(SCENARIO, overrides)
    scenario = dataclasses.replace(scenario, run=dataclasses.replace(scenario.run, ladder=ladder))
    accumulators: dict[float, dict[str, APAccumulator]] = {}
    links, frame_rows = [], []
    for seed in seeds:
        with tempfile.TemporaryDirectory() as out:
            result = run(scenario, out=Path(out), budget_bits=budget_bits, frames=frames,
                         seed=seed)
        for b, by_method in result.ladder.items():
            for name, acc in by_method.items():
                accumulators.setdefault(b, {}).setdefault(
                    name, APAccumulator(acc.thresholds)).merge(acc)
        links.append(result.links.assign(seed=seed))
        frame_rows.append(result.frames.assign(seed=seed))
    links_df, frames_df = pd.concat(links), pd.concat(frame_rows)
    table: dict[float, dict[str, dict]] = {}
    for b, by_method in accumulators.items():
        table[b] = {}
        for name, acc in by_method.items():
            ap = acc.ap()
            mine = links_df[(links_df.method == name) & (links_df.budget_bits == b)]
            sent = mine[mine.fragments > 0]
            frames_of = frames_df[(frames_df.method == name) & (frames_df.budget_bits == b)]
            fragments = int(mine.fragments.sum())
            table[b][name] = {
                "ap50": ap[0.5], "ap70": ap[0.7],
                "items": float(sent["items"].mean()) if len(sent) else 0.0,
                "mb_sent": float(sent.bits_sent.mean() / 1e6) if len(sent) else 0.0,
                "mb_delivered": float(sent.bits_delivered.mean() / 1e6) if len(sent) else 0.0,
                "late_share": float(mine.late.sum() / fragments) if fragments else 0.0,
                "lost_share": float(mine.lost.sum() / fragments) if fragments else 0.0,
                "cbr": float(frames_of.cbr.mean()) if len(frames_of) else 0.0,
                "precision": (sent.precision.value_counts(normalize=True).round(3).to_dict()
                              if len(sent) else {}),
                "senders": float(mine.groupby(["seed", "frame"]).slot.count().mean())
                if len(mine) else 0.0,
            }
    return table


def sweep(args, extra: dict) -> None:
    budget = size_bits(args.bw) if args.bw else 0.5e6
    sizings = {"fixed": {"channel.sizing.policy": "fixed"},
               "adaptive": {"channel.sizing.policy": "fair_share"}}
    rows = []
    for share in SHARES:
        for rate in RATES:
            for sizing, sets in sizings.items():
                overrides = {"traffic.cav_share": share, "channel.medium.rate": rate,
                             "channel.codec.precisions": ALL_PRECISIONS, **sets, **extra}
                table = pooled(overrides, args.seeds, args.frames, budget)[budget]
                for method, m in table.items():
                    rows.append({"cav_share": share, "rate": rate, "sizing": sizing,
                                 "method": method, **{k: v for k, v in m.items()
                                                      if k != "precision"}})
                print(f"share {share:<5} {rate:>7} {sizing:<9}" + "".join(
                    f" {n} {m['ap70']:.3f}" for n, m in table.items()), flush=True)
    df = pd.DataFrame(rows)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "sizing_sweep.csv", df.to_csv(index=False))
    print(f"\n{'share':<6}{'rate':>7}{'sizing':>10}{'method':>13}{'AP@.7':>7}{'Mb dlv':>8}"
          f"{'late':>7}{'CBR':>6}{'senders':>8}")
    for r in df.itertuples():
        print(f"{r.cav_share:<6}{r.rate:>7}{r.sizing:>10}{r.method:>13}{r.ap70:>7.3f}"
              f"{r.mb_delivered:>8.3f}{r.late_share:>7.1%}{r.cbr:>6.2f}{r.senders:>8.1f}")
    _plot_sweep(df, out / "sizing_sweep.png")
    print(f"\nwrote {out / 'sizing_sweep.csv'} and {out / 'sizing_sweep.png'}")


def _plot_sweep(df: pd.DataFrame, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(SHARES), figsize=(4.2 * len(SHARES), 3.6), sharey=True)
    rates = [rate_bps(r) / 1e6 for r in RATES]
    colours = {"late": "tab:orange", "cocmt": "tab:blue", "cocmt_whole": "tab:green",
               "no_fusion": "tab:gray"}
    for ax, share in zip(axes, SHARES):
        for method, colour in colours.items():
            for sizing, style in (("fixed", "--"), ("adaptive", "-")):
                d = df[(df.cav_share == share) & (df.method == method) & (df.sizing == sizing)]
                if len(d):
                    ax.plot(rates, d.ap70.to_numpy(), style, color=colour, marker="o",
                            label=f"{method} ({sizing})")
        ax.set_xscale("log")
        ax.set_xticks(rates, [f"{r:g}" for r in rates])
        ax.set_xlabel("medium rate, Mbps")
        ax.set_title(f"CAV share {share:g}")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("AP@0.7")
    axes[-1].legend(fontsize=7, loc="lower right")
    fig.suptitle("AP@0.7 against the medium's rate: fixed (dashed) and fair-share (solid) sizing")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def dcc(args, extra: dict) -> None:
    budget = size_bits(args.bw) if args.bw else 0.5e6
    print(f"{'delta_max':>10}{'method':>13}{'items':>7}{'Mb sent':>9}{'Mb dlv':>8}{'AP@.7':>7}"
          f"{'late':>7}{'CBR':>6}")
    for delta_max in args.delta_max:
        overrides = {"channel.sizing.policy": "dcc", "channel.sizing.dcc.delta_max": delta_max,
                     "channel.codec.precisions": ALL_PRECISIONS, **extra}
        table = pooled(overrides, args.seeds, args.frames, budget)[budget]
        for method, m in table.items():
            print(f"{delta_max:>10.3f}{method:>13}{m['items']:>7.1f}{m['mb_sent']:>9.4f}"
                  f"{m['mb_delivered']:>8.4f}{m['ap70']:>7.3f}{m['late_share']:>7.1%}"
                  f"{m['cbr']:>6.2f}", flush=True)


def precision(args, extra: dict) -> None:
    print("k = 50, ideal channel")
    print(f"{'precision':<10}{'AP@.5':>7}{'AP@.7':>7}{'Mb/message':>12}")
    for p in PRECISIONS:
        overrides = {**IDEAL_CHANNEL, "model.k_max": 50, "channel.codec.precisions": [p],
                     "run.methods": ["cocmt"], **extra}
        m = pooled(overrides, args.seeds, args.frames, 10e6)[10e6]["cocmt"]
        print(f"{p:<10}{m['ap50']:>7.3f}{m['ap70']:>7.3f}{m['mb_sent']:>12.4f}", flush=True)
    for sizing in ("fixed", "fair_share"):
        print(f"\nprecision chosen per message, default channel, {sizing} sizing, "
              "precisions [fp32, fp16, int8]")
        print(f"{'budget':>8}{'items':>7}{'Mb sent':>9}{'AP@.7':>7}{'late':>7}  shares")
        overrides = {"channel.codec.precisions": ALL_PRECISIONS,
                     "channel.sizing.policy": sizing, "run.methods": ["cocmt"], **extra}
        table = pooled(overrides, args.seeds, args.frames, 0.5e6, ladder=(0.2, 0.4, 1.0))
        for b, by_method in sorted(table.items()):
            m = by_method["cocmt"]
            shares = ", ".join(f"{k} {v:.0%}" for k, v in sorted(m["precision"].items()))
            print(f"{b / 1e6:>7.2f}M{m['items']:>7.1f}{m['mb_sent']:>9.4f}{m['ap70']:>7.3f}"
                  f"{m['late_share']:>7.1%}  {shares}", flush=True)


def low(args, extra: dict) -> None:
    ladder = (0.2, 0.5, 1.0)                            # 0.02, 0.05, 0.1 Mb
    variants = {"fp32": {"channel.codec.precisions": ["fp32"]},
                "adaptive precision": {"channel.codec.precisions": ALL_PRECISIONS},
                "mixed uncovered": {"channel.codec.precisions": ALL_PRECISIONS,
                                    "channel.codec.box_tail": "uncovered"},
                "mixed all": {"channel.codec.precisions": ALL_PRECISIONS,
                              "channel.codec.box_tail": "all"}}
    results = {}
    for name, sets in variants.items():
        overrides = {"channel.codec.box_tail": "none", **sets, "channel.sizing.policy": "fixed",
                     "run.methods": ["no_fusion", "late", "cocmt"], **extra}
        results[name] = pooled(overrides, args.seeds, args.frames, 0.1e6, ladder=ladder)
    budgets = sorted(results["fp32"])
    print(f"{'budget':>8}{'late':>8}" + "".join(f"{'CoCMT ' + n:>26}" for n in variants)
          + f"{'no fusion':>11}")
    for b in budgets:
        late = results["fp32"][b]["late"]["ap70"]
        print(f"{b / 1e6:>7.2f}M{late:>8.3f}" + "".join(
            f"{results[n][b]['cocmt']['ap70']:>13.3f} ({results[n][b]['cocmt']['items']:>4.1f} i)"
            .rjust(26) for n in variants) + f"{results['fp32'][b]['no_fusion']['ap70']:>11.3f}")
    print("(i: items per message: queries, and in the mixed message boxes too)")


def boxes(args, extra: dict) -> None:
    budget = size_bits(args.bw) if args.bw else 0.5e6
    print(f"{'box_tail':<10}{'method':>13}{'items':>7}{'Mb dlv':>8}{'AP@.7':>7}{'lost':>7}"
          f"{'late':>7}{'CBR':>6}")
    for tail in ("none", "uncovered", "all"):
        overrides = {"channel.codec.box_tail": tail, "run.methods": ["cocmt", "cocmt_whole"],
                     **extra}
        table = pooled(overrides, args.seeds, args.frames, budget)[budget]
        for method, m in table.items():
            print(f"{tail:<10}{method:>13}{m['items']:>7.1f}{m['mb_delivered']:>8.4f}"
                  f"{m['ap70']:>7.3f}{m['lost_share']:>7.1%}{m['late_share']:>7.1%}"
                  f"{m['cbr']:>6.2f}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("table", choices=["sweep", "dcc", "precision", "low", "boxes"])
    parser.add_argument("--seeds", type=parse_seeds, default=None)
    parser.add_argument("--frames", type=int, default=None, help="frames per seed")
    parser.add_argument("--bw", default=None,
                        help="budget per message (sweep, dcc, boxes): 0.5Mb")
    parser.add_argument("--delta-max", type=float, nargs="+", default=[0.03, 0.1, 0.25],
                        help="dcc: the duty cycles to compare")
    parser.add_argument("--out", default="runs/bench-sizing")
    parser.add_argument("--set", action="append", default=[], type=parse_override,
                        metavar="KEY.PATH=VALUE", help="a scenario setting (repeatable)")
    args = parser.parse_args()
    defaults = {"sweep": ((100, 101), 60), "dcc": ((0,), 100),
                "precision": ((200, 201, 202, 203, 204), 100), "low": ((100, 101), 40),
                "boxes": ((0,), 100)}[args.table]
    args.seeds = args.seeds or defaults[0]
    args.frames = args.frames or defaults[1]
    print(f"{args.table}: seeds {','.join(map(str, args.seeds))}, {args.frames} frames each")
    tables = {"sweep": sweep, "dcc": dcc, "precision": precision, "low": low, "boxes": boxes}
    tables[args.table](args, dict(args.set))


if __name__ == "__main__":
    main()
