"""Post-processing: order of the steps, strict thresholds, square range, the ego's own box."""

from __future__ import annotations

import numpy as np
import pytest

from cocmt.postprocess import drop_own_box, postprocess


def boxes_at(*xy: tuple[float, float]) -> np.ndarray:
    return np.array([[x, y, 0.0, 1.0, 1.0, 1.0, 0.0] for x, y in xy]).reshape(-1, 7)


def test_output_is_sorted_by_score():
    b = boxes_at((0, 0), (5, 0), (10, 0))
    out_b, out_s = postprocess(b, np.array([0.3, 0.9, 0.5]), range_m=50.0)
    assert out_s.tolist() == [0.9, 0.5, 0.3]
    assert out_b[:, 0].tolist() == [5.0, 10.0, 0.0]


def test_score_threshold_is_strict():
    b = boxes_at((0, 0), (5, 0))
    _, s = postprocess(b, np.array([0.2, 0.2001]), score_threshold=0.2, range_m=50.0)
    assert s.tolist() == [0.2001]


def test_top_keeps_only_the_best_before_anything_else():
    b = boxes_at((0, 0), (5, 0), (10, 0))
    _, s = postprocess(b, np.array([0.3, 0.9, 0.5]), top=2, range_m=50.0)
    assert s.tolist() == [0.9, 0.5]


def test_nms_removes_the_weaker_overlap():
    b = boxes_at((0, 0), (0.5, 0), (5, 0))  # the first two overlap at IoU 1/3
    out_b, s = postprocess(b, np.array([0.8, 0.9, 0.4]), nms_iou=0.15, range_m=50.0)
    assert s.tolist() == [0.9, 0.4]
    assert out_b[0, 0] == 0.5
    # With a threshold above 1/3 both survive.
    _, s = postprocess(b, np.array([0.8, 0.9, 0.4]), nms_iou=0.5, range_m=50.0)
    assert s.tolist() == [0.9, 0.8, 0.4]


def test_range_is_a_square_with_closed_edges():
    b = boxes_at((50, 0), (50.01, 0), (0, -50), (0, -50.01), (40, 40))
    out_b, _ = postprocess(b, np.array([0.9, 0.8, 0.7, 0.6, 0.5]), range_m=50.0)
    np.testing.assert_allclose(out_b[:, :2], [[50, 0], [0, -50], [40, 40]])


def test_range_filter_comes_after_nms():
    # The confident box just outside suppresses its weaker twin inside, then leaves.
    b = boxes_at((50.3, 0), (49.8, 0))
    out_b, _ = postprocess(b, np.array([0.9, 0.5]), range_m=50.0)
    assert len(out_b) == 0


def test_inputs_are_left_alone_and_shapes_checked():
    b = boxes_at((0, 0), (0.5, 0))
    s = np.array([0.5, 0.9])
    before_b, before_s = b.copy(), s.copy()
    postprocess(b, s, range_m=10.0)
    np.testing.assert_array_equal(b, before_b)
    np.testing.assert_array_equal(s, before_s)
    with pytest.raises(ValueError):
        postprocess(b, s[:1], range_m=10.0)
    out_b, out_s = postprocess(np.zeros((0, 7)), np.zeros(0), range_m=10.0)
    assert out_b.shape == (0, 7) and out_s.shape == (0,)


def test_drop_own_box_removes_only_boxes_on_the_ego():
    own = np.array([0.0, 0.0, -1.0, 4.6, 1.8, 1.5, 0.0])
    b = np.array([[0.3, 0.1, -1.0, 4.5, 1.9, 1.5, 0.05],     # a CAV's box of the ego
                  [0.0, 3.5, -1.0, 4.6, 1.8, 1.5, 0.0],      # the car in the next lane
                  [6.0, 0.0, -1.0, 4.6, 1.8, 1.5, 0.0],      # the car ahead
                  [0.0, 1.0, -1.0, 4.6, 1.8, 1.5, 0.0]])     # half its width on the ego (IoU 0.29)
    out_b, out_s = drop_own_box(b, np.array([0.9, 0.8, 0.7, 0.6]), own)
    assert out_s.tolist() == [0.8, 0.7]
    np.testing.assert_array_equal(out_b, b[1:3])
    # the ego's heading counts: a crossing box over its nose overlaps it
    crossing = np.array([[2.0, 0.0, -1.0, 4.6, 1.8, 1.5, np.pi / 2]])
    assert len(drop_own_box(crossing, np.array([0.5]), own)[1]) == 0
    assert len(drop_own_box(crossing, np.array([0.5]), own, iou=0.5)[1]) == 1


def test_drop_own_box_empty_and_shapes():
    own = np.array([0.0, 0.0, -1.0, 4.6, 1.8, 1.5, 0.0])
    b, s = drop_own_box(np.zeros((0, 7)), np.zeros(0), own)
    assert b.shape == (0, 7) and s.shape == (0,)
    with pytest.raises(ValueError, match="scores"):
        drop_own_box(boxes_at((0, 0)), np.zeros(2), own)
