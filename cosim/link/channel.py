"""The V2V channel: which fragments reach the ego, and when, in sim time.

One call per frame and receiver. Every CAV offers the fragments of its message (their
sizes in bits, in send order); the channel

1. schedules them on one shared 802.11p medium: senders take turns in a fixed order
   (one fragment each per turn, or whole messages one after another), each fragment
   holding the air for ``overhead + (payload + MAC header) / rate``, so queueing grows
   with the load of every sender;
2. adds latency: propagation, a fixed stack delay and a Gamma(2)-shaped jitter with a
   given mean (Eclipse MOSAIC's delay model), one draw per link and frame;
3. decides loss per fragment: none, Bernoulli, Gilbert-Elliott bursts, or a physical
   link (3GPP TR 37.885 path loss and shadowing, LOS / NLOSv / NLOS from the scene's
   buildings and vehicles, SNR -> PER from the 802.11p table of Sepulcre et al.);
4. marks fragments that arrive after ``capture + deadline`` late.

Common random numbers: every per-frame draw comes from a generator seeded by (run
seed, frame, sender, receiver), nothing else. Its first draws are the link's
(blockage, LOS, jitter), always the same number of them; then one uniform per
fragment slot. So two methods that send the same number of fragments on a link see
the same loss pattern, and a method that sends fewer fragments sees a prefix of it;
whether a fragment is lost never depends on its size, on other links or on earlier
frames (its arrival time does depend on the load, which is the point of the medium).
Shadowing is a random field over the two antennas' positions, seeded by (run seed,
link) only, so it is correlated from frame to frame as the vehicles move (10 m / 13 m
decorrelation, TR 37.885) and is the same for every method. A frame's medium starts
empty: a sender drops what it could not send before its next message.
"""

from __future__ import annotations

import enum
import functools
import math

from dataclasses import dataclass
from typing import Literal, Protocol, Sequence

import numpy as np

SPEED_OF_LIGHT_MPS = 299_792_458.0

# 802.11p frame error rate against SNR, from the analytical model of Sepulcre et al.
# (IEEE Trans. Vehicular Technology, 2021): one packet size, the floor is theirs. The
# data rates the medium may use are cosim.core.config.DOT11P_RATES_BPS.
PER_TABLE_SNR_DB = np.array([0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0])
PER_TABLE = np.array([1.0, 1.0, 0.4, 1.5e-2, 4e-3, 3e-3, 2e-3, 1e-3])

# TR 37.885 shadowing standard deviations, dB; blocker height when no geometry is given.
SHADOW_SIGMA_DB = {"LOS": 3.0, "NLOSv": 3.0, "NLOS": 4.0}
SHADOW_DECORRELATION_M = {"LOS": 10.0, "NLOSv": 10.0, "NLOS": 13.0}
SHADOW_TERMS = 64                 # sinusoids per shadowing field
CAR_HEIGHT_M = 1.6

Condition = Literal["LOS", "NLOSv", "NLOS"]
Environment = Literal["urban", "highway"]


class Fate(enum.IntEnum):
    """What became of one fragment. A fragment the channel drops never arrives, so it is
    LOST even when its airtime ends past the deadline: LOST wins over LATE, and each
    fragment counts once."""

    DELIVERED = 0
    LOST = 1          # the channel dropped it
    LATE = 2          # it arrived after the fusion deadline


@dataclass(frozen=True, eq=False)
class Offer:
    """One CAV's fragments for this frame; ``vehicle`` indexes its own box in the scene."""

    sender: int
    position_m: np.ndarray          # (3,) antenna, world frame
    fragment_bits: np.ndarray       # (F,) payload bits per fragment, in send order
    vehicle: int | None = None


@dataclass(frozen=True, eq=False)
class Scene:
    """What can stand on the line of sight: (B, 7) buildings, (V, 7) vehicles, world frame."""

    building_boxes: np.ndarray
    vehicle_boxes: np.ndarray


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
class Outcome:
    """What became of one sender's fragments; ``arrival_s`` is NaN for lost ones."""

    sender: int
    fate: np.ndarray                 # (F,) Fate values
    arrival_s: np.ndarray            # (F,) sim time
    link: Link
    error_rate: float                # per-fragment loss probability of this link (mean)

    @property
    def delivered(self) -> np.ndarray:
        return self.fate == Fate.DELIVERED


# ---------------------------------------------------------------- medium


