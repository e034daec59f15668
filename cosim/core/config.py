"""Scenario files: YAML -> frozen dataclasses, validated once, spelled once.

Every section is a frozen dataclass. A field that carries a unit is named with it
(``comm_range_m``) and declared with :func:`quantity`; in YAML it is written
without the suffix and with a unit (``comm_range: 70m``), parsed by
:mod:`cosim.core.units`; a budget (``run.budget``) is a size per message or a rate,
which the loader divides by the scenario's ``frame_rate``. Unknown keys, wrong types,
out-of-range values and bad units raise :class:`~cosim.core.errors.ConfigError` naming
the file and the dotted key path.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import re
import types

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import yaml

from cosim.core import units
from cosim.core.errors import ConfigError, UnitError

_SUFFIX = {"distance": "_m", "duration": "_s", "angle": "_rad", "frequency": "_hz",
           "speed": "_mps", "size": "_bits", "rate": "_bps", "power": "_dbm", "gain": "_db",
           "budget": "_bits"}


def quantity(kind: str, default: Any = dataclasses.MISSING, *, lo: float | None = None,
             hi: float | None = None, lo_open: bool = False) -> Any:
    """A field holding a quantity of ``kind`` in SI base units; YAML gives it with a unit.

    ``kind`` is a kind of :mod:`cosim.core.units` or ``"budget"``: bits per message, given
    as a size or as a rate per second (:func:`cosim.core.units.budget_bits`).
    """
    return field(default=default, metadata={"unit": kind, "lo": lo, "hi": hi, "lo_open": lo_open})


def bounded(default: Any = dataclasses.MISSING, *, lo: float | None = None,
            hi: float | None = None, lo_open: bool = False) -> Any:
    """A plain number with an allowed range."""
    return field(default=default, metadata={"lo": lo, "hi": hi, "lo_open": lo_open})


def yaml_key(f: dataclasses.Field) -> str:
    kind = f.metadata.get("unit")
    if kind and f.name.endswith(_SUFFIX[kind]):
        return f.name[: -len(_SUFFIX[kind])]
    return f.name


# ---------------------------------------------------------------- sections

# Vehicle classes the traffic mix may name; every one is detected as "vehicle".
VEHICLE_CLASSES = ("car", "van", "truck", "bus")


@dataclass(frozen=True)
class NetworkConfig:
    """The road network, generated with SUMO's tools from these numbers."""

    kind: Literal["intersection", "highway", "grid"] = "intersection"
    lanes: int = bounded(2, lo=1, hi=6)               # per direction
    arm_length_m: float = quantity("distance", 200.0, lo=50.0, hi=2000.0)
    speed_limit_mps: float = quantity("speed", 50 / 3.6, lo=1.0, hi=60.0)
    traffic_light: bool = True                        # signalised junction(s)
    grid_blocks: int = bounded(3, lo=1, hi=8)         # grid: blocks per side
    block_length_m: float = quantity("distance", 120.0, lo=30.0, hi=1000.0)
    buildings: bool = True
    building_setback_m: float = quantity("distance", 4.0, lo=0.0, hi=50.0)  # from road edge
    building_height_m: float = quantity("distance", 15.0, lo=2.0, hi=200.0)
    building_depth_m: float = quantity("distance", 40.0, lo=5.0, hi=500.0)


@dataclass(frozen=True)
class TrafficConfig:
    """SUMO flows: a vehicle mix and a rate per entry point."""

    vehicles_per_hour: float = bounded(600.0, lo=1.0, hi=10000.0)  # per entry arm
    mix: dict[str, float] = field(
        default_factory=lambda: {"car": 0.7, "van": 0.15, "truck": 0.1, "bus": 0.05})
    cav_share: float = bounded(0.5, lo=0.0, hi=1.0)   # CAV penetration rate
    warmup_s: float = quantity("duration", 30.0, lo=0.0, hi=3600.0)
    max_duration_s: float = quantity("duration", 120.0, lo=0.1, hi=36000.0)
    # How long a lane change takes (SUMO's --lanechange.duration): 0 is SUMO's default,
    # a jump of a lane width within one step; above 0 the car moves across continuously.
    lane_change_duration_s: float = quantity("duration", 0.0, lo=0.0, hi=10.0)

    def problem(self) -> tuple[str, str] | None:
        for name, share in self.mix.items():
            if name not in VEHICLE_CLASSES:
                return f"mix.{name}", f"unknown vehicle class (accepted: {', '.join(VEHICLE_CLASSES)})"
            if share < 0:
                return f"mix.{name}", f"{share:g} is below the allowed minimum >= 0"
        if sum(self.mix.values()) <= 0:
            return "mix", "the shares must add up to more than 0"
        return None


@dataclass(frozen=True)
class PoseNoiseConfig:
    """What each agent's reported pose (GNSS/INS) gets wrong, the ego's too: a Gaussian
    error per frame on x, y (``xy`` per axis) and yaw, and optionally a slowly varying
    bias of its own per vehicle (``bias_xy``, ``bias_yaw``: standard deviations; it
    wanders over about ``bias_period``). Messages carry the reported pose and the ego
    aligns with it; the simulated world, the sensors and the ground truth stay exact.
    The field's standard setting is 0.2 m / 0.2 deg (``cosim run --pose-noise standard``)."""

    xy_m: float = quantity("distance", 0.0, lo=0.0, hi=10.0)
    yaw_rad: float = quantity("angle", 0.0, lo=0.0, hi=math.radians(10.0))
    bias_xy_m: float = quantity("distance", 0.0, lo=0.0, hi=10.0)
    bias_yaw_rad: float = quantity("angle", 0.0, lo=0.0, hi=math.radians(10.0))
    bias_period_s: float = quantity("duration", 10.0, lo=0.1, hi=1e5)

    @property
    def enabled(self) -> bool:
        return any((self.xy_m, self.yaw_rad, self.bias_xy_m, self.bias_yaw_rad))


