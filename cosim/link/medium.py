"""The shared 802.11p medium: when each frame is on the air, and which frames overlap.

Every sender to the receiver contends for one channel. Two ways to give it out:

* ``edca`` (default): 802.11p EDCA broadcast, as ITS-G5 stations send. Before each
  frame a sender waits for the medium to be idle for AIFS, then counts down a backoff
  drawn uniformly from [0, CWmin] slots, frozen while another frame is on the air.
  Broadcast frames are never acknowledged, so the window never doubles and nothing is
  resent: frames whose backoffs end in the same slot go on the air together and
  overlap at the receiver (a collision; whether any of them survives is the loss
  model's call, from the SINR). Every sender hears every other (no hidden terminals:
  the senders of one receiver are within 140 m of each other, and this model does not
  test whether they sense each other).
* ``scheduled``: an idealised, collision-free schedule with no access delay, frames back
  to back. Senders take turns in a fixed order, one fragment each per turn
  (``interleave``, what fair contention gives on average) or whole messages
  (``sequential``). For measuring a model without the MAC in the way.

Each frame holds the air for its PHY airtime (:func:`cosim.link.phy.airtime_s`): the
payload plus the MAC header stack, in whole OFDM symbols.

The backoff draws are a stream per (run seed, frame, sender), drawn in fragment order,
so a sender's draws never depend on how many others there are or on the receiver; the
schedule they make depends on every sender, as contention does.
"""

from __future__ import annotations

import math

from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from cosim.core.config import StackConfig
from cosim.link import phy

SLOT_S = 13e-6                  # 802.11p at 10 MHz
SIFS_S = 32e-6
# EDCA parameters of ITS-G5 (ETSI EN 302 663, 802.11 OCB): AIFSN and CWmin by category.
ACCESS_CATEGORIES = {"AC_VO": (2, 3), "AC_VI": (3, 7), "AC_BE": (6, 15), "AC_BK": (9, 15)}
ACCESS_STREAM = 0xACCE55        # keys the backoff streams apart from every other stream

Access = Literal["edca", "scheduled"]
AccessCategory = Literal["AC_VO", "AC_VI", "AC_BE", "AC_BK"]


@dataclass(frozen=True, eq=False)
class Schedule:
    """Every offered frame on the air, per sender position: when it started and ended,
    and its transmission event (frames of one event overlap: they started in the same
    slot). Times in seconds after the medium opens."""

    start_s: list[np.ndarray]
    end_s: list[np.ndarray]
    event: list[np.ndarray]

    def collided(self) -> list[np.ndarray]:
        """Per sender, True for frames that shared the air with another frame."""
        lengths = [len(e) for e in self.event]
        if not sum(lengths):
            return [np.zeros(n, bool) for n in lengths]
        counts = np.bincount(np.concatenate(self.event))
        return [counts[e] > 1 for e in self.event]

    def busy_share(self, window_s: float) -> float:
        """Share of [0, window) with a frame on the air (the channel busy ratio)."""
        if not any(map(len, self.start_s)):
            return 0.0
        start = np.concatenate(self.start_s)
        end = np.concatenate(self.end_s)
        order = np.argsort(start)
        start, end = np.minimum(start[order], window_s), np.minimum(end[order], window_s)
        reach = np.maximum.accumulate(end)                 # the busy period so far ends here
        gap_before = np.maximum(0.0, start[1:] - reach[:-1])
        busy = reach[-1] - start[0] - gap_before.sum()
        return float(busy / window_s)

    def overlap_sum(self, value: np.ndarray) -> list[np.ndarray]:
        """Per sender and frame, the sum of ``value`` (one per sender position) over the
        other frames of its event: what overlapped it, e.g. their received power."""
        lengths = [len(e) for e in self.event]
        if not sum(lengths):
            return [np.zeros(n) for n in lengths]
        value = np.asarray(value, dtype=np.float64)
        owner = np.repeat(np.arange(len(lengths)), lengths)
        total = np.bincount(np.concatenate(self.event), weights=value[owner])
        return [total[e] - value[s] for s, e in enumerate(self.event)]