def airtime_s(payload_bits: np.ndarray | float, rate_bps: float, overhead_s: float = 40e-6,
              mac_header_bits: float = 240.0) -> np.ndarray:
    """Time one frame holds the medium: fixed overhead + (payload + MAC header) / rate."""
    return overhead_s + (np.asarray(payload_bits, dtype=np.float64) + mac_header_bits) / rate_bps


@dataclass(frozen=True)
class Medium:
    """One shared channel; all senders to the receiver contend for it."""

    rate_bps: float = 6e6
    overhead_s: float = 40e-6
    mac_header_bits: float = 240.0
    scheduling: Literal["interleave", "sequential"] = "interleave"
    order: Literal["round_robin", "sender_id"] = "round_robin"

    def turn_order(self, senders: Sequence[int], frame: int) -> list[int]:
        """Positions of ``senders`` in turn order; round robin rotates the start per frame."""
        ranked = sorted(range(len(senders)), key=lambda i: senders[i])
        if self.order == "round_robin" and ranked:
            shift = frame % len(ranked)
            ranked = ranked[shift:] + ranked[:shift]
        return ranked

    def finish_times_s(self, fragment_bits: Sequence[np.ndarray],
                       turns: Sequence[int]) -> list[np.ndarray]:
        """When each fragment's last bit leaves the air, in seconds after the medium opens.

        ``turns`` lists sender positions in turn order. Interleaved, the medium serves
        one fragment per sender per round (what fair CSMA contention gives on average);
        sequential, each sender sends its whole message in its turn.
        """
        rank = {s: i for i, s in enumerate(turns)}
        keys, times = [], []
        for s, bits in enumerate(fragment_bits):
            bits = np.asarray(bits, dtype=np.float64)
            index = np.arange(len(bits))
            primary = index if self.scheduling == "interleave" else np.full(len(bits), rank[s])
            secondary = np.full(len(bits), rank[s]) if self.scheduling == "interleave" else index
            keys.append(np.stack([primary, secondary], 1))
            times.append(airtime_s(bits, self.rate_bps, self.overhead_s, self.mac_header_bits))
        if not keys:
            return []
        key = np.concatenate(keys)                       # (T, 2) round/turn keys
        order = np.lexsort((key[:, 1], key[:, 0]))
        finish = np.empty(len(key))
        finish[order] = np.cumsum(np.concatenate(times)[order])
        bounds = np.cumsum([0] + [len(b) for b in fragment_bits])
        return [finish[bounds[i]:bounds[i + 1]] for i in range(len(fragment_bits))]


# ---------------------------------------------------------------- physical layer


def path_loss_db(distance_m: np.ndarray | float, condition: Condition,
                 environment: Environment = "urban", carrier_hz: float = 5.9e9) -> np.ndarray:
    """3GPP TR 37.885 path loss without shadowing or blockage (NLOSv: use the LOS value).

    NLOS is never below LOS: the NLOS formula undercuts LOS under 1.3 m.
    """
    d = np.maximum(np.asarray(distance_m, dtype=np.float64), 1.0)
    fc = carrier_hz / 1e9
    if environment == "highway":
        los = 32.4 + 20 * np.log10(d) + 20 * np.log10(fc)
    else:
        los = 38.77 + 16.7 * np.log10(d) + 18.2 * np.log10(fc)
    if condition != "NLOS":
        return los
    return np.maximum(los, 36.85 + 30 * np.log10(d) + 18.9 * np.log10(fc))


def blockage_db(distance_m: float, tx_height_m: float, rx_height_m: float,
                blocker_height_m: float, z: float) -> float:
    """TR 37.885 NLOSv loss: a normal in dB, clipped at 0, by antenna vs blocker height."""
    if tx_height_m > blocker_height_m and rx_height_m > blocker_height_m:
        return 0.0
    extra = max(0.0, 15 * math.log10(max(distance_m, 1.0)) - 41)
    below = tx_height_m <= blocker_height_m and rx_height_m <= blocker_height_m
    mu, sigma = (9.0 + extra, 4.5) if below else (5.0 + extra, 4.0)
    return max(0.0, mu + sigma * z)


def per_from_snr(snr_db: np.ndarray | float) -> np.ndarray:
    """Packet error rate, log-interpolated in the 802.11p table; flat beyond its ends."""
    log_per = np.interp(snr_db, PER_TABLE_SNR_DB, np.log10(PER_TABLE))
    return 10.0 ** log_per