POSE_NOISE_PRESETS = {"none": (0.0, 0.0), "standard": (0.2, 0.2)}   # (m, deg)


def parse_pose_noise(text: str, *, what: str = "--pose-noise") -> tuple[float, float]:
    """``standard``, ``none``/``0`` or ``X/Y`` (X metres on x and y, Y degrees of yaw,
    per frame) -> (sigma_xy_m, sigma_yaw_deg); ConfigError naming ``what`` otherwise."""
    text = str(text).strip()
    if text in POSE_NOISE_PRESETS:
        return POSE_NOISE_PRESETS[text]
    if text == "0":
        return 0.0, 0.0
    xy, slash, yaw = text.partition("/")
    try:
        values = float(xy.removesuffix("m")), float(yaw.removesuffix("deg"))
    except ValueError:
        values = None
    if not slash or values is None or not all(math.isfinite(v) and v >= 0 for v in values):
        raise ConfigError(f"{what} {text!r}: expected standard, none, or X/Y (metres / "
                          f"degrees, e.g. 0.2/0.2)")
    return values


@dataclass(frozen=True)
class ModalityConfig:
    """Which sensor each agent carries (``cosim/scene/fleet.py``): the shares of the
    connected fleet with a roof LiDAR, with four cameras (the ``camera`` section) and with
    both, drawn per vehicle from the seed; the ego takes ``ego`` ("fleet": drawn as any
    other)."""

    lidar: float = bounded(1.0, lo=0.0, hi=1.0)
    camera: float = bounded(0.0, lo=0.0, hi=1.0)
    both: float = bounded(0.0, lo=0.0, hi=1.0)
    ego: Literal["lidar", "camera", "both", "fleet"] = "lidar"

    def problem(self) -> tuple[str, str] | None:
        if abs(self.lidar + self.camera + self.both - 1.0) > 1e-9:
            return "camera", (f"the shares must add up to 1 (lidar {self.lidar:g} + camera "
                              f"{self.camera:g} + both {self.both:g})")
        return None

    @property
    def default(self) -> bool:
        """Every agent on LiDAR alone, as before there were cameras."""
        return self.camera == 0.0 and self.both == 0.0 and self.ego == "lidar"

    @property
    def all_lidar(self) -> bool:
        """Every agent carries a LiDAR (some may carry cameras too)."""
        return self.camera == 0.0 and self.ego != "camera"


@dataclass(frozen=True)
class AgentsConfig:
    """Who cooperates: the ego and the CAVs within communication range."""

    ego: str = "auto"        # a SUMO vehicle id, or "auto": the first CAV to enter
    comm_range_m: float = quantity("distance", 70.0, lo=0.0, hi=1000.0, lo_open=True)
    max_agents: int = bounded(5, lo=1, hi=16)          # L: the ego fuses at most L-1 CAVs
    # Who transmits: every CAV within comm_range (nearest first, at most max_senders),
    # loading the medium whether or not the ego fuses it, or only the L-1 nearest.
    senders: Literal["in_range", "fused"] = "in_range"
    max_senders: int = bounded(15, lo=1, hi=15)
    # Which L-1 messages the ego fuses: those of the nearest senders whose message (some
    # of it) arrived, or of the nearest senders whatever arrived of theirs.
    fuse: Literal["nearest_received", "nearest"] = "nearest_received"
    area_radius_m: float = quantity("distance", 60.0, lo=1.0, hi=2000.0)  # "enters the area"
    # Classes that may carry the V2V unit; the detector is trained on a roof LiDAR at
    # car/van height, so buses and trucks are traffic only by default.
    cav_classes: tuple[str, ...] = ("car", "van")
    pose_noise: PoseNoiseConfig = PoseNoiseConfig()
    # When each CAV's LiDAR captures: with the ego's (aligned), or at a phase of its own
    # in the frame period (random_phase: drawn per vehicle), so its latest sweep is up to
    # a frame older than the ego's; ``age`` makes every CAV's capture older still. A CAV
    # senses, and its message describes, the scene at its own capture time (SUMO's
    # states interpolated between steps: cosim.scene.capture); the ground truth is the
    # ego's capture time.
    sync: Literal["aligned", "random_phase"] = "aligned"
    age_s: float = quantity("duration", 0.0, lo=0.0, hi=2.0)
    modality: ModalityConfig = ModalityConfig()

    @property
    def cav_slots(self) -> int:
        """CAVs that may be on the air in one frame: the transport's slots 1..cav_slots."""
        return self.max_senders if self.senders == "in_range" else self.max_agents - 1

    def problem(self) -> tuple[str, str] | None:
        for i, name in enumerate(self.cav_classes):
            if name not in VEHICLE_CLASSES:
                return f"cav_classes[{i}]", f"unknown vehicle class (accepted: {', '.join(VEHICLE_CLASSES)})"
        return None


