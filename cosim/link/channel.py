"""The V2V channel: which fragments reach the ego, and when, in sim time.

One call per frame and receiver. Every CAV offers the fragments of its message (their
sizes in bits, in send order); the channel

1. puts them on one shared 802.11p medium (:mod:`cosim.link.medium`): EDCA broadcast
   access with AIFS, backoff and collisions by default, each frame holding the air
   for its airtime in whole OFDM symbols (:mod:`cosim.link.phy`), so queueing grows
   with the load of every sender;
2. adds latency: propagation, a fixed stack delay and a Gamma(2)-shaped jitter with a
   given mean (Eclipse MOSAIC's delay model), one draw per link and frame;
3. decides loss per fragment: none, Bernoulli, Gilbert-Elliott bursts, or a physical
   link (3GPP TR 37.885 path loss and shadowing, LOS / NLOSv / NLOS from the scene's
   buildings and vehicles, :mod:`cosim.link.propagation`; PER from the SINR, the
   frame's length and the MCS by the NIST error-rate model, :mod:`cosim.link.phy`).
   Frames that overlap on the air interfere: the physical model adds the other
   frames' received power to the noise, so the strongest may survive (capture); the
   other models, which know no power, lose every frame of a collision;
4. marks fragments that arrive after ``capture + deadline`` late.

Common random numbers: every per-frame draw comes from a generator seeded by (run
seed, frame, sender, receiver), nothing else. Its first draws are the link's
(blockage, LOS, jitter), always the same number of them; then one uniform per
fragment slot. So two methods that send the same number of fragments on a link see
the same draws, and a method that sends fewer fragments sees a prefix of them. Whether
a fragment is lost depends on its draw and its loss probability; the physical model's
probability grows with the fragment's length and with what overlaps it, the others'
does not. The medium's backoffs are a stream per (run seed, frame, sender).
Shadowing is a random field over the two antennas' positions, seeded by (run seed,
link) only, so it is correlated from frame to frame as the vehicles move (10 m / 13 m
decorrelation, TR 37.885) and is the same for every method. Each call is one frame's
medium: what a sender still queues from earlier frames (``channel.queue``,
:mod:`cosim.link.backlog`) comes in as the head of its offer.
"""

from __future__ import annotations

import dataclasses
import enum

from dataclasses import dataclass
from typing import ClassVar, Literal, Protocol, Sequence

import numpy as np

from cosim.link.medium import Medium
from cosim.link.phy import packet_error_rate
from cosim.link.propagation import (CAR_HEIGHT_M, SHADOW_DECORRELATION_M, SHADOW_SIGMA_DB,
                                    Condition, Environment, Scene, blockage_db,
                                    link_conditions, los_probability, path_loss_db, shadow_z)

SPEED_OF_LIGHT_MPS = 299_792_458.0


class Fate(enum.IntEnum):
    """What became of one fragment. A fragment the channel drops never arrives, so it is
    LOST even when its airtime ends past the deadline: LOST wins over LATE, and each
    fragment counts once."""

    DELIVERED = 0
    LOST = 1          # the channel dropped it (link errors or a collision)
    LATE = 2          # it arrived after the fusion deadline


@dataclass(frozen=True, eq=False)
class Offer:
    """One CAV's fragments for this frame; ``vehicle`` indexes its own box in the scene."""

    sender: int
    position_m: np.ndarray          # (3,) antenna, world frame
    fragment_bits: np.ndarray       # (F,) payload bits per fragment, in send order
    vehicle: int | None = None
    ready_s: np.ndarray | None = None   # (F,) handed to the MAC, after the medium opens
    held: int = 0                       # leading fragments queued from earlier frames


@dataclass(frozen=True)
class Link:
    """One sender -> receiver link in one frame, with the link-level normal draws."""

    distance_m: float
    condition: Condition
    tx_height_m: float
    rx_height_m: float
    blocker_height_m: float          # top of the tallest vehicle on the line (NLOSv)
    shadow_z: float                  # standard normal: shadowing field at the two antennas
    blockage_z: float                # standard normal draw of this link and frame


@dataclass(frozen=True, eq=False)
class OnAir:
    """What one link's frames were on the air: their MPDU sizes (payload + MAC header),
    the medium's rate, and the received power of the frames that overlapped each."""

    mpdu_bits: np.ndarray            # (F,)
    rate_bps: float
    interference_mw: np.ndarray      # (F,) 0 where a frame had the air to itself