def los_probability(distance_m: float, environment: Environment) -> float:
    """TR 37.885 LOS probability, for when the scene's geometry is not used."""
    d = distance_m
    if environment == "highway":
        return min(1.0, 2.1013e-6 * d * d - 0.002 * d + 1.0193) if d <= 475 else \
            max(0.0, 0.54 - 0.001 * (d - 475))
    return min(1.0, 1.05 * math.exp(-0.0114 * d))


def segment_hits_boxes(start: np.ndarray, end: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """True where a 3-D segment start -> end passes through an oriented box.

    ``start``/``end`` are (3,) or (S, 3); boxes (N, 7) are x, y, z (centre), l, w, h,
    yaw. Returns (N,) or (S, N). Each segment is moved into each box's frame and
    clipped against its three slabs (Kay-Kajiya), all pairs at once.
    """
    start = np.asarray(start, dtype=np.float64)
    single = start.ndim == 1
    p_start = start.reshape(-1, 1, 3)                                 # (S, 1, 3)
    p_end = np.asarray(end, dtype=np.float64).reshape(-1, 1, 3)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    centre, half, yaw = boxes[:, :3], boxes[:, 3:6] / 2.0, boxes[:, 6]
    cos, sin = np.cos(yaw), np.sin(yaw)

    def local(p: np.ndarray) -> np.ndarray:          # (S, N, 3): points in every box's frame
        d = p - centre
        out = np.empty(d.shape)
        out[..., 0] = cos * d[..., 0] + sin * d[..., 1]
        out[..., 1] = cos * d[..., 1] - sin * d[..., 0]
        out[..., 2] = d[..., 2]
        return out

    p0 = local(p_start)
    step = local(p_end) - p0
    parallel = step == 0.0
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t_a = (-half - p0) / step
        t_b = (half - p0) / step
    inside = np.abs(p0) <= half
    t_in = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t_a, t_b))
    t_out = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(t_a, t_b))
    enter, leave = t_in.max(axis=2), t_out.min(axis=2)                 # (S, N)
    hits = (enter <= leave) & (leave >= 0.0) & (enter <= 1.0)
    return hits[0] if single else hits


def link_conditions(tx_m: np.ndarray, rx_m: np.ndarray, scene: Scene,
                    exclude: Sequence[Sequence[int]] = ()) -> list[tuple[Condition, float]]:
    """Per link (S,) of tx (S, 3) -> rx (3,): LOS, NLOSv (a vehicle on the line, with
    the top height of the tallest such) or NLOS (a building); ``exclude`` lists, per
    link, the vehicles that carry its own antennas."""
    tx = np.asarray(tx_m, dtype=np.float64).reshape(-1, 3)
    rx = np.broadcast_to(np.asarray(rx_m, dtype=np.float64), tx.shape)
    walls = segment_hits_boxes(tx, rx, scene.building_boxes).any(axis=1)
    hits = segment_hits_boxes(tx, rx, scene.vehicle_boxes)            # (S, V)
    tops = scene.vehicle_boxes[:, 2] + scene.vehicle_boxes[:, 5] / 2.0
    out: list[tuple[Condition, float]] = []
    for s in range(len(tx)):
        own = [i for i in (exclude[s] if s < len(exclude) else ()) if 0 <= i < hits.shape[1]]
        hits[s, own] = False
        if walls[s]:
            out.append(("NLOS", 0.0))
        elif hits[s].any():
            out.append(("NLOSv", float(tops[hits[s]].max())))
        else:
            out.append(("LOS", 0.0))
    return out


def link_condition(tx_m: np.ndarray, rx_m: np.ndarray, scene: Scene,
                   exclude: Sequence[int] = ()) -> tuple[Condition, float]:
    """One link's condition; see :func:`link_conditions`."""
    return link_conditions(np.asarray(tx_m).reshape(1, 3), rx_m, scene, [list(exclude)])[0]