@dataclass(frozen=True)
class LidarConfig:
    """A spinning roof LiDAR; defaults give 32 x 1800 = 57,600 rays."""

    beams: int = bounded(32, lo=1, hi=256)
    fov_up_rad: float = quantity("angle", math.radians(15.0), lo=-math.pi / 2, hi=math.pi / 2)
    fov_down_rad: float = quantity("angle", math.radians(-25.0), lo=-math.pi / 2, hi=math.pi / 2)
    azimuth_step_rad: float = quantity("angle", math.radians(0.2), lo=1e-4, hi=math.pi)
    range_m: float = quantity("distance", 120.0, lo=1.0, hi=500.0)
    mount_height_m: float = quantity("distance", 0.3, lo=0.0, hi=5.0)  # above the roof
    range_noise_m: float = quantity("distance", 0.02, lo=0.0, hi=1.0)  # std dev
    dropout: float = bounded(0.05, lo=0.0, hi=0.99)    # per-point loss probability

    def problem(self) -> tuple[str, str] | None:
        if self.fov_down_rad >= self.fov_up_rad:
            return "fov_down", "must lie below fov_up"
        return None

    @property
    def azimuth_steps(self) -> int:
        return int(round(2 * math.pi / self.azimuth_step_rad))

    @property
    def rays(self) -> int:
        return self.beams * self.azimuth_steps


@dataclass(frozen=True)
class CameraMount:
    """One camera on a vehicle: placed from its roof centre (x forward, y left, z up),
    turned by ``yaw`` counter-clockwise (0 looks forward) and pitched down by ``pitch_down``."""

    name: str
    yaw_rad: float = quantity("angle", 0.0, lo=-2 * math.pi, hi=2 * math.pi)
    x_m: float = quantity("distance", 0.0, lo=-20.0, hi=20.0)
    y_m: float = quantity("distance", 0.0, lo=-20.0, hi=20.0)
    z_m: float = quantity("distance", 0.1, lo=-5.0, hi=5.0)
    pitch_down_rad: float = quantity("angle", 0.0, lo=-math.pi / 2, hi=math.pi / 2)


# Four cameras a quarter turn apart, as OPV2V mounts them: together they see all around.
FOUR_CAMERAS = (CameraMount("front", 0.0), CameraMount("left", math.pi / 2),
                CameraMount("rear", math.pi), CameraMount("right", -math.pi / 2))


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole cameras on every agent (``cosim/scene/camera.py``), off unless enabled.

    256 x 128 pixels with a 90 degree horizontal field of view: four of them see all
    around in 131,072 rays, about twice a LiDAR sweep's 57,600, which a 2-core CPU renders
    within a frame's budget and a from-scratch image backbone can digest.
    """

    enabled: bool = False
    width: int = bounded(256, lo=8, hi=4096)
    height: int = bounded(128, lo=8, hi=4096)
    hfov_rad: float = quantity("angle", math.radians(90.0), lo=math.radians(10.0),
                               hi=math.radians(170.0))
    range_m: float = quantity("distance", 150.0, lo=1.0, hi=2000.0)
    noise_sigma: float = bounded(0.01, lo=0.0, hi=1.0)   # per channel, on colours in [0, 1]
    mounts: tuple[CameraMount, ...] = FOUR_CAMERAS

    def problem(self) -> tuple[str, str] | None:
        if not self.mounts:
            return "mounts", "at least one camera is needed"
        names = [m.name for m in self.mounts]
        if len(set(names)) != len(names):
            return "mounts", f"camera names repeat: {', '.join(names)}"
        return None


@dataclass(frozen=True)
class EvaluationConfig:
    """Ground truth and AP: a square around the ego, as the detector sees it."""

    range_m: float = quantity("distance", 51.2, lo=1.0, hi=500.0)   # half-width, x and y
    visible_only: bool = False     # keep only objects with >= min_points on some agent
    min_points: int = bounded(1, lo=1, hi=1000)
    # CAVs see the ego and report it; the ego drops boxes on its own footprint (BEV IoU
    # >= 0.1). false keeps them as OpenCOOD does, where each one is a false positive.
    drop_self: bool = True
    iou_thresholds: tuple[float, ...] = (0.3, 0.5, 0.7)

    def problem(self) -> tuple[str, str] | None:
        if not self.iou_thresholds or any(not 0 < t < 1 for t in self.iou_thresholds):
            return "iou_thresholds", "each threshold must lie strictly between 0 and 1"
        return None


# The eight 802.11p data rates of a 10 MHz channel, bit/s, BPSK 1/2 to 64-QAM 3/4 (IEEE
# 802.11 OFDM at half clock; ETSI EN 302 663). The one list: the channel takes its rate
# from a scenario validated against it.
DOT11P_RATES_BPS = (3e6, 4.5e6, 6e6, 9e6, 12e6, 18e6, 24e6, 27e6)


@dataclass(frozen=True)
class MediumConfig:
    """The one 802.11p channel every CAV shares to reach the ego."""

    rate_bps: float = quantity("rate", 6e6, lo=3e6, hi=27e6)   # Veins' default MCS
    # PLCP preamble (32 us) + SIGNAL symbol (8 us) of a 10 MHz channel, before the data
    frame_overhead_s: float = quantity("duration", 40e-6, lo=0.0, hi=1e-2)
    # edca: 802.11p broadcast contention (AIFS, backoff, collisions); scheduled: an
    # ideal collision-free schedule with no access delay, for measuring models alone
    access: Literal["edca", "scheduled"] = "edca"
    access_category: Literal["AC_VO", "AC_VI", "AC_BE", "AC_BK"] = "AC_BE"   # edca
    scheduling: Literal["interleave", "sequential"] = "interleave"  # scheduled: turns by
    order: Literal["round_robin", "sender_id"] = "round_robin"      # fragment or message

    def problem(self) -> tuple[str, str] | None:
        if not any(math.isclose(self.rate_bps, r) for r in DOT11P_RATES_BPS):
            accepted = ", ".join(f"{r / 1e6:g}Mbps" for r in DOT11P_RATES_BPS)
            return "rate", f"{self.rate_bps / 1e6:g}Mbps is not an 802.11p rate ({accepted})"
        return None


@dataclass(frozen=True)
class StackConfig:
    """The headers every fragment carries on the air above its payload, by layer. The
    defaults are ITS-G5's (ETSI EN 302 636-5/-4, TS 103 097, IEEE 802.11): 169 B, so a
    1,398 B fragment costs 1,567 B of air."""

    btp_bits: float = quantity("size", 4 * 8.0, lo=0.0, hi=8000.0)              # BTP-B
    geonetworking_bits: float = quantity("size", 36 * 8.0, lo=0.0, hi=8000.0)   # single hop
    # signed with a digest; a frame that carries the signer's certificate needs ~140 B
    security_bits: float = quantity("size", 93 * 8.0, lo=0.0, hi=8000.0)
    llc_bits: float = quantity("size", 8 * 8.0, lo=0.0, hi=8000.0)              # LLC/SNAP
    mac_bits: float = quantity("size", 28 * 8.0, lo=0.0, hi=8000.0)             # header, FCS

    @property
    def total_bits(self) -> float:
        return (self.btp_bits + self.geonetworking_bits + self.security_bits + self.llc_bits
                + self.mac_bits)


@dataclass(frozen=True)
class BackgroundConfig:
    """Other V2X traffic on the channel: every connected vehicle (or every vehicle)
    within ``range`` of the ego sends a beacon (a CAM) of uniform random size at
    ``rate``, each at its own phase in the frame."""

    enabled: bool = False
    range_m: float = quantity("distance", 300.0, lo=1.0, hi=5000.0)   # carrier sense
    senders: Literal["connected", "all"] = "connected"
    size_min_bits: float = quantity("size", 300 * 8.0, lo=8.0, hi=1398 * 8.0)
    size_max_bits: float = quantity("size", 800 * 8.0, lo=8.0, hi=1398 * 8.0)
    rate_hz: float = quantity("frequency", 10.0, lo=0.1, hi=100.0)

    def problem(self) -> tuple[str, str] | None:
        if self.size_max_bits < self.size_min_bits:
            return "size_max", "must be at least size_min"
        return None


@dataclass(frozen=True)
class DccConfig:
    """ETSI TS 102 687 v1.2.1 adaptive DCC (LIMERIC), Table 3's values."""

    alpha: float = bounded(0.016, lo=0.0, hi=1.0)
    beta: float = bounded(0.0012, lo=0.0, hi=1.0)
    delta_max: float = bounded(0.03, lo=0.0, hi=1.0, lo_open=True)   # the duty cycle's cap
    delta_min: float = bounded(0.0006, lo=0.0, hi=1.0)
    g_plus_max: float = bounded(0.0005, lo=0.0, hi=1.0)
    g_minus_max: float = bounded(-0.00025, lo=-1.0, hi=0.0)
    cbr_target: float = bounded(0.68, lo=0.0, hi=1.0)
    update_period_s: float = quantity("duration", 0.2, lo=0.0, hi=10.0, lo_open=True)

    def problem(self) -> tuple[str, str] | None:
        if self.delta_min > self.delta_max:
            return "delta_min", "must not exceed delta_max"
        return None


