"""How large a message each sender puts on the air: the budget, or what the channel can
carry as far as the sender can know it (``channel.sizing``).

* ``fixed``: the budget; the largest message that fits it.
* ``fair_share``: the sender's share of the air before the deadline. It counts the
  cooperative-perception senders it heard in the previous frame (itself included; in
  the first frame or after a silent one, the neighbours its beacons announced), takes
  the previous frame's busy ratio less the messages it heard as the other traffic, and
  splits what is left of the air between the senders, with ``utilisation`` for what
  contention costs. Never above the budget.
* ``dcc``: ETSI TS 102 687 v1.2.1 adaptive decentralised congestion control (LIMERIC):
  each station's duty cycle ``delta`` moves toward a target CBR every
  ``update_period``; a message holds the air at most ``delta`` of each frame. The
  standard's parameters are the defaults (delta_max 3 %: ~2.7 ms of air per 100 ms).

A sender decides from what it has heard and measured before it sends, never from the
frame to come: the policies see each frame's outcome only after their decision for it.
Every station sees the one busy ratio the channel measures (all stations hear each
other on this medium).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

from cosim.link import phy
from cosim.link.medium import Medium

# 95th percentile of the Gamma(2)-shaped jitter in units of its mean (the Gamma(2, 1)
# quantile 4.744 over its mean 2)
JITTER_P95 = 2.372


def airtime_of_bits(payload_bits: float, medium: Medium, mtu_bits: float,
                    access_s: float) -> float:
    """Air a message of ``payload_bits`` takes in fragments of at most ``mtu_bits``, each
    with its headers, its access wait and its PLCP."""
    full, rest = divmod(payload_bits, mtu_bits)
    each = float(medium.airtime_s(mtu_bits)) + access_s
    return full * each + (float(medium.airtime_s(rest)) + access_s if rest > 0 else 0.0)


def bits_for_airtime(allowance_s: float, medium: Medium, mtu_bits: float,
                     access_s: float) -> float:
    """The most payload bits whose fragments fit ``allowance_s`` of air (0 if none)."""
    each = float(medium.airtime_s(mtu_bits)) + access_s
    full = math.floor(max(allowance_s, 0.0) / each)
    left = allowance_s - full * each - access_s - medium.plcp_s
    bps = phy.mcs_for(medium.rate_bps).data_bits_per_symbol
    symbols = math.floor(left / phy.SYMBOL_S + 1e-9) if left > 0 else 0
    rest = symbols * bps - phy.SERVICE_BITS - phy.TAIL_BITS - medium.header_bits
    return full * mtu_bits + max(0.0, min(rest, mtu_bits))


class Sizing(Protocol):
    def budget_bits(self, station: int, budget_bits: float, *, neighbours: int) -> float:
        """What ``station`` may send this frame; ``neighbours``: the CP senders it knows
        of from their beacons, itself included."""

    def observe(self, *, cbr: float, senders: dict[int, float]) -> None:
        """The frame's outcome as every station senses it: the busy ratio and the air
        each CP sender's message held (seconds)."""


@dataclass
class Fixed:
    def budget_bits(self, station: int, budget_bits: float, *, neighbours: int) -> float:
        return budget_bits

    def observe(self, *, cbr: float, senders: dict[int, float]) -> None:
        pass


@dataclass
class FairShare:
    medium: Medium
    mtu_bits: float
    air_s: float                      # the air before the deadline, latency margins off
    window_s: float                   # one frame (the CBR's measurement interval)
    utilisation: float = 0.8
    _heard: int | None = None
    _other_s: float = 0.0

    def budget_bits(self, station: int, budget_bits: float, *, neighbours: int) -> float:
        # the senders heard last frame; where none sent (the first frame, or every share
        # too small for a fragment), the neighbours the beacons announce, so a silent
        # frame does not make every station think itself alone
        senders = max(1, self._heard or neighbours)
        other = self._other_s * self.air_s / self.window_s      # spread over the frame
        share = max(0.0, self.air_s * self.utilisation - other) / senders
        return min(budget_bits, bits_for_airtime(share, self.medium, self.mtu_bits,
                                                 self.medium.mean_access_s))

    def observe(self, *, cbr: float, senders: dict[int, float]) -> None:
        self._heard = len(senders)
        self._other_s = max(0.0, cbr * self.window_s - sum(senders.values()))


@dataclass
class Limeric:
    """TS 102 687 v1.2.1 clause 5.4; its Table 3 values by default."""

    medium: Medium
    mtu_bits: float
    window_s: float
    alpha: float = 0.016
    beta: float = 0.0012
    delta_max: float = 0.03
    delta_min: float = 0.0006
    g_plus_max: float = 0.0005
    g_minus_max: float = -0.00025
    cbr_target: float = 0.68
    update_period_s: float = 0.2
    delta: dict[int, float] = field(default_factory=dict)
    _measured: list[float] = field(default_factory=list)
    _since_update_s: float = 0.0

    def budget_bits(self, station: int, budget_bits: float, *, neighbours: int) -> float:
        delta = self.delta.setdefault(station, self.delta_max)
        return min(budget_bits, bits_for_airtime(delta * self.window_s, self.medium,
                                                 self.mtu_bits, self.medium.mean_access_s))

    def observe(self, *, cbr: float, senders: dict[int, float]) -> None:
        self._measured.append(cbr)
        self._since_update_s += self.window_s
        if self._since_update_s + 1e-9 < self.update_period_s:
            return
        measured = sum(self._measured) / len(self._measured)
        self._measured.clear()
        self._since_update_s = 0.0
        step = min(self.g_plus_max, max(self.g_minus_max,
                                        self.beta * (self.cbr_target - measured)))
        for station, delta in self.delta.items():
            self.delta[station] = min(self.delta_max, max(self.delta_min,
                                                          (1 - self.alpha) * delta + step))


def build_sizing(cfg, medium: Medium, frame_s: float) -> Sizing:
    """A sender's policy from a ``ChannelConfig`` (its sizing, deadline, latency, MTU).

    The air before the deadline leaves the fixed latency and the jitter's 95th
    percentile aside (Gamma(2): 2.37 times its mean), since a fragment that lands in
    the jitter's tail is late however small the message.
    """
    sizing, mtu_bits = cfg.sizing, cfg.codec.mtu_bytes * 8.0
    if sizing.policy == "fixed":
        return Fixed()
    if sizing.policy == "fair_share":
        air = cfg.deadline_s - cfg.latency.fixed_s - JITTER_P95 * cfg.latency.jitter_mean_s
        return FairShare(medium, mtu_bits, max(0.0, air), frame_s, sizing.utilisation)
    d = sizing.dcc
    return Limeric(medium, mtu_bits, frame_s, d.alpha, d.beta, d.delta_max, d.delta_min,
                   d.g_plus_max, d.g_minus_max, d.cbr_target, d.update_period_s)
