"""Propagation: TR 37.885 path loss and blockage, the line-of-sight test against the
scene's boxes, and the spatially correlated shadowing field."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hypothesis import given, settings, strategies as st

from cosim.link import propagation as prop
from cosim.link.propagation import Scene

ORIGIN = np.array([0.0, 0.0, 1.9])


def test_path_loss_matches_the_3gpp_formula():
    assert float(prop.path_loss_db(70.0, "LOS")) == pytest.approx(
        38.77 + 16.7 * math.log10(70) + 18.2 * math.log10(5.9))
    assert float(prop.path_loss_db(100.0, "NLOS")) == pytest.approx(
        36.85 + 30 * 2 + 18.9 * math.log10(5.9))
    assert float(prop.path_loss_db(100.0, "LOS", "highway")) == pytest.approx(
        32.4 + 40 + 20 * math.log10(5.9))


def test_blockage_loss_by_antenna_height():
    assert prop.blockage_db(50, 2.0, 2.0, 1.6, 0.0) == 0.0
    assert prop.blockage_db(50, 1.5, 1.5, 3.0, 0.0) == 9.0          # both below: mu 9 dB
    assert prop.blockage_db(50, 3.5, 1.5, 3.0, 1.0) == 5.0 + 4.0     # one below: mu 5, sigma 4
    assert prop.blockage_db(50, 1.5, 1.5, 3.0, -5.0) == 0.0          # clipped at 0
    assert prop.blockage_db(1000, 1.5, 1.5, 3.0, 0.0) == pytest.approx(9 + 15 * 3 - 41)


def box(x, y, z, l, w, h, yaw=0.0):
    return np.array([[x, y, z, l, w, h, yaw]], dtype=float)


def test_segment_against_oriented_boxes():
    a, b = np.array([0.0, 0.0, 1.0]), np.array([10.0, 0.0, 1.0])
    assert prop.segment_hits_boxes(a, b, box(5, 0, 1, 1, 1, 2))[0]
    assert not prop.segment_hits_boxes(a, b, box(5, 3, 1, 1, 1, 2))[0]          # beside
    assert not prop.segment_hits_boxes(a, b, box(5, 0, 0.25, 1, 1, 0.5))[0]     # below the line
    assert not prop.segment_hits_boxes(a, b, box(12, 0, 1, 1, 1, 2))[0]         # beyond the end
    # a long thin box 1.2 m beside the line: missed when aligned, hit when turned across
    assert not prop.segment_hits_boxes(a, b, box(5, 1.2, 1, 4, 0.5, 2, 0.0))[0]
    assert prop.segment_hits_boxes(a, b, box(5, 1.2, 1, 4, 0.5, 2, math.pi / 2))[0]
    assert prop.segment_hits_boxes(a, a + [0, 0, 0], box(0, 0, 1, 1, 1, 1))[0]  # a point inside
    assert prop.segment_hits_boxes(a, b, np.zeros((0, 7))).shape == (0,)


@settings(max_examples=100, deadline=None)
@given(t=st.floats(0.05, 0.95), yaw=st.floats(-math.pi, math.pi),
       ends=st.lists(st.floats(-50, 50), min_size=4, max_size=4))
def test_a_box_around_a_point_of_the_segment_is_hit(t, yaw, ends):
    a = np.array([ends[0], ends[1], 1.0])
    b = np.array([ends[2], ends[3], 2.0])
    p = a + t * (b - a)
    assert prop.segment_hits_boxes(a, b, box(*p, 0.2, 0.2, 0.2, yaw))[0]
    assert prop.segment_hits_boxes(b, a, box(*p, 0.2, 0.2, 0.2, yaw))[0]


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**16), segments=st.integers(1, 6))
def test_batched_segment_test_equals_one_at_a_time(seed, segments):
    rng = np.random.default_rng(seed)
    starts = rng.uniform(-30, 30, (segments, 3))
    ends = rng.uniform(-30, 30, (segments, 3))
    boxes = np.column_stack([rng.uniform(-30, 30, (20, 3)), rng.uniform(0.5, 10, (20, 3)),
                             rng.uniform(-np.pi, np.pi, 20)])
    batched = prop.segment_hits_boxes(starts, ends, boxes)
    assert batched.shape == (segments, 20)
    for s in range(segments):
        np.testing.assert_array_equal(batched[s], prop.segment_hits_boxes(starts[s], ends[s], boxes))
        # an independent reference: points along the segment found inside a box mean a hit
        points = starts[s] + np.linspace(0, 1, 2001)[:, None] * (ends[s] - starts[s])
        d = points[:, None, :] - boxes[None, :, :3]                       # (P, N, 3)
        c, sn = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
        local = np.stack([c * d[..., 0] + sn * d[..., 1], c * d[..., 1] - sn * d[..., 0],
                          d[..., 2]], axis=-1)
        inside = (np.abs(local) <= boxes[:, 3:6] / 2).all(axis=-1).any(axis=0)
        assert not (inside & ~batched[s]).any()


def test_shadowing_is_a_spatially_correlated_standard_normal():
    """Over many links: unit variance, the same value in place, exp(-d / 10 m) correlation
    when both ends move d, and the same fade in both directions of a link."""
    a, b = np.array([3.0, 4.0, 1.9]), np.array([60.0, -20.0, 1.9])
    links = range(3000)
    at = np.array([prop.shadow_z(7, i, 10_000, a, b, 10.0) for i in links])
    assert abs(at.mean()) < 4 / math.sqrt(3000) and abs(at.var() - 1) < 0.12
    assert prop.shadow_z(7, 5, 9, a, b, 10.0) == prop.shadow_z(7, 9, 5, b, a, 10.0)
    for d in (2.0, 10.0, 30.0):
        shift = np.array([d, 0.0, 0.0])
        moved = np.array([prop.shadow_z(7, i, 10_000, a + shift, b + shift, 10.0) for i in links])
        assert abs(np.corrcoef(at, moved)[0, 1] - math.exp(-d / 10.0)) < 0.07
