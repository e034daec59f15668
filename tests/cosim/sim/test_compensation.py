"""Constant-velocity compensation of stale late-fusion boxes, against hand computations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.scene.world import pose_matrix, transform_boxes
from cosim.sim.compensation import Tracks, compensated


def box(x, y, yaw=0.0):
    return [x, y, -1.0, 4.5, 1.8, 1.5, yaw]


def test_a_box_moves_at_its_velocity_over_the_age_as_computed_by_hand():
    pose = pose_matrix(100.0, 50.0, 1.9, math.radians(90.0))       # the sender faces +y
    tracks = Tracks()
    # a car 10 m ahead of the sender, driving east (world +x) at 12 m/s
    first = transform_boxes(np.array([box(10.0, 0.0)]), pose)
    assert tracks.velocities("cav", 5.0, first) == pytest.approx(np.zeros((1, 2)))
    moved = first.copy()
    moved[0, 0] += 1.2
    v = tracks.velocities("cav", 5.1, moved)
    assert v == pytest.approx(np.array([[12.0, 0.0]]))
    # 150 ms old at the fusion: 1.8 m further east, which is the sender's -y
    sent = transform_boxes(moved, np.linalg.inv(pose))
    out = compensated(sent, pose, v, 0.15)
    assert out[0, :3] == pytest.approx(sent[0, :3] + [0.0, -1.8, 0.0])
    assert out[0, 3:] == pytest.approx(sent[0, 3:])                  # size and yaw kept
    assert compensated(sent, pose, v, 0.0) is sent                   # no age: untouched


def test_each_box_continues_the_nearest_one_within_the_gate_at_most_once():
    tracks = Tracks()
    tracks.velocities("cav", 0.0, np.array([box(0, 0), box(5, 0), box(50, 0)]))
    now = np.array([box(0.5, 0), box(5.2, 0), box(5.3, 0), box(90, 0)])
    v = tracks.velocities("cav", 0.1, now)
    assert v[0] == pytest.approx([5.0, 0.0])
    assert v[1] == pytest.approx([2.0, 0.0])         # nearest of the two claims box 2
    assert v[2] == pytest.approx([0.0, 0.0])         # box 2 is taken, box 1 too far
    assert v[3] == pytest.approx([0.0, 0.0])         # 40 m in 0.1 s: beyond 30 m/s
    # stations are tracked apart, and a message older than the last gives no velocity
    assert tracks.velocities("other", 0.2, now) == pytest.approx(np.zeros((4, 2)))
    assert tracks.velocities("cav", 0.05, now) == pytest.approx(np.zeros((4, 2)))


def test_the_filter_averages_noisy_positions_and_equal_gains_of_one_take_differences():
    rng = np.random.default_rng(4)
    times = np.arange(40) * 0.1
    truth = np.c_[3.0 + 10.0 * times, -2.0 + 0.0 * times]          # 10 m/s east
    noisy = truth + rng.normal(0.0, 0.2, truth.shape)
    smooth, raw = Tracks(alpha=0.3, beta=0.05), Tracks(alpha=1.0, beta=1.0)
    got = {id(t): [] for t in (smooth, raw)}
    for t, (x, y) in zip(times, noisy):
        for tracks in (smooth, raw):
            got[id(tracks)].append(tracks.velocities("cav", t, np.array([box(x, y)]))[0])
    raw_v, smooth_v = np.array(got[id(raw)]), np.array(got[id(smooth)])
    # gains of one: the difference of the last two positions, exactly
    assert raw_v[1:] == pytest.approx(np.diff(noisy, axis=0) / 0.1)
    # after the filter settles its velocity error is a fraction of the differences'
    err = lambda v: np.sqrt(np.mean((v[20:] - [10.0, 0.0]) ** 2))
    assert err(smooth_v) < 0.4 * err(raw_v)
    assert np.mean(smooth_v[20:, 0]) == pytest.approx(10.0, abs=0.5)
