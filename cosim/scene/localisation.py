"""Where each agent believes it is: its true pose plus the error of its GNSS/INS.

The error is drawn per frame and vehicle from the run's seed (a Gaussian on x, y and
yaw), plus, where the scenario asks for one, a bias that wanders slowly: a sum of
``BIAS_TERMS`` cosines with frequencies and phases of the vehicle's own, scaled so that
its standard deviation is the configured one. The bias is a function of (seed,
vehicle, time) alone, so an agent process that sees only some frames reports the pose
the ego's process would. Applied in the world frame: the reported position moves by
(dx, dy), the heading turns by dyaw about the vehicle's vertical axis.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cosim.core.config import PoseNoiseConfig
from cosim.core.seeding import stream
from cosim.scene.perception import FramePerception

BIAS_TERMS = 4


def pose_error(cfg: PoseNoiseConfig, seed: int, frame: int, time_s: float,
               vehicle_id: str) -> np.ndarray:
    """(3,) dx, dy (metres) and dyaw (radians) of a vehicle's reported pose."""
    white = stream(seed, "pose", frame, vehicle_id).standard_normal(3)
    error = white * np.array([cfg.xy_m, cfg.xy_m, cfg.yaw_rad])
    if cfg.bias_xy_m or cfg.bias_yaw_rad:
        draw = stream(seed, "pose-bias", vehicle_id)
        # frequencies around 1 / period, one set per axis; cos of a uniform phase has
        # variance 1/2, so sqrt(2 / terms) makes the sum's variance 1
        freq = draw.uniform(0.5, 1.5, (3, BIAS_TERMS)) / cfg.bias_period_s
        phase = draw.uniform(0.0, 2 * np.pi, (3, BIAS_TERMS))
        wave = np.cos(2 * np.pi * freq * time_s + phase).sum(axis=1) * np.sqrt(2 / BIAS_TERMS)
        error += wave * np.array([cfg.bias_xy_m, cfg.bias_xy_m, cfg.bias_yaw_rad])
    return error


def with_error(pose: np.ndarray, error: np.ndarray) -> np.ndarray:
    """``pose`` (4, 4) moved by (dx, dy) and turned by dyaw about its own vertical axis."""
    c, s = np.cos(error[2]), np.sin(error[2])
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = pose.copy()
    out[:3, :3] = turn @ pose[:3, :3]
    out[0, 3] += error[0]
    out[1, 3] += error[1]
    return out


def localise(frame: FramePerception, cfg: PoseNoiseConfig, seed: int) -> FramePerception:
    """``frame`` with every agent's reported pose set; the frame itself without error."""
    if not cfg.enabled:
        return frame
    agents = [dataclasses.replace(a, reported_pose=with_error(
                  a.pose, pose_error(cfg, seed, frame.frame, frame.time_s, a.vehicle_id)))
              for a in frame.agents]
    return dataclasses.replace(frame, agents=agents)