@dataclass(frozen=True)
class SizingConfig:
    """How each CAV sizes its message: the budget (fixed), its share of the air before
    the deadline (fair_share), or ETSI's DCC duty cycle (dcc); cosim.link.sizing."""

    # fair_share by default: chosen on held-out seeds (README, "Sizing")
    policy: Literal["fixed", "fair_share", "dcc"] = "fair_share"
    # fair_share: the share of the air before the deadline the senders may fill (the
    # rest goes to contention, collisions and what the sender cannot foresee)
    utilisation: float = bounded(0.8, lo=0.05, hi=1.0)
    dcc: DccConfig = DccConfig()


@dataclass(frozen=True)
class QueueConfig:
    """What a sender does with the fragments still queued when its next message comes
    (cosim.link.backlog): flush them, or carry them ahead of it, at most ``limit``."""

    policy: Literal["drop_stale", "carry"] = "drop_stale"
    limit: int = bounded(256, lo=1, hi=1_000_000)     # carry: fragments per sender


@dataclass(frozen=True)
class LossConfig:
    """Per-fragment loss: none, Bernoulli, Gilbert-Elliott bursts, or the physical link."""

    model: Literal["none", "bernoulli", "gilbert_elliott", "physical"] = "physical"
    probability: float = bounded(0.0, lo=0.0, hi=1.0)   # Bernoulli p; Gilbert-Elliott mean loss
    burst_length: float = bounded(4.0, lo=1.0, hi=1e6)  # Gilbert-Elliott mean, in fragments
    p_good_bad: float | None = bounded(None, lo=0.0, hi=1.0)  # explicit Gilbert-Elliott p, r
    p_bad_good: float | None = bounded(None, lo=0.0, hi=1.0)  # (override probability/burst)

    def problem(self) -> tuple[str, str] | None:
        if (self.p_good_bad is None) != (self.p_bad_good is None):
            return "p_good_bad", "give both p_good_bad and p_bad_good, or neither"
        if self.p_bad_good is not None and self.p_bad_good == 0:
            return "p_bad_good", "must be above 0, or a burst never ends"
        if self.model == "gilbert_elliott" and self.p_good_bad is None:
            if self.probability >= 1:
                return "probability", "must be below 1 for Gilbert-Elliott"
            if self.probability * (1 / self.burst_length) / (1 - self.probability) > 1:
                return "burst_length", (f"a mean loss of {self.probability:g} needs bursts of "
                                        f"at least {self.probability / (1 - self.probability):g}")
        return None


