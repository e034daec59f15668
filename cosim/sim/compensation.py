"""Moving what a stale message describes to the ego's fusion time (constant velocity).

The ego keeps, per sending station, the boxes of the last message of it that arrived,
in the world frame (through the pose that message reported) with that message's
capture time. A box of the next message takes the velocity of the box of the last one
it continues, matched greedily by centre distance within what ``MAX_SPEED_MPS`` allows
over the time between their captures; it moves by that velocity times its message's
age at the fusion time (the ego's capture minus the sender's). A box that continues
none (a new object, or no earlier message) stays where it was sent. Nothing is added
to the message: the velocities are the sender's own consecutive detections as the ego
received them, so a lost message leaves the next one's boxes unmoved.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MAX_SPEED_MPS = 30.0     # 108 km/h: the gate for continuing a box
MIN_GATE_M = 1.0         # and at least this, for pose error and detector jitter


@dataclass
class Tracks:
    """The last arrived boxes of each station, world frame: station -> (time, (n, 7))."""

    last: dict[str, tuple[float, np.ndarray]] = field(default_factory=dict)

    def velocities(self, station: str, time_s: float, boxes_world: np.ndarray) -> np.ndarray:
        """(n, 2) world-frame velocities of a message's boxes (0 where none continues),
        from the station's last message; then this message becomes its last."""
        out = np.zeros((len(boxes_world), 2))
        earlier = self.last.get(station)
        self.last[station] = (time_s, boxes_world.copy())
        if earlier is None or not len(boxes_world) or not len(earlier[1]):
            return out
        dt = time_s - earlier[0]
        if dt <= 0:
            return out
        gate = max(MIN_GATE_M, MAX_SPEED_MPS * dt)
        d = np.linalg.norm(boxes_world[:, None, :2] - earlier[1][None, :, :2], axis=2)
        pairs = np.argwhere(d <= gate)
        pairs = pairs[np.argsort(d[pairs[:, 0], pairs[:, 1]], kind="stable")]
        used_now, used_then = set(), set()
        for i, j in pairs:           # nearest pairs first, each box at most once
            if i in used_now or j in used_then:
                continue
            used_now.add(i)
            used_then.add(j)
            out[i] = (boxes_world[i, :2] - earlier[1][j, :2]) / dt
        return out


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
