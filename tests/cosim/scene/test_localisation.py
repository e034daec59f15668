"""Pose error: its statistics, its geometry, and that only reported poses carry it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.core.config import PoseNoiseConfig
from cosim.scene.localisation import localise, pose_error, with_error
from cosim.scene.perception import AgentPerception, FramePerception
from cosim.scene.world import pose_matrix


def errors(cfg: PoseNoiseConfig, frames: int, vehicles: int = 20, seed: int = 3) -> np.ndarray:
    return np.array([[pose_error(cfg, seed, f, 0.1 * f, f"veh{v}") for f in range(frames)]
                     for v in range(vehicles)])             # (vehicles, frames, 3)


def test_the_per_frame_error_has_the_configured_sigmas_and_no_mean():
    cfg = PoseNoiseConfig(xy_m=0.2, yaw_rad=math.radians(0.2))
    e = errors(cfg, 250).reshape(-1, 3)                      # 5,000 draws
    assert np.std(e[:, 0]) == pytest.approx(0.2, rel=0.05)
    assert np.std(e[:, 1]) == pytest.approx(0.2, rel=0.05)
    assert np.std(e[:, 2]) == pytest.approx(math.radians(0.2), rel=0.05)
    assert abs(e[:, :2].mean()) < 0.2 * 4 / math.sqrt(len(e))
    assert abs(np.corrcoef(e[:, 0], e[:, 1])[0, 1]) < 0.06   # axes drawn apart
    lag1 = np.corrcoef(e.reshape(20, 250, 3)[:, 1:, 0].ravel(),
                       e.reshape(20, 250, 3)[:, :-1, 0].ravel())[0, 1]
    assert abs(lag1) < 0.06                                  # white: frames drawn apart


def test_the_bias_has_its_sigma_across_vehicles_and_wanders_slowly():
    cfg = PoseNoiseConfig(bias_xy_m=0.5, bias_yaw_rad=math.radians(1.0), bias_period_s=10.0)
    e = errors(cfg, 400, vehicles=200)                       # 40 s of 200 vehicles
    assert np.std(e[:, :, 0]) == pytest.approx(0.5, rel=0.08)
    assert np.std(e[:, :, 2]) == pytest.approx(math.radians(1.0), rel=0.08)
    step = np.diff(e[:, :, 0], axis=1)                       # one 0.1 s frame apart
    # slowly varying: 2 pi f sigma dt with f near 1 / 10 s moves it ~6 % of sigma a frame
    assert 0.02 * 0.5 < np.std(step) < 0.1 * 0.5
    far = np.corrcoef(e[:, 0, 0], e[:, 300, 0])[0, 1]        # 30 s apart
    assert abs(far) < 0.3


def test_the_error_is_a_function_of_seed_frame_time_and_vehicle():
    cfg = PoseNoiseConfig(xy_m=0.2, yaw_rad=0.01, bias_xy_m=0.1)
    a = pose_error(cfg, 1, 7, 0.7, "car.3")
    assert np.array_equal(a, pose_error(cfg, 1, 7, 0.7, "car.3"))
    assert not np.array_equal(a, pose_error(cfg, 2, 7, 0.7, "car.3"))
    assert not np.array_equal(a, pose_error(cfg, 1, 7, 0.7, "car.4"))


def test_an_error_moves_and_turns_the_pose_as_computed_by_hand():
    pose = pose_matrix(10.0, -5.0, 0.3, math.radians(30.0))
    moved = with_error(pose, np.array([0.5, -0.25, math.radians(2.0)]))
    assert moved[:3, 3] == pytest.approx([10.5, -5.25, 0.3])
    assert math.atan2(moved[1, 0], moved[0, 0]) == pytest.approx(math.radians(32.0))
    assert moved[:3, :3] @ moved[:3, :3].T == pytest.approx(np.eye(3))
    # a point 20 m ahead of the vehicle lands where the turned, shifted pose puts it
    ahead = moved @ np.array([20.0, 0.0, 0.0, 1.0])
    c, s = math.cos(math.radians(32.0)), math.sin(math.radians(32.0))
    assert ahead[:2] == pytest.approx([10.5 + 20 * c, -5.25 + 20 * s])


def agent(vid: str, pose: np.ndarray) -> AgentPerception:
    z = np.zeros
    return AgentPerception(vid, pose, pose[:3, 3].copy(), z((0, 4), np.float32),
                           z((0, 3), np.float32), z(0, np.float32), z((0, 8), np.float32),
                           z((0, 7)), z(0), 0)


def test_localise_sets_reported_poses_and_leaves_the_frame_exact():
    poses = [pose_matrix(0.0, 0.0, 0.0, 0.0), pose_matrix(30.0, 4.0, 0.0, 1.0)]
    frame = FramePerception(5, 0.5, [agent("ego", poses[0]), agent("cav", poses[1])],
                            np.array([0, 1]), np.zeros((0, 7)), np.zeros(0, bool),
                            np.array([[0.0, 0, 0.8, 4.5, 1.8, 1.6, 0], [30, 4, 0.8, 4.5, 1.8, 1.6, 1]]),
                            np.zeros((0, 7)))
    assert localise(frame, PoseNoiseConfig(), 0) is frame               # off: untouched
    noisy = localise(frame, PoseNoiseConfig(xy_m=0.3, yaw_rad=0.01), 0)
    for before, after in zip(frame.agents, noisy.agents):
        assert after.pose is before.pose and after.reported_pose is not None
        assert not np.allclose(after.pose_as_reported, before.pose)
        err = pose_error(PoseNoiseConfig(xy_m=0.3, yaw_rad=0.01), 0, 5, 0.5, before.vehicle_id)
        assert after.pose_as_reported == pytest.approx(with_error(before.pose, err))
    assert np.array_equal(noisy.own_box, frame.own_box)                  # the truth stays
