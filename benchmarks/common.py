"""Shared set-up of the AP benchmarks: the shipped checkpoint on held-out frames."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "intersection.yaml"
TEST_SEED = 200   # held-out test split (README: train 0-5, val 100, test 200)

# An ideal link, so AP measures the model alone: no loss, the fastest 802.11p rate,
# a deadline no message misses.
IDEAL_CHANNEL = {"channel.loss.model": "none", "channel.medium.rate": "27Mbps",
                 "channel.deadline": "10s"}