@dataclass(frozen=True, eq=False)
class Outcome:
    """What became of one sender's fragments; ``arrival_s`` is NaN for lost ones."""

    sender: int
    fate: np.ndarray                 # (F,) Fate values
    arrival_s: np.ndarray            # (F,) sim time
    link: Link
    error_rate: float                # mean per-fragment loss probability (0 with none sent)
    collided: np.ndarray             # (F,) True where another frame overlapped it on the air
    start_s: np.ndarray | None = None  # (F,) on the air, seconds after the medium opened

    @property
    def delivered(self) -> np.ndarray:
        return self.fate == Fate.DELIVERED

    def after(self, skip: int, dropped: int = 0) -> Outcome:
        """The fates of fragments ``skip`` onward, and ``dropped`` more that never went on
        the air (LOST): one message's, when a queue sent others ahead of it and cut its tail."""
        if skip == 0 and dropped == 0:
            return self
        def cut(a: np.ndarray, fill) -> np.ndarray:
            return np.concatenate([a[skip:], np.full(dropped, fill, dtype=a.dtype)])
        start = None if self.start_s is None else cut(self.start_s, np.nan)
        return dataclasses.replace(self, fate=cut(self.fate, Fate.LOST),
                                   arrival_s=cut(self.arrival_s, np.nan),
                                   collided=cut(self.collided, False), start_s=start)


@dataclass(frozen=True, eq=False)
class Delivery:
    """One frame on the channel: an Outcome per offer, in offer order, and the channel
    busy ratio (CBR) of the frame's first ``cbr_window`` (every station hears every
    other, so the ego and each sender sense the same)."""

    outcomes: list[Outcome]
    cbr: float
    background_frames: int          # other V2X frames that shared the medium


# ---------------------------------------------------------------- loss models


class LossModel(Protocol):
    # True when the model decides overlapping frames itself, from their power; else the
    # channel loses every frame of a collision.
    captures: ClassVar[bool]

    def error_rates(self, link: Link, air: OnAir) -> np.ndarray:
        """(F,) loss probability of each frame on this link."""

    def lost(self, uniforms: np.ndarray, rates: np.ndarray) -> np.ndarray:
        """(F,) True for lost fragments, from one uniform draw per fragment slot and the
        frames' ``error_rates`` (computed once, by the channel)."""


@dataclass(frozen=True)
class NoLoss:
    captures: ClassVar[bool] = False

    def error_rates(self, link: Link, air: OnAir) -> np.ndarray:
        return np.zeros(len(air.mpdu_bits))

    def lost(self, uniforms: np.ndarray, rates: np.ndarray) -> np.ndarray:
        return np.zeros(len(uniforms), dtype=bool)


@dataclass(frozen=True)
class Bernoulli:
    probability: float
    captures: ClassVar[bool] = False

    def error_rates(self, link: Link, air: OnAir) -> np.ndarray:
        return np.full(len(air.mpdu_bits), self.probability)

    def lost(self, uniforms: np.ndarray, rates: np.ndarray) -> np.ndarray:
        return uniforms < rates


@dataclass(frozen=True)
class GilbertElliott:
    """Two-state bursts: ``p`` = P(good -> bad), ``r`` = P(bad -> good); bad loses all.

    Each frame's chain starts in its stationary state, drawn from the first slot's
    uniform, so a frame's pattern depends on nothing before it.
    """

    p: float
    r: float
    captures: ClassVar[bool] = False

    @classmethod
    def from_loss(cls, loss: float, burst_length: float) -> "GilbertElliott":
        """Stationary loss p / (p + r) and mean burst length 1 / r."""
        r = 1.0 / burst_length
        return cls(p=loss * r / (1.0 - loss), r=r)

    @property
    def mean_loss(self) -> float:
        return self.p / (self.p + self.r) if self.p + self.r > 0 else 0.0

    def error_rates(self, link: Link, air: OnAir) -> np.ndarray:
        return np.full(len(air.mpdu_bits), self.mean_loss)

    def lost(self, uniforms: np.ndarray, rates: np.ndarray) -> np.ndarray:
        out = np.zeros(len(uniforms), dtype=bool)
        if not len(uniforms):
            return out
        bad = bool(uniforms[0] < self.mean_loss)
        out[0] = bad
        for i, u in enumerate(uniforms[1:].tolist(), start=1):
            bad = u >= self.r if bad else u < self.p
            out[i] = bad
        return out