@functools.lru_cache(maxsize=4096)
def _shadow_field(seed: int, low: int, high: int, end: int,
                  decorrelation_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Wave vectors (M, 2) and phases (M,) of one end's field of one (unordered) link."""
    rng = np.random.default_rng(np.random.SeedSequence(
        [seed, low, high, end, int(round(decorrelation_m * 1000)), 0x5AD0]))
    # exp(-r / d) in 2-D has a bivariate Student-t (1 dof) spectrum: normal / |normal| / d
    k = rng.standard_normal((SHADOW_TERMS, 2)) / (
        decorrelation_m * np.abs(rng.standard_normal((SHADOW_TERMS, 1))))
    return k, rng.uniform(0.0, 2 * np.pi, SHADOW_TERMS)


def shadow_z(seed: int, a: int, b: int, position_a_m: np.ndarray, position_b_m: np.ndarray,
             decorrelation_m: float) -> float:
    """Shadowing of link a <-> b as a standard normal, a pure function of where its ends are.

    The sum of two random-phase fields, one per end, each a sum of sinusoids whose
    correlation is exp(-distance / decorrelation) (Gudmundson's model, in space): a
    vehicle that moves 1 m keeps nearly the same fade, one that moves 50 m draws a new
    one. Symmetric in a and b, so both directions of a link see the same shadowing.
    """
    if a > b:
        a, b, position_a_m, position_b_m = b, a, position_b_m, position_a_m
    total = 0.0
    for end, position in enumerate((position_a_m, position_b_m)):
        k, phase = _shadow_field(seed, a, b, end, decorrelation_m)
        total += float(np.cos(k @ np.asarray(position, dtype=np.float64)[:2] + phase).sum())
    return total * math.sqrt(2.0 / SHADOW_TERMS) / math.sqrt(2.0)


# ---------------------------------------------------------------- loss models


class LossModel(Protocol):
    def error_rate(self, link: Link) -> float:
        """Mean per-fragment loss probability on this link."""

    def lost(self, uniforms: np.ndarray, link: Link) -> np.ndarray:
        """(F,) True for lost fragments, from one uniform draw per fragment slot."""


@dataclass(frozen=True)
class NoLoss:
    def error_rate(self, link: Link) -> float:
        return 0.0

    def lost(self, uniforms: np.ndarray, link: Link) -> np.ndarray:
        return np.zeros(len(uniforms), dtype=bool)


@dataclass(frozen=True)
class Bernoulli:
    probability: float

    def error_rate(self, link: Link) -> float:
        return self.probability

    def lost(self, uniforms: np.ndarray, link: Link) -> np.ndarray:
        return uniforms < self.probability


@dataclass(frozen=True)
class GilbertElliott:
    """Two-state bursts: ``p`` = P(good -> bad), ``r`` = P(bad -> good); bad loses all.

    Each frame's chain starts in its stationary state, drawn from the first slot's
    uniform, so a frame's pattern depends on nothing before it.
    """

    p: float
    r: float

    @classmethod
    def from_loss(cls, loss: float, burst_length: float) -> "GilbertElliott":
        """Stationary loss p / (p + r) and mean burst length 1 / r."""
        r = 1.0 / burst_length
        return cls(p=loss * r / (1.0 - loss), r=r)

    def error_rate(self, link: Link) -> float:
        return self.p / (self.p + self.r) if self.p + self.r > 0 else 0.0

    def lost(self, uniforms: np.ndarray, link: Link) -> np.ndarray:
        out = np.zeros(len(uniforms), dtype=bool)
        if not len(uniforms):
            return out
        bad = bool(uniforms[0] < self.error_rate(link))
        out[0] = bad
        for i, u in enumerate(uniforms[1:].tolist(), start=1):
            bad = u >= self.r if bad else u < self.p
            out[i] = bad
        return out


@dataclass(frozen=True)
class Physical:
    """Link budget -> SNR -> PER; the fragment is lost when its uniform falls below PER."""

    environment: Environment = "urban"
    carrier_hz: float = 5.9e9
    tx_power_dbm: float = 23.0
    noise_floor_dbm: float = -95.0
    shadowing: bool = True

    def snr_db(self, link: Link) -> float:
        loss = float(path_loss_db(link.distance_m, link.condition, self.environment,
                                  self.carrier_hz))
        if self.shadowing:
            loss += SHADOW_SIGMA_DB[link.condition] * link.shadow_z
        if link.condition == "NLOSv":
            loss += blockage_db(link.distance_m, link.tx_height_m, link.rx_height_m,
                                link.blocker_height_m, link.blockage_z)
        return self.tx_power_dbm - loss - self.noise_floor_dbm

    def error_rate(self, link: Link) -> float:
        return float(per_from_snr(self.snr_db(link)))

    def lost(self, uniforms: np.ndarray, link: Link) -> np.ndarray:
        return uniforms < self.error_rate(link)


@dataclass(frozen=True)
class Latency:
    """Fixed stack delay plus a Gamma(2, mean / 2) jitter, drawn once per link and frame."""

    fixed_s: float = 0.010
    jitter_mean_s: float = 0.005

    def delay_s(self, gamma2: float) -> float:
        """``gamma2`` is a Gamma(shape 2, scale 1) draw (mean 2)."""
        return self.fixed_s + self.jitter_mean_s * gamma2 / 2.0


# ---------------------------------------------------------------- the channel


def link_generator(seed: int, frame: int, sender: int, receiver: int) -> np.random.Generator:
    """The one random stream of a link in a frame: a pure function of its four ids."""
    return np.random.default_rng(np.random.SeedSequence([seed, frame, sender, receiver]))


class Channel:
    """Shared medium + loss + latency + deadline; ``transmit`` is a pure function of its input."""

    def __init__(self, *, seed: int, medium: Medium = Medium(), loss: LossModel = NoLoss(),
                 latency: Latency = Latency(), deadline_s: float = 0.1,
                 environment: Environment = "urban", use_geometry: bool = True):
        self.seed = seed
        self.medium = medium
        self.loss = loss
        self.latency = latency
        self.deadline_s = deadline_s
        self.environment = environment
        self.use_geometry = use_geometry

    def transmit(self, *, frame: int, capture_s: float, receiver: int,
                 receiver_position_m: np.ndarray, offers: Sequence[Offer],
                 scene: Scene | None = None, receiver_vehicle: int | None = None
                 ) -> list[Outcome]:
        """Fates and arrival times of every offered fragment, one Outcome per offer."""
        senders = [o.sender for o in offers]
        if len(set(senders)) != len(senders):
            raise ValueError("each sender may make one offer per frame")
        turns = self.medium.turn_order(senders, frame)
        finish = self.medium.finish_times_s([o.fragment_bits for o in offers], turns)
        rx = np.asarray(receiver_position_m, dtype=np.float64)
        tx = np.array([np.asarray(o.position_m, dtype=np.float64) for o in offers]).reshape(-1, 3)
        geometry = None
        if self.use_geometry and scene is not None and offers:
            own = [[i for i in (o.vehicle, receiver_vehicle) if i is not None] for o in offers]
            geometry = link_conditions(tx, rx, scene, own)
        outcomes = []
        for s, (offer, done) in enumerate(zip(offers, finish)):
            rng = link_generator(self.seed, frame, offer.sender, receiver)
            blockage_z, los_u = rng.standard_normal(), rng.random()
            delay = self.latency.delay_s(rng.gamma(2.0))
            uniforms = rng.random(len(done))                # one per fragment slot
            distance = float(np.linalg.norm(tx[s] - rx))
            if geometry is not None:
                condition, blocker = geometry[s]
            elif los_u < los_probability(distance, self.environment):
                condition, blocker = "LOS", 0.0
            else:
                condition, blocker = "NLOSv", CAR_HEIGHT_M
            shadow = shadow_z(self.seed, offer.sender, receiver, tx[s], rx,
                              SHADOW_DECORRELATION_M[condition])
            link = Link(distance, condition, float(tx[s, 2]), float(rx[2]), blocker, shadow,
                        blockage_z)
            arrival = capture_s + delay + link.distance_m / SPEED_OF_LIGHT_MPS + done
            fate = np.where(arrival > capture_s + self.deadline_s, Fate.LATE, Fate.DELIVERED)
            lost = self.loss.lost(uniforms, link)
            fate = np.where(lost, Fate.LOST, fate).astype(np.int8)
            outcomes.append(Outcome(offer.sender, fate, np.where(lost, np.nan, arrival), link,
                                    self.loss.error_rate(link)))
        return outcomes


def build_channel(cfg, seed: int) -> Channel:
    """A Channel from a ``ChannelConfig`` (the one place that reads it)."""
    medium = Medium(cfg.medium.rate_bps, cfg.medium.frame_overhead_s, cfg.medium.mac_header_bits,
                    cfg.medium.scheduling, cfg.medium.order)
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
        loss = Physical(phy.environment, phy.carrier_frequency_hz, phy.tx_power_dbm,
                        phy.noise_floor_dbm, phy.shadowing)
    return Channel(seed=seed, medium=medium, loss=loss,
                   latency=Latency(cfg.latency.fixed_s, cfg.latency.jitter_mean_s),
                   deadline_s=cfg.deadline_s, environment=phy.environment,
                   use_geometry=phy.geometry)
