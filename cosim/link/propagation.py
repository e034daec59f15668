"""Radio propagation between two antennas: 3GPP TR 37.885 path loss, vehicle blockage,
shadowing, and the link's condition (LOS / NLOSv / NLOS) from the scene's geometry.

All pure functions of distance, geometry and the run seed: the channel
(:mod:`cosim.link.channel`) turns them into each link's received power.
"""

from __future__ import annotations

import functools
import math

from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

# TR 37.885 shadowing standard deviations, dB; blocker height when no geometry is given.
SHADOW_SIGMA_DB = {"LOS": 3.0, "NLOSv": 3.0, "NLOS": 4.0}
SHADOW_DECORRELATION_M = {"LOS": 10.0, "NLOSv": 10.0, "NLOS": 13.0}
SHADOW_TERMS = 64                 # sinusoids per shadowing field
CAR_HEIGHT_M = 1.6

Condition = Literal["LOS", "NLOSv", "NLOS"]
Environment = Literal["urban", "highway"]


@dataclass(frozen=True, eq=False)
class Scene:
    """What can stand on the line of sight: (B, 7) buildings, (V, 7) vehicles, world frame."""

    building_boxes: np.ndarray
    vehicle_boxes: np.ndarray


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