@dataclass(frozen=True)
class Physical:
    """Link budget -> SINR -> PER of each frame (NIST model, by its length and the MCS);
    a fragment is lost when its uniform falls below its PER."""

    environment: Environment = "urban"
    carrier_hz: float = 5.9e9
    tx_power_dbm: float = 23.0
    noise_floor_dbm: float = -95.0
    shadowing: bool = True
    captures: ClassVar[bool] = True

    def rx_power_dbm(self, link: Link) -> float:
        loss = float(path_loss_db(link.distance_m, link.condition, self.environment,
                                  self.carrier_hz))
        if self.shadowing:
            loss += SHADOW_SIGMA_DB[link.condition] * link.shadow_z
        if link.condition == "NLOSv":
            loss += blockage_db(link.distance_m, link.tx_height_m, link.rx_height_m,
                                link.blocker_height_m, link.blockage_z)
        return self.tx_power_dbm - loss

    def snr_db(self, link: Link) -> float:
        return self.rx_power_dbm(link) - self.noise_floor_dbm

    def sinr_db(self, link: Link, interference_mw: np.ndarray) -> np.ndarray:
        noise_mw = 10.0 ** (self.noise_floor_dbm / 10.0)
        return self.rx_power_dbm(link) - 10.0 * np.log10(noise_mw + np.asarray(interference_mw))

    def error_rates(self, link: Link, air: OnAir) -> np.ndarray:
        return packet_error_rate(self.sinr_db(link, air.interference_mw), air.mpdu_bits,
                                 air.rate_bps)

    def lost(self, uniforms: np.ndarray, rates: np.ndarray) -> np.ndarray:
        return uniforms < rates


@dataclass(frozen=True)
class Latency:
    """Fixed stack delay plus a Gamma(2, mean / 2) jitter, drawn once per link and frame.

    ``jitter_side``: where the jitter is spent. ``sender`` (default): before the medium,
    in the sender's stack, so each message is handed to the MAC at a time of its own and
    senders that captured together do not all contend at the same instant; ``receiver``:
    after the air, with the fixed delay (every message handed over at capture)."""

    fixed_s: float = 0.010
    jitter_mean_s: float = 0.005
    jitter_side: Literal["sender", "receiver"] = "sender"

    def jitter_s(self, gamma2: float) -> float:
        """``gamma2`` is a Gamma(shape 2, scale 1) draw (mean 2)."""
        return self.jitter_mean_s * gamma2 / 2.0

    def handover_s(self, gamma2: float) -> float:
        """When the message reaches the MAC, after the medium opens."""
        return self.jitter_s(gamma2) if self.jitter_side == "sender" else 0.0

    def after_air_s(self, gamma2: float) -> float:
        """Delay between a frame leaving the air and its arrival (propagation aside)."""
        return self.fixed_s + (self.jitter_s(gamma2) if self.jitter_side == "receiver" else 0.0)


# ---------------------------------------------------------------- the channel


def link_generator(seed: int, frame: int, sender: int, receiver: int) -> np.random.Generator:
    """The one random stream of a link in a frame: a pure function of its four ids."""
    return np.random.default_rng(np.random.SeedSequence([seed, frame, sender, receiver]))