@dataclass(frozen=True)
class Medium:
    """One shared channel; all senders to the receiver contend for it."""

    rate_bps: float = 6e6
    plcp_s: float = phy.PREAMBLE_S + phy.SIGNAL_S
    header_bits: float = StackConfig().total_bits    # every layer above the PHY, per frame
    access: Access = "edca"
    access_category: AccessCategory = "AC_BE"
    scheduling: Literal["interleave", "sequential"] = "interleave"   # scheduled access only
    order: Literal["round_robin", "sender_id"] = "round_robin"      # scheduled access only

    @property
    def aifs_s(self) -> float:
        return SIFS_S + ACCESS_CATEGORIES[self.access_category][0] * SLOT_S

    @property
    def cw_min(self) -> int:
        return ACCESS_CATEGORIES[self.access_category][1]

    @property
    def mean_access_s(self) -> float:
        """A lone sender's mean wait before each frame: AIFS and half the window."""
        return self.aifs_s + self.cw_min / 2 * SLOT_S

    def airtime_s(self, payload_bits: np.ndarray | float) -> np.ndarray:
        """Air one frame of ``payload_bits`` holds: payload + headers, in whole symbols."""
        mpdu = np.asarray(payload_bits, dtype=np.float64) + self.header_bits
        return phy.airtime_s(mpdu, self.rate_bps, self.plcp_s)

    def turn_order(self, senders: Sequence[int], frame: int) -> list[int]:
        """Positions of ``senders`` in turn order; round robin rotates the start per frame."""
        ranked = sorted(range(len(senders)), key=lambda i: senders[i])
        if self.order == "round_robin" and ranked:
            shift = frame % len(ranked)
            ranked = ranked[shift:] + ranked[:shift]
        return ranked

    def schedule(self, fragment_bits: Sequence[np.ndarray], senders: Sequence[int], *,
                 seed: int, frame: int,
                 ready_s: Sequence[np.ndarray] | None = None) -> Schedule:
        """When each sender's frames (payload bits, in send order) are on the air;
        ``ready_s``: when each is handed to the MAC (default: all at once, when the
        medium opens). The scheduled ideal serves every frame from the start."""
        airtimes = [self.airtime_s(np.asarray(b, dtype=np.float64)) for b in fragment_bits]
        if self.access == "scheduled":
            return self._scheduled(airtimes, self.turn_order(senders, frame), ready_s)
        backoffs = [backoff_slots(seed, frame, s, len(b), self.cw_min)
                    for s, b in zip(senders, fragment_bits)]
        return contend(airtimes, backoffs, self.aifs_s, ready_s=ready_s)

    def _scheduled(self, airtimes: list[np.ndarray], turns: Sequence[int],
                   ready_s: Sequence[np.ndarray] | None = None) -> Schedule:
        """Turns in order, each frame as soon as the one before it ended and it is ready."""
        rank = {s: i for i, s in enumerate(turns)}
        keys = []
        for s, air in enumerate(airtimes):
            index = np.arange(len(air))
            turn = np.full(len(air), rank[s])
            keys.append(np.stack([index, turn] if self.scheduling == "interleave"
                                 else [turn, index], 1))
        if not keys:
            return Schedule([], [], [])
        key = np.concatenate(keys)                       # (T, 2) round/turn keys
        order = np.lexsort((key[:, 1], key[:, 0]))
        air = np.concatenate(airtimes)
        end = np.empty(len(key))
        if ready_s is None:
            end[order] = np.cumsum(air[order])
        else:
            ready = np.concatenate([np.asarray(r, dtype=np.float64) for r in ready_s])
            t = 0.0
            for i in order.tolist():
                t = max(t, ready[i]) + air[i]
                end[i] = t
        event = np.empty(len(key), dtype=np.int64)
        event[order] = np.arange(len(key))
        bounds = np.cumsum([0] + [len(a) for a in airtimes])
        cut = [slice(bounds[i], bounds[i + 1]) for i in range(len(airtimes))]
        return Schedule([end[c] - a for c, a in zip(cut, airtimes)], [end[c] for c in cut],
                        [event[c] for c in cut])


def backoff_slots(seed: int, frame: int, sender: int, count: int, cw_min: int) -> np.ndarray:
    """A sender's backoff before each of its ``count`` frames, uniform on [0, CWmin]."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, frame, sender, ACCESS_STREAM]))
    return rng.integers(0, cw_min + 1, size=count)


def contend(airtimes: Sequence[np.ndarray], backoffs: Sequence[np.ndarray],
            aifs_s: float, slot_s: float = SLOT_S,
            ready_s: Sequence[np.ndarray] | None = None) -> Schedule:
    """CSMA/CA broadcast with frozen backoff: who transmits when, and who together.

    A sender's frame is handed to the MAC at its ``ready_s`` (default: every frame at
    0, a queue) and never before the sender's previous frame ended. From the later of
    that and the end of the last busy period, the sender waits AIFS, then counts its
    backoff down, one slot at a time. The sender whose count ends first transmits; any
    other whose count ends within the same slot cannot yet sense it and transmits too
    (a collision: one event). The others freeze what is left of their counters. The
    medium is busy until the longest frame of the event ends.
    """
    n = len(airtimes)
    start = [np.empty(len(a)) for a in airtimes]
    end = [np.empty(len(a)) for a in airtimes]
    event = [np.empty(len(a), dtype=np.int64) for a in airtimes]
    air = [a.tolist() for a in airtimes]
    draws = [b.tolist() for b in backoffs]
    ready = ([np.asarray(r, dtype=np.float64).tolist() for r in ready_s] if ready_s is not None
             else [[0.0] * len(a) for a in air])
    next_frame = [0] * n
    counter = [draws[s][0] if air[s] else 0 for s in range(n)]
    free_at = [0.0] * n                 # when each sender's previous frame left the air
    active = [s for s in range(n) if air[s]]
    idle, round_ = 0.0, 0
    while active:
        origin = {s: max(idle, ready[s][next_frame[s]], free_at[s]) + aifs_s for s in active}
        due = {s: origin[s] + counter[s] * slot_s for s in active}
        first = min(due.values())
        winners = [s for s in active if due[s] - first < slot_s * (1 - 1e-9)]
        busy_until = first
        for s in active:
            if s in winners:
                continue
            counted = math.floor((first - origin[s]) / slot_s + 1e-9)
            counter[s] -= max(0, min(counted, counter[s]))
        for s in winners:
            i = next_frame[s]
            t = due[s]
            start[s][i], end[s][i], event[s][i] = t, t + air[s][i], round_
            busy_until = max(busy_until, t + air[s][i])
            free_at[s] = t + air[s][i]
            next_frame[s] = i + 1
            if i + 1 < len(air[s]):
                counter[s] = draws[s][i + 1]
        idle = busy_until
        round_ += 1
        active = [s for s in active if next_frame[s] < len(air[s])]
    return Schedule(start, end, event)