@dataclass(frozen=True)
class PhysicalConfig:
    """The link budget of the physical loss model (3GPP TR 37.885 + NIST 802.11p PER)."""

    # TR 37.885's urban or highway path loss; auto: highway on a highway network
    environment: Literal["auto", "urban", "highway"] = "auto"
    carrier_frequency_hz: float = quantity("frequency", 5.9e9, lo=1e9, hi=1e11)  # ITS band
    tx_power_dbm: float = quantity("power", 23.0, lo=-30.0, hi=50.0)
    noise_floor_dbm: float = quantity("power", -95.0, lo=-130.0, hi=-50.0)  # 10 MHz, NF 9 dB
    shadowing: bool = True
    geometry: bool = True   # LOS/NLOSv/NLOS from buildings and vehicles, else LOS probability


@dataclass(frozen=True)
class LatencyConfig:
    """Delay on top of airtime and queueing: fixed + Gamma(2)-shaped jitter (Eclipse MOSAIC)."""

    fixed_s: float = quantity("duration", 0.010, lo=0.0, hi=10.0)
    jitter_mean_s: float = quantity("duration", 0.005, lo=0.0, hi=10.0)
    # where the jitter is spent: in the sender's stack before the medium (messages reach
    # the MAC at times of their own), or after the air (all at capture)
    jitter_side: Literal["sender", "receiver"] = "sender"


@dataclass(frozen=True)
class CodecConfig:
    """How a message is sized and cut into packets."""

    # Allowed precisions, preferred first: the sender takes the first that carries all
    # its queries within the budget, else the one that carries the most.
    precisions: tuple[Literal["fp32", "fp16", "int8"], ...] = ("fp32", "fp16", "int8")
    layout: Literal["per_fragment", "whole_message"] = "per_fragment"
    mtu_bytes: int = bounded(1398, lo=256, hi=65535)   # GeoNetworking payload limit
    # Each CoCMT query travels with the box its sender refined (+16 B); false sends the
    # paper's message, the centre alone, and the ego reads size and yaw from the query.
    query_boxes: bool = True
    # What a CoCMT message carries beside its queries, as boxes (32 B each) the ego fuses
    # as late fusion fuses boxes: nothing; the sender's detections that none of its
    # queries covers (a budget too small for their features still reports them); or
    # every detection, so a query part lost on the air leaves its boxes (the ego keeps
    # a box only where none of that sender's arrived queries covers it).
    box_tail: Literal["none", "uncovered", "all"] = "none"
    # Erasure coding of messages that travel whole (cocmt_whole, and any with layout
    # whole_message): parity chunks per data chunk, rounded up. 0 sends none (one lost
    # chunk loses the message); with 1 a message survives the loss of half its chunks,
    # in twice the air. The budget counts the parity: it buys robustness with queries.
    # 0.5 was chosen on the validation seeds (README, "Whole messages").
    parity: float = bounded(0.5, lo=0.0, hi=4.0)

    @property
    def query_kind(self) -> str:
        return "query" if self.query_boxes else "query_centre"

    def problem(self) -> tuple[str, str] | None:
        # Whether the MTU carries one query is the wire's to say (cosim.wire.check_codec,
        # called by `cosim validate` and when a run builds its methods): this layer
        # knows no byte layout.
        if not self.precisions:
            return "precisions", "name at least one of fp32, fp16, int8"
        if len(set(self.precisions)) != len(self.precisions):
            return "precisions", "each precision at most once"
        return None


@dataclass(frozen=True)
class ChannelConfig:
    """The V2V channel between the CAVs and the ego, and the wire format on it."""

    medium: MediumConfig = MediumConfig()
    stack: StackConfig = StackConfig()
    background: BackgroundConfig = BackgroundConfig()
    sizing: SizingConfig = SizingConfig()
    queue: QueueConfig = QueueConfig()
    loss: LossConfig = LossConfig()
    physical: PhysicalConfig = PhysicalConfig()
    latency: LatencyConfig = LatencyConfig()
    codec: CodecConfig = CodecConfig()
    deadline_s: float = quantity("duration", 0.1, lo=0.0, hi=10.0, lo_open=True)  # after capture


