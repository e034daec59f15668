"""Moving what a stale message describes to the ego's fusion time (constant velocity).

The ego keeps a track per box of each sending station's last arrived message, in the
world frame (through the pose that message reported): a position, a velocity and the
capture time. A box of the next message continues the track whose predicted position
(position + velocity x the time between the captures) lies nearest, matched greedily
within what ``MAX_SPEED_MPS`` allows over that time. An alpha-beta filter then updates
the track: position += alpha x residual, velocity += beta x residual / dt; a track's
second box sets its velocity from the two positions. alpha = beta = 1 is the plain
difference of the last two positions; smaller gains average over more messages, which
matters when the reported poses carry error. The box moves by its track's velocity
times its message's age at the fusion time (the ego's capture minus the sender's). A
box that continues no track (a new object, or no earlier message) stays where it was
sent. Nothing is added to the message: the velocities come from the sender's own
consecutive detections as the ego received them, so a lost message leaves the next
one's boxes to start new tracks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MAX_SPEED_MPS = 30.0     # 108 km/h: the gate for continuing a box
MIN_GATE_M = 1.0         # and at least this, for pose error and detector jitter
# The filter's gains for late_compensated (README, "Time and pose": chosen on
# validation seed 100)
ALPHA, BETA = 0.5, 0.2


@dataclass
class _Station:
    time_s: float
    position: np.ndarray     # (n, 2) world frame, filtered
    velocity: np.ndarray     # (n, 2)
    hits: np.ndarray         # (n,) boxes the track has seen


@dataclass
class Tracks:
    """Tracks of each station's boxes; ``alpha``, ``beta``: the filter's gains (None:
    the module's ``ALPHA`` and ``BETA`` when the tracks are made, which
    benchmarks/bench_compensation.py varies)."""

    alpha: float | None = None
    beta: float | None = None
    stations: dict[str, _Station] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.alpha = ALPHA if self.alpha is None else self.alpha
        self.beta = BETA if self.beta is None else self.beta

    def velocities(self, station: str, time_s: float, boxes_world: np.ndarray) -> np.ndarray:
        """(n, 2) world-frame velocities of a message's boxes (0 where no track with two
        boxes continues), from the station's tracks; then the tracks follow this message."""
        centres = np.asarray(boxes_world, float)[:, :2]
        n = len(centres)
        position, velocity, hits = centres.copy(), np.zeros((n, 2)), np.ones(n, int)
        earlier = self.stations.get(station)
        dt = time_s - earlier.time_s if earlier is not None else 0.0
        if earlier is not None and dt > 0 and n and len(earlier.position):
            predicted = earlier.position + earlier.velocity * dt
            gate = max(MIN_GATE_M, MAX_SPEED_MPS * dt)
            d = np.linalg.norm(centres[:, None] - predicted[None], axis=2)
            pairs = np.argwhere(d <= gate)
            pairs = pairs[np.argsort(d[pairs[:, 0], pairs[:, 1]], kind="stable")]
            now_used, then_used = np.zeros(n, bool), np.zeros(len(predicted), bool)
            for i, j in pairs:       # nearest pairs first, each box and track at most once
                if now_used[i] or then_used[j]:
                    continue
                now_used[i] = then_used[j] = True
                if earlier.hits[j] == 1:             # a track's second box: two positions
                    velocity[i] = (centres[i] - earlier.position[j]) / dt
                else:
                    residual = centres[i] - predicted[j]
                    position[i] = predicted[j] + self.alpha * residual
                    velocity[i] = earlier.velocity[j] + self.beta * residual / dt
                hits[i] = earlier.hits[j] + 1
        if earlier is None or dt > 0:
            self.stations[station] = _Station(time_s, position, velocity, hits)
        return velocity


def compensated(boxes: np.ndarray, pose: np.ndarray, velocities: np.ndarray,
                age_s: float) -> np.ndarray:
    """``boxes`` (n, 7) in the frame of ``pose`` (sender -> world), each moved by its
    world-frame velocity (n, 2) over ``age_s``, back in that frame."""
    if not len(boxes) or age_s <= 0:
        return boxes
    shift = np.zeros((len(boxes), 3))
    shift[:, :2] = velocities * age_s
    local = shift @ pose[:3, :3]                 # world displacement in the sender's axes
    out = boxes.copy()
    out[:, :3] += local
    return out