class Channel:
    """Shared medium + loss + latency + deadline; ``transmit`` is a pure function of its input."""

    def __init__(self, *, seed: int, medium: Medium = Medium(), loss: LossModel = NoLoss(),
                 latency: Latency = Latency(), deadline_s: float = 0.1,
                 environment: Environment = "urban", use_geometry: bool = True,
                 cbr_window_s: float = 0.1):
        self.seed = seed
        self.cbr_window_s = cbr_window_s
        self.medium = medium
        self.loss = loss
        self.latency = latency
        self.deadline_s = deadline_s
        self.environment = environment
        self.use_geometry = use_geometry

    def transmit(self, *, frame: int, capture_s: float, receiver: int,
                 receiver_position_m: np.ndarray, offers: Sequence[Offer],
                 scene: Scene | None = None, receiver_vehicle: int | None = None,
                 background: Sequence[Offer] = ()) -> Delivery:
        """Fates and arrival times of every offered fragment, one Outcome per offer.

        ``background`` frames (other V2X traffic, e.g. beacons) hold the medium and
        interfere at the receiver like any frame, and get no Outcome.
        """
        every = [*offers, *background]
        senders = [o.sender for o in every]
        if len(set(senders)) != len(senders):
            raise ValueError("each sender may make one offer per frame")
        bits = [np.asarray(o.fragment_bits, dtype=np.float64) for o in every]
        # each link's draws, in a fixed order: blockage, LOS, jitter, one per fragment slot
        rngs = [link_generator(self.seed, frame, o.sender, receiver) for o in every]
        link_draws = [(rng.standard_normal(), rng.random(), rng.gamma(2.0)) for rng in rngs]
        draws = [rng.random(len(b)) for rng, b in zip(rngs, bits)]
        ready = self._ready(every, bits, [g for _, _, g in link_draws], len(offers))
        on_air = self.medium.schedule(bits, senders, seed=self.seed, frame=frame, ready_s=ready)
        rx = np.asarray(receiver_position_m, dtype=np.float64)
        tx = np.array([np.asarray(o.position_m, dtype=np.float64) for o in every]).reshape(-1, 3)
        geometry = None
        if self.use_geometry and scene is not None and every:
            own = [[i for i in (o.vehicle, receiver_vehicle) if i is not None] for o in every]
            geometry = link_conditions(tx, rx, scene, own)
        links, delays = [], []
        for s, offer in enumerate(every):
            blockage_z, los_u, gamma2 = link_draws[s]
            delays.append(self.latency.after_air_s(gamma2))
            distance = float(np.linalg.norm(tx[s] - rx))
            if geometry is not None:
                condition, blocker = geometry[s]
            elif los_u < los_probability(distance, self.environment):
                condition, blocker = "LOS", 0.0
            else:
                condition, blocker = "NLOSv", CAR_HEIGHT_M
            shadow = shadow_z(self.seed, offer.sender, receiver, tx[s], rx,
                              SHADOW_DECORRELATION_M[condition])
            links.append(Link(distance, condition, float(tx[s, 2]), float(rx[2]), blocker,
                              shadow, blockage_z))
        collided = on_air.collided()
        if self.loss.captures and every:
            power_mw = [10.0 ** (self.loss.rx_power_dbm(link) / 10.0) for link in links]
            interference = on_air.overlap_sum(np.array(power_mw))
        else:
            interference = [np.zeros(len(b)) for b in bits]
        outcomes = []
        for s, (offer, link) in enumerate(zip(offers, links)):
            air = OnAir(bits[s] + self.medium.header_bits, self.medium.rate_bps,
                        interference[s])
            arrival = (capture_s + delays[s] + link.distance_m / SPEED_OF_LIGHT_MPS
                       + on_air.end_s[s])
            fate = np.where(arrival > capture_s + self.deadline_s, Fate.LATE, Fate.DELIVERED)
            rates = self.loss.error_rates(link, air)
            lost = self.loss.lost(draws[s], rates)
            if not self.loss.captures:
                lost = lost | collided[s]
                rates = np.where(collided[s], 1.0, rates)
            fate = np.where(lost, Fate.LOST, fate).astype(np.int8)
            outcomes.append(Outcome(offer.sender, fate, np.where(lost, np.nan, arrival), link,
                                    float(rates.mean()) if len(rates) else 0.0, collided[s],
                                    on_air.start_s[s]))
        return Delivery(outcomes, on_air.busy_share(self.cbr_window_s),
                        sum(len(b) for b in bits[len(offers):]))


    def _ready(self, every: Sequence[Offer], bits: list[np.ndarray], gamma2: list[float],
               cp_offers: int) -> list[np.ndarray] | None:
        """When each frame reaches the MAC: a CP message at its sender's hand-over (its
        ``held`` head, queued from earlier frames, at once), a background frame at its
        own ``ready_s``; None when everything is there when the medium opens."""
        ready = []
        for s, (offer, b) in enumerate(zip(every, bits)):
            at = np.zeros(len(b)) if offer.ready_s is None else np.asarray(offer.ready_s, float)
            if s < cp_offers:
                handover = np.full(len(b), self.latency.handover_s(gamma2[s]))
                handover[:offer.held] = 0.0
                at = np.maximum(at, handover)
            ready.append(at)
        return ready if any(r.any() for r in ready) else None


def build_medium(cfg) -> Medium:
    """The shared medium of a ``ChannelConfig`` (its rate, access and header stack)."""
    m = cfg.medium
    return Medium(m.rate_bps, m.frame_overhead_s, cfg.stack.total_bits, m.access,
                  m.access_category, m.scheduling, m.order)


def build_channel(cfg, seed: int, environment: Environment, frame_s: float = 0.1) -> Channel:
    """A Channel from a ``ChannelConfig`` (the one place that reads it), in the scenario's
    resolved path-loss ``environment``; its CBR is measured over each ``frame_s``."""
    medium = build_medium(cfg)
    loss_cfg, phy = cfg.loss, cfg.physical
    if loss_cfg.model == "none":
        loss: LossModel = NoLoss()
    elif loss_cfg.model == "bernoulli":
        loss = Bernoulli(loss_cfg.probability)
    elif loss_cfg.model == "gilbert_elliott":
        loss = (GilbertElliott(loss_cfg.p_good_bad, loss_cfg.p_bad_good)
                if loss_cfg.p_good_bad is not None
                else GilbertElliott.from_loss(loss_cfg.probability, loss_cfg.burst_length))
    else:
        loss = Physical(environment, phy.carrier_frequency_hz, phy.tx_power_dbm,
                        phy.noise_floor_dbm, phy.shadowing)
    return Channel(seed=seed, medium=medium, loss=loss,
                   latency=Latency(cfg.latency.fixed_s, cfg.latency.jitter_mean_s,
                                   cfg.latency.jitter_side),
                   deadline_s=cfg.deadline_s, environment=environment,
                   use_geometry=phy.geometry, cbr_window_s=frame_s)
