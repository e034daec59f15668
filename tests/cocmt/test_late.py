"""Late fusion: collaborator boxes land in the ego frame and duplicates merge."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cocmt.late import AgentDetections, fill_gaps, late_fusion, late_message_bits


def pose(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1.0]])


CAR = (4.0, 2.0, 1.5)  # l, w, h


def car(x: float, y: float, yaw: float, z: float = 0.75) -> np.ndarray:
    return np.array([[x, y, z, *CAR, yaw]])


def test_a_collaborator_box_lands_at_its_ego_frame_pose():
    # The CAV stands at (10, 5) in the ego frame, facing +y. It sees a car 2 m ahead
    # of itself, parallel to itself: in the ego frame that is (10, 7), heading +y.
    message = AgentDetections(car(2.0, 0.0, 0.0), np.array([0.8]), pose(10.0, 5.0, math.pi / 2))
    boxes, scores = late_fusion(np.zeros((0, 7)), np.zeros(0), [message], range_m=100.0)
    np.testing.assert_allclose(boxes, car(10.0, 7.0, math.pi / 2), atol=1e-12)
    assert scores.tolist() == [0.8]


def test_yaw_composes_and_wraps():
    # A car turned 135 deg by a CAV turned 90 deg: 225 deg = -135 deg.
    message = AgentDetections(car(0.0, 0.0, 0.75 * math.pi), np.array([0.5]),
                              pose(0.0, 0.0, math.pi / 2))
    boxes, _ = late_fusion(np.zeros((0, 7)), np.zeros(0), [message], range_m=10.0)
    assert boxes[0, 6] == pytest.approx(-0.75 * math.pi)


def test_the_same_car_from_two_agents_merges_into_the_more_confident():
    ego_b, ego_s = car(10.0, 7.0, math.pi / 2), np.array([0.6])
    seen_by_cav = AgentDetections(car(2.1, 0.0, 0.05), np.array([0.8]),
                                  pose(10.0, 5.0, math.pi / 2))
    other_car = AgentDetections(car(-20.0, 3.0, 0.0), np.array([0.4]), pose(10.0, 5.0, math.pi / 2))
    boxes, scores = late_fusion(ego_b, ego_s, [seen_by_cav, other_car], range_m=100.0)
    assert scores.tolist() == [0.8, 0.4]
    assert boxes[0, 1] == pytest.approx(7.1)  # the CAV's estimate of the merged car


def test_merged_late_fusion_counts_both_views_of_the_shared_car():
    ego_b, ego_s = car(10.0, 7.0, math.pi / 2), np.array([0.6])
    seen_by_cav = AgentDetections(car(2.1, 0.0, 0.05), np.array([0.8]),
                                  pose(10.0, 5.0, math.pi / 2))
    boxes, scores = late_fusion(ego_b, ego_s, [seen_by_cav], range_m=100.0, merge_iou=0.5)
    assert scores == pytest.approx([1 - 0.2 * 0.4])
    assert boxes[0, 1] == pytest.approx((0.8 * 7.1 + 0.6 * 7.0) / 1.4)


def test_without_messages_the_ego_boxes_pass_through():
    ego_b = np.concatenate([car(5.0, 0.0, 0.0), car(-15.0, 4.0, 1.0)])
    boxes, scores = late_fusion(ego_b, np.array([0.3, 0.9]), [], range_m=50.0)
    np.testing.assert_allclose(boxes, ego_b[::-1])
    assert scores.tolist() == [0.9, 0.3]


def test_boxes_beyond_the_ego_range_are_dropped():
    # 30 m ahead of a CAV that is itself 30 m ahead: 60 m from the ego.
    message = AgentDetections(car(30.0, 0.0, 0.0), np.array([0.9]), pose(30.0, 0.0, 0.0))
    boxes, _ = late_fusion(np.zeros((0, 7)), np.zeros(0), [message], range_m=50.0)
    assert len(boxes) == 0


def test_score_count_must_match_box_count():
    bad = AgentDetections(car(0.0, 0.0, 0.0), np.array([0.9, 0.8]), np.eye(4))
    with pytest.raises(ValueError):
        late_fusion(np.zeros((0, 7)), np.zeros(0), [bad], range_m=50.0)


def test_message_size():
    assert late_message_bits(1) == 256  # 7 box numbers + 1 score, 32 bit each
    assert late_message_bits(94) / 1e6 == pytest.approx(0.024, abs=5e-4)
    assert late_message_bits(0) == 0
    assert late_message_bits(10, bits_per_box=128) == 1280
    with pytest.raises(ValueError):
        late_message_bits(-1)


def test_fill_gaps_keeps_the_fused_boxes_and_adds_only_what_they_lack():
    fused = np.array([[10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    shift = np.eye(4)
    shift[0, 3] = 5.0                                    # the collaborator sits 5 m ahead
    theirs = np.array([[5.3, 0.1, 0.0, 4.0, 2.0, 1.5, 0.0],     # the fused car, better scored
                       [20.0, 8.0, 0.0, 4.0, 2.0, 1.5, 0.0],    # a car the fusion missed
                       [20.2, 8.0, 0.0, 4.0, 2.0, 1.5, 0.0],    # its duplicate
                       [90.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])   # out of range
    boxes, scores = fill_gaps(fused, np.array([0.4]),
                              [AgentDetections(theirs, np.array([0.9, 0.7, 0.6, 0.8]), shift)],
                              range_m=51.2)
    assert scores.tolist() == [0.4, 0.7]                 # the fused box stays, as it was
    np.testing.assert_allclose(boxes[0], fused[0])
    np.testing.assert_allclose(boxes[1, :2], [25.0, 8.0])
    # with nothing fused, it is late fusion of the collaborators' boxes alone
    alone = fill_gaps(np.zeros((0, 7)), np.zeros(0),
                      [AgentDetections(theirs, np.array([0.9, 0.7, 0.6, 0.8]), shift)],
                      range_m=51.2)
    assert sorted(alone[1].tolist()) == [0.7, 0.9]