@dataclass(frozen=True)
class ModelSettings:
    """The scenario's ``model:`` section: which CoCMT checkpoint every agent runs, and the
    inference-time switches (the model's sizes are ``cocmt.config.ModelConfig``, in the
    checkpoint).

    ``checkpoint`` is relative to the scenario file. The mask switches, ``proximity``
    (tau) and ``score_threshold`` (theta) rebuild the fusion with the same weights, so
    ablations need no retraining; ``detection_threshold`` is the post-processing score cut
    and ``merge_iou`` how the fused boxes' NMS treats duplicates (``cocmt.boxes.merge_bev``);
    ``sent_score_weight`` how much of each fused score is its sender's own.
    """

    checkpoint: str = "../checkpoints/cocmt-cpu.pt"
    # The fusion cocmt_compensated runs (a fusion-only checkpoint fine-tuned on
    # ``checkpoint``'s detector with stale messages and pose error; read only when named).
    compensated_checkpoint: str = "../checkpoints/cocmt-cpu-compensated.pt"
    # The feature-map baselines' detection layers and compressors (a maps checkpoint on
    # ``checkpoint``'s detector; read only when a map method is named).
    maps_checkpoint: str = "../checkpoints/cocmt-cpu-maps.pt"
    # The camera agents' detector, CMT-C (a camera checkpoint beside ``checkpoint``'s
    # detector and fusion; read only when agents.modality puts cameras on some agent and
    # ``checkpoint`` holds no camera detector of its own).
    camera_checkpoint: str = "../checkpoints/cocmt-cpu-camera.pt"
    # What scores camera agents' queries ("checkpoint": the camera part's choice; the
    # shipped part's is "decoder", the better one in mixed fleets; "centre" scores
    # all-camera fleets higher: checkpoints/README.md has both).
    camera_score: Literal["checkpoint", "decoder", "centre"] = "checkpoint"
    k_max: int = bounded(64, lo=0, hi=1024)          # at most this many queries per message
    use_validity_mask: bool = True
    use_proximity_mask: bool = True
    use_score_mask: bool = True
    proximity_m: float | None = quantity("distance", None, lo=0.0, hi=1e4)  # None: the checkpoint's
    score_threshold: float | None = bounded(None, lo=0.0, hi=1.0)           # None: the checkpoint's
    detection_threshold: float | None = bounded(None, lo=0.0, hi=1.0)       # None: the checkpoint's
    # The fused boxes' NMS merges duplicates above this IoU; 1 is plain NMS, the
    # reference's. 0.5 was chosen on the validation seeds (checkpoints/README.md).
    merge_iou: float = bounded(0.5, lo=0.15, hi=1.0)
    # Each fused score is blended with the score its sender sent, fused ** (1 - w) x
    # sent ** w (cocmt.fusion.blend_sent_scores); 0 is the reference's, the co-heads'
    # scores alone. 0.1 was chosen on the validation seeds (checkpoints/README.md).
    sent_score_weight: float = bounded(0.1, lo=0.0, hi=1.0)
    # Where stage 1 and the fusion run: "cuda" is torch's current CUDA device (choose one
    # with CUDA_VISIBLE_DEVICES). Everything else (SUMO, LiDAR, codec, channel) stays on
    # the CPU; results on a GPU match the CPU's to float rounding, not to the byte.
    device: Literal["cpu", "cuda"] = "cpu"


# late_merged: late fusion whose ego merges duplicates as CoCMT's NMS does (a stronger
# baseline than the paper's); late_compensated: late fusion whose ego moves stale boxes to
# its capture time; cocmt_compensated: CoCMT fused by the fusion fine-tuned for stale
# messages and pose error; cpm: late fusion whose message is an ETSI CPM; these run only
# when named.
METHODS = ("no_fusion", "late", "late_merged", "late_compensated", "cpm", "cocmt",
           "cocmt_compensated", "cocmt_whole")
DEFAULT_METHODS = ("no_fusion", "late", "cocmt", "cocmt_whole")
# The feature-map baselines (cosim.sim.methods): attfuse sends the whole BEV map,
# where2comm its sender's likeliest cells within the budget; _xR compresses each cell
# R times (a learned compressor of model.maps_checkpoint), _fp16 / _int8 set the
# precision (fp32 otherwise): attfuse, attfuse_fp16, attfuse_x16, where2comm_x4_int8, ...
MAP_METHOD = re.compile(r"(attfuse|where2comm)(?:_x([1-9][0-9]*))?(?:_(fp16|int8))?")


def map_method(name: str) -> tuple[str, int | None, str] | None:
    """(kind, compression ratio or None, precision) of a feature-map method's name, or None."""
    match = MAP_METHOD.fullmatch(name)
    if match is None:
        return None
    kind, ratio, precision = match.groups()
    return kind, None if ratio is None else int(ratio), precision or "fp32"


def is_method(name: str) -> bool:
    return name in METHODS or map_method(name) is not None


@dataclass(frozen=True)
class RunConfig:
    """Defaults of ``cosim run`` (each has a command-line flag)."""

    budget_bits: float = quantity("budget", 0.5e6, lo=0.0, hi=1e10)  # per CAV message, per frame
    frames: int = bounded(100, lo=1, hi=10**6)
    methods: tuple[str, ...] = DEFAULT_METHODS
    # Fractions of the budget evaluated on the same frames, perception and channel
    # streams, so one run draws AP against bandwidth; [1] (--no-ladder) is the budget alone.
    ladder: tuple[float, ...] = (1 / 16, 1 / 8, 1 / 4, 1 / 2, 1.0)

    def ladder_bits(self, budget_bits: float) -> tuple[float, ...]:
        """The budgets a run evaluates, ascending; the last is ``budget_bits`` itself."""
        return tuple(sorted({budget_bits * f for f in self.ladder if f < 1} | {budget_bits}))

    def problem(self) -> tuple[str, str] | None:
        for i, f in enumerate(self.ladder):
            if isinstance(f, bool) or not isinstance(f, (int, float)) or not 0 < f <= 1:
                return f"ladder[{i}]", "a fraction of the budget in (0, 1]"
        if 1 not in self.ladder:
            return "ladder", "must hold 1, the budget itself"
        for i, name in enumerate(self.methods):
            if not isinstance(name, str) or not is_method(name):
                return f"methods[{i}]", (f"{name!r} is not a method (accepted: {', '.join(METHODS)}, "
                                         "and attfuse / where2comm[_xR][_fp16|_int8])")
        if not self.methods:
            return "methods", "name at least one method"
        return None


