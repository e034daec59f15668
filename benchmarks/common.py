"""Shared set-up of the AP benchmarks: the shipped checkpoint on held-out frames."""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path

from cocmt.evaluate import APAccumulator
from cosim.core.config import Scenario
from cosim.sim.runner import run

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "intersection.yaml"
# Held-out test split (README: train 0-5, val 100, test 200-204): five egos' drives.
TEST_SEEDS = (200, 201, 202, 203, 204)

# An ideal link, so AP measures the model alone: no loss, a collision-free schedule at
# the fastest 802.11p rate, a deadline no message misses, and so no parity chunks
# (whole messages carry what per-fragment ones do).
IDEAL_CHANNEL = {"channel.loss.model": "none", "channel.medium.rate": "27Mbps",
                 "channel.medium.access": "scheduled", "channel.deadline": "10s",
                 "channel.codec.parity": 0.0}


def parse_seeds(text: str) -> tuple[int, ...]:
    """``"200-204"`` or ``"200,203"`` -> seeds."""
    seeds: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        seeds.extend(range(int(lo), int(hi or lo) + 1))
    return tuple(seeds)


def run_seeds(scenario: Scenario, seeds: tuple[int, ...], frames: int, *,
              progress: bool = False) -> tuple[dict, dict[int, dict]]:
    """Every seed's run over an ideal-enough budget; (pooled summary, summary per seed).

    The pooled AP comes from every seed's frames matched together, as one test set;
    the per-message figures are means over the seeds weighted by their frames.
    """
    # one budget per run: these tables are AP at a message size, not a ladder
    scenario = dataclasses.replace(scenario, run=dataclasses.replace(scenario.run, ladder=(1.0,)))
    pooled: dict[str, APAccumulator] = {}
    per_seed: dict[int, dict] = {}
    for seed in seeds:
        with tempfile.TemporaryDirectory() as out:
            result = run(scenario, out=Path(out), budget_bits=10e6, frames=frames, seed=seed,
                         progress=progress)
        per_seed[seed] = result.summary
        for name, acc in result.accumulators.items():
            pooled.setdefault(name, APAccumulator(acc.thresholds)).merge(acc)
    weights = {seed: s["frames"] for seed, s in per_seed.items()}
    total = sum(weights.values())
    methods = {}
    for name, acc in pooled.items():
        ap = acc.ap()
        means = {key: sum(per_seed[seed]["methods"][name][key] * w for seed, w in weights.items())
                 / total for key in per_seed[seeds[0]]["methods"][name] if not key.startswith("ap")}
        methods[name] = {**{f"ap{int(t * 100)}": ap[t] for t in ap}, **means}
    summary = {"scenario": scenario.name, "seed": ",".join(map(str, seeds)),
               "budget_bits": 10e6, "frames": total, "methods": methods}
    return summary, per_seed
