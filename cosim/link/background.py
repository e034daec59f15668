"""Other V2X traffic on the channel: periodic beacons (CAMs) from the vehicles around
the receiver, which load the medium and interfere like any frame.

Each station beacons at ``rate`` with a phase of its own, drawn once per (run seed,
station), so its beacons fall at the same offset in every frame at 10 Hz and drift
through the frames at other rates; each beacon's size is uniform in [min, max],
drawn per (run seed, frame, station). A station's beacons form a queue of their own
beside its cooperative-perception messages (another sender on the medium).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from cosim.link.channel import Offer

BEACON_STREAM = 0xBEAC0          # keys the beacon draws apart from every other stream
BEACON_QUEUE = 1 << 32           # a station's beacon queue: its number + this


def beacons(*, seed: int, frame: int, time_s: float, frame_s: float,
            stations: Sequence[tuple[int, np.ndarray, int | None]], size_min_bits: float,
            size_max_bits: float, rate_hz: float) -> list[Offer]:
    """The beacons of ``stations`` ((number, antenna position, scene vehicle index)) that
    fall in [time_s, time_s + frame_s), one Offer per station that has any, each beacon
    ready at its offset in the frame."""
    period = 1.0 / rate_hz
    out = []
    for station, position, vehicle in stations:
        phase = np.random.default_rng(
            np.random.SeedSequence([seed, station, BEACON_STREAM])).uniform(0.0, period)
        first = math.ceil((time_s - phase) / period - 1e-9)
        times = phase + period * np.arange(first, first + math.ceil(frame_s / period) + 1)
        offsets = times[(times >= time_s - 1e-12) & (times < time_s + frame_s - 1e-12)] - time_s
        if not len(offsets):
            continue
        rng = np.random.default_rng(np.random.SeedSequence([seed, frame, station, BEACON_STREAM]))
        sizes = np.floor(rng.uniform(size_min_bits / 8, size_max_bits / 8 + 1, len(offsets)))
        out.append(Offer(station + BEACON_QUEUE, np.asarray(position, dtype=np.float64),
                         8.0 * np.minimum(sizes, size_max_bits // 8), vehicle,
                         ready_s=np.maximum(offsets, 0.0)))
    return out