@dataclass(frozen=True)
class TransportConfig:
    """Where the V2V bytes travel: Zenoh sessions on loopback unless endpoints are named.

    With ``connect`` empty the run hosts the hub itself (a Zenoh router in ``client``
    mode, a listening peer in ``peer`` mode) on ``listen``, or on a fresh unix socket
    under /tmp when ``listen`` is empty too; agents connect to it. With ``connect`` set,
    the ego and every agent join an existing router there instead.
    """

    mode: Literal["client", "peer"] = "client"   # how agents (and the ego, via connect) join
    listen: tuple[str, ...] = ()      # the hub's endpoints, e.g. tcp/127.0.0.1:7447
    connect: tuple[str, ...] = ()     # an existing router's endpoints; excludes listen
    key_prefix: str = "cosim"         # keys: <key_prefix>/<run_id>/v2v/<agent>
    run_id: str = ""                  # empty: unique per run, so runs sharing a router never mix
    # How long the ego waits for a frame's end-of-frame markers before it reports the
    # missing senders and moves on; in a healthy run frames close long before.
    sender_timeout_s: float = quantity("duration", 5.0, lo=0.0, hi=3600.0, lo_open=True)
    # Bounded retries of a client whose router is not listening yet (Zenoh fails at once).
    connect_timeout_s: float = quantity("duration", 3.0, lo=0.0, hi=600.0, lo_open=True)

    # Zenoh locator protocols; the ones with a host:port address are checked for a port.
    _NET_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
    _PATH_PROTOCOLS = ("unixsock-stream", "unixpipe", "vsock", "serial")
    _CHUNK_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.-")

    def problem(self) -> tuple[str, str] | None:
        if self.listen and self.connect:
            return "connect", ("give listen (the run hosts the hub) or connect (an existing "
                               "router), not both")
        for name in ("listen", "connect"):
            for i, endpoint in enumerate(getattr(self, name)):
                message = self.endpoint_problem(endpoint)
                if message:
                    return f"{name}[{i}]", message
        if not all(self._is_chunk(c) for c in self.key_prefix.split("/")):
            return "key_prefix", (f"{self.key_prefix!r} is not a key prefix: chunks of letters, "
                                  "digits, '_', '-', '.' separated by '/'")
        if self.run_id and not self._is_chunk(self.run_id):
            return "run_id", f"{self.run_id!r} must be letters, digits, '_', '-', '.' only"
        return None

    @classmethod
    def _is_chunk(cls, text: str) -> bool:
        return bool(text) and set(text) <= cls._CHUNK_CHARS

    @classmethod
    def endpoint_problem(cls, endpoint: str) -> str | None:
        """What is wrong with a Zenoh endpoint string, or None when it is well formed."""
        proto, sep, address = endpoint.partition("/")
        address = address.split("?", 1)[0].split("#", 1)[0]   # drop metadata / config parts
        if not sep or proto not in cls._NET_PROTOCOLS + cls._PATH_PROTOCOLS:
            return (f"{endpoint!r} is not a Zenoh endpoint (accepted forms: tcp/HOST:PORT, "
                    f"unixsock-stream//ABS/PATH.sock; protocols: "
                    f"{', '.join(cls._NET_PROTOCOLS + cls._PATH_PROTOCOLS)})")
        if proto in cls._NET_PROTOCOLS:
            host, colon, port = address.rpartition(":")
            if not colon or not host or not port.isdigit() or not 0 < int(port) < 65536:
                return f"{endpoint!r} needs HOST:PORT with a port from 1 to 65535"
        elif proto == "unixsock-stream" and not address.startswith("/"):
            return f"{endpoint!r} needs an absolute socket path (unixsock-stream//tmp/x.sock)"
        elif not address:
            return f"{endpoint!r} has no address"
        return None


DEFAULT_FRAME_RATE_HZ = 10.0


@dataclass(frozen=True)
class Scenario:
    name: str
    seed: int = bounded(0, lo=0, hi=2**31 - 1)
    # Declared before ``run``: the loader reads it first to turn a rate budget into bits.
    frame_rate_hz: float = quantity("frequency", DEFAULT_FRAME_RATE_HZ, lo=1.0, hi=100.0)
    network: NetworkConfig = NetworkConfig()
    traffic: TrafficConfig = TrafficConfig()
    agents: AgentsConfig = AgentsConfig()
    lidar: LidarConfig = LidarConfig()
    camera: CameraConfig = CameraConfig()
    evaluation: EvaluationConfig = EvaluationConfig()
    channel: ChannelConfig = ChannelConfig()
    model: ModelSettings = ModelSettings()
    run: RunConfig = RunConfig()
    transport: TransportConfig = TransportConfig()
    source: str = field(default="<memory>", compare=False)  # the file it came from

    @property
    def dt_s(self) -> float:
        return 1.0 / self.frame_rate_hz

    @property
    def channel_environment(self) -> Literal["urban", "highway"]:
        """The path-loss environment the channel uses: as stated, else by the network."""
        stated = self.channel.physical.environment
        if stated != "auto":
            return stated
        return "highway" if self.network.kind == "highway" else "urban"

    @property
    def content_hash(self) -> str:
        """Hash of everything that shapes the scene (not where it was read from)."""
        return hashlib.sha256(repr(to_dict(self)).encode()).hexdigest()[:16]


# ---------------------------------------------------------------- loading


def load_scenario(path: str | Path, overrides: dict[str, Any] | None = None) -> Scenario:
    """Read and validate a scenario file; ``overrides`` maps dotted paths to YAML values."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read: {exc.strerror}", source=source) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" at line {mark.line + 1}" if mark else ""
        raise ConfigError(f"not valid YAML{line}", source=source) from None
    if not isinstance(data, dict):
        raise ConfigError("expected a mapping at the top level", source=source)
    for dotted, value in (overrides or {}).items():
        _set_dotted(data, dotted, value, source)
    scenario = build(Scenario, data, source=source, path="")
    return dataclasses.replace(scenario, source=source)


def parse_override(text: str) -> tuple[str, Any]:
    """``key.path=value`` from the command line; the value is read as YAML."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} is not key.path=value")
    key, _, raw = text.partition("=")
    return key.strip(), yaml.safe_load(raw)


def _set_dotted(data: dict, dotted: str, value: Any, source: str) -> None:
    node = data
    parts = dotted.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError("cannot override inside a non-mapping", source=source, path=dotted)
    node[parts[-1]] = value


def build(cls: type, data: Any, *, source: str, path: str,
          frame_rate_hz: float = DEFAULT_FRAME_RATE_HZ) -> Any:
    """Validate ``data`` against dataclass ``cls``, recursively.

    ``frame_rate_hz`` turns a budget given as a rate into bits per message; a section
    with a ``frame_rate_hz`` field (the scenario) hands its own value to its subsections.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"expected a mapping, got {type(data).__name__}", source=source,
                          path=path or None)
    hints = get_type_hints(cls)
    fields = {yaml_key(f): f for f in dataclasses.fields(cls) if f.name != "source"}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = _join(path, str(unknown[0]))
        raise ConfigError(f"unknown key (accepted: {', '.join(fields)})", source=source,
                          path=where)
    kwargs = {}
    for key, f in fields.items():
        where = _join(path, key)
        if key not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError("required key is missing", source=source, path=where)
            continue
        kwargs[f.name] = _value(f, hints[f.name], data[key], source, where,
                                kwargs.get("frame_rate_hz", frame_rate_hz))
    obj = cls(**kwargs)
    problem = obj.problem() if hasattr(obj, "problem") else None
    if problem:
        key, message = problem
        raise ConfigError(message, source=source, path=_join(path, key))
    return obj


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _value(f: dataclasses.Field, hint: Any, raw: Any, source: str, where: str,
           frame_rate_hz: float) -> Any:
    kind = f.metadata.get("unit")
    if kind:
        if raw is None and _optional(hint):
            return None
        try:
            value = (units.budget_bits(raw, frame_rate_hz) if kind == "budget"
                     else units.parse(raw, kind))
        except UnitError as exc:
            raise ConfigError(str(exc), source=source, path=where) from None
    else:
        value = _typed(hint, raw, source, where, frame_rate_hz)
    _check_range(f, value, source, where)
    return value


def _optional(hint: Any) -> bool:
    return get_origin(hint) in (Union, types.UnionType) and type(None) in get_args(hint)


def _typed(hint: Any, raw: Any, source: str, where: str,
           frame_rate_hz: float = DEFAULT_FRAME_RATE_HZ) -> Any:
    origin, args = get_origin(hint), get_args(hint)
    if dataclasses.is_dataclass(hint):
        return build(hint, raw, source=source, path=where, frame_rate_hz=frame_rate_hz)
    if origin in (Union, types.UnionType):
        if raw is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _typed(inner[0], raw, source, where, frame_rate_hz)
    if origin is Literal:
        if raw not in args:
            raise ConfigError(f"{raw!r} is not one of {', '.join(map(repr, args))}",
                              source=source, path=where)
        return raw
    if origin is tuple:
        if not isinstance(raw, list):
            raise ConfigError(f"expected a list, got {type(raw).__name__}", source=source,
                              path=where)
        item = args[0]
        return tuple(_typed(item, v, source, f"{where}[{i}]") for i, v in enumerate(raw))
    if origin is dict:
        if not isinstance(raw, dict):
            raise ConfigError(f"expected a mapping, got {type(raw).__name__}", source=source,
                              path=where)
        return {str(k): _typed(args[1], v, source, _join(where, str(k))) for k, v in raw.items()}
    if hint is bool:
        if not isinstance(raw, bool):
            raise ConfigError(f"expected true or false, got {raw!r}", source=source, path=where)
        return raw
    if hint is int:
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise ConfigError(f"expected an integer, got {raw!r}", source=source, path=where)
        return raw
    if hint is float:
        if isinstance(raw, bool) or not isinstance(raw, (int, float)) or not math.isfinite(raw):
            raise ConfigError(f"expected a number, got {raw!r}", source=source, path=where)
        return float(raw)
    if hint is str:
        if not isinstance(raw, str):
            raise ConfigError(f"expected a string, got {raw!r}", source=source, path=where)
        return raw
    raise TypeError(f"unsupported config type {hint!r} at {where}")


def _check_range(f: dataclasses.Field, value: Any, source: str, where: str) -> None:
    if value is None or not isinstance(value, (int, float)) or isinstance(value, bool):
        return
    lo, hi = f.metadata.get("lo"), f.metadata.get("hi")
    lo_open = f.metadata.get("lo_open", False)
    if lo is not None and (value < lo or (lo_open and value == lo)):
        raise ConfigError(f"{value:g} is below the allowed minimum {'>' if lo_open else '>='} "
                          f"{lo:g}", source=source, path=where)
    if hi is not None and value > hi:
        raise ConfigError(f"{value:g} is above the allowed maximum {hi:g}", source=source,
                          path=where)


def to_dict(obj: Any) -> Any:
    """A dataclass tree as plain data (SI values, field names with unit suffixes)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if f.compare}
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    if isinstance(obj, (tuple, list)):
        return [to_dict(v) for v in obj]
    return obj

