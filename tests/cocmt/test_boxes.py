"""Box geometry: hand-computed IoU values, NMS order and threshold, property tests."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cocmt.boxes import (
    bev_iou,
    corners_3d,
    corners_bev,
    decode,
    encode,
    merge_bev,
    nms_bev,
    points_in_boxes,
    polygon_area,
    transform_boxes,
    wrap_angle,
)

SQRT2 = math.sqrt(2.0)


def box(x=0.0, y=0.0, l=1.0, w=1.0, yaw=0.0, z=0.0, h=1.0) -> np.ndarray:
    return np.array([[x, y, z, l, w, h, yaw]])


def iou1(a: np.ndarray, b: np.ndarray) -> float:
    return float(bev_iou(a, b)[0, 0])


def pose(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1.0]])


# ---- corners ----------------------------------------------------------------------

def test_corners_bev_of_a_rotated_box_by_hand():
    # 4 x 2 box at (1, 2) turned 90 deg: its length now runs along +y.
    got = corners_bev(box(1.0, 2.0, l=4.0, w=2.0, yaw=math.pi / 2))[0]
    want = np.array([[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]])
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert polygon_area(got) == pytest.approx(8.0)  # positive: counter-clockwise


def test_polygon_area_is_signed():
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert polygon_area(square) == pytest.approx(1.0)
    assert polygon_area(square[::-1]) == pytest.approx(-1.0)


def test_corners_3d_spans_the_height_around_the_centre_z():
    c = corners_3d(box(z=1.0, h=1.5, l=4.0, w=2.0))[0]
    np.testing.assert_allclose(c[:4, 2], 0.25)
    np.testing.assert_allclose(c[4:, 2], 1.75)
    np.testing.assert_allclose(c[:4, :2], c[4:, :2])


# ---- rotated IoU, hand-computed ----------------------------------------------------

def test_identical_boxes_have_iou_one():
    b = box(3.0, -2.0, l=4.5, w=1.8, yaw=0.7)
    assert iou1(b, b) == pytest.approx(1.0)


def test_unit_squares_shifted_by_half_have_iou_one_third():
    # overlap 0.5, union 1.5
    assert iou1(box(), box(x=0.5)) == pytest.approx(1.0 / 3.0)


def test_square_against_itself_turned_45_degrees():
    # The turned square is |x| + |y| <= sqrt(2)/2; it cuts 4 corner triangles with
    # legs 1 - sqrt(2)/2 off the unit square: overlap 1 - 2(1 - sqrt2/2)^2 = 2 sqrt2 - 2,
    # union 2 - overlap = 4 - 2 sqrt2, IoU = (2 sqrt2 - 2) / (4 - 2 sqrt2) = 1/sqrt2.
    assert iou1(box(), box(yaw=math.pi / 4)) == pytest.approx(1.0 / SQRT2)


def test_diamond_tip_poking_into_a_square():
    # 2x2 square at the origin; 2x2 square turned 45 deg at (2, 0) has its tip at
    # x = 2 - sqrt2. The overlap is the triangle of height sqrt2 - 1 and base
    # 2 (sqrt2 - 1): area (sqrt2 - 1)^2 = 3 - 2 sqrt2; union 8 - that.
    overlap = 3.0 - 2.0 * SQRT2
    got = iou1(box(l=2.0, w=2.0), box(x=2.0, l=2.0, w=2.0, yaw=math.pi / 4))
    assert got == pytest.approx(overlap / (8.0 - overlap))


def test_cross_of_a_rectangle_and_its_90_degree_turn():
    # 4x2 and 2x4 at one centre: overlap 2x2 = 4, union 8 + 8 - 4 = 12.
    assert iou1(box(l=4.0, w=2.0), box(l=4.0, w=2.0, yaw=math.pi / 2)) == pytest.approx(1 / 3)


def test_disjoint_and_touching_boxes_have_iou_zero():
    assert iou1(box(), box(x=5.0, y=5.0)) == 0.0
    assert iou1(box(), box(x=1.0)) == pytest.approx(0.0, abs=1e-12)


def test_yaw_plus_pi_and_swapped_sides_at_90_degrees_are_the_same_footprint():
    b = box(1.0, 1.0, l=4.0, w=2.0, yaw=0.3)
    assert iou1(b, box(1.0, 1.0, l=4.0, w=2.0, yaw=0.3 + math.pi)) == pytest.approx(1.0)
    assert iou1(b, box(1.0, 1.0, l=2.0, w=4.0, yaw=0.3 + math.pi / 2)) == pytest.approx(1.0)


def test_height_and_z_are_ignored_in_bev():
    assert iou1(box(), box(z=10.0, h=0.1)) == pytest.approx(1.0)


def test_iou_matrix_shape_and_empty_inputs():
    a = np.concatenate([box(), box(x=0.5), box(x=9.0)])
    m = bev_iou(a, a[:2])
    assert m.shape == (3, 2)
    np.testing.assert_allclose(m, [[1, 1 / 3], [1 / 3, 1], [0, 0]], atol=1e-12)
    assert bev_iou(np.zeros((0, 7)), a).shape == (0, 3)


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError):
        bev_iou(np.zeros((2, 6)), np.zeros((1, 7)))


def test_random_pairs_agree_with_a_rasterised_overlap():
    # An independent estimate: count grid cells inside both rectangles.
    rng = np.random.default_rng(7)
    step = 0.02
    g = np.arange(-4.0, 4.0, step) + step / 2
    gx, gy = np.meshgrid(g, g)
    cells = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    for _ in range(5):
        pair = np.column_stack([
            rng.uniform(-1, 1, (2, 2)), np.zeros(2), rng.uniform(1, 3, (2, 2)),
            np.ones(2), rng.uniform(-np.pi, np.pi, 2),
        ])
        inside = [points_in_boxes(cells, pair[k:k + 1]) == 0 for k in range(2)]
        inter = np.sum(inside[0] & inside[1]) * step**2
        union = np.sum(inside[0] | inside[1]) * step**2
        assert iou1(pair[:1], pair[1:]) == pytest.approx(inter / union, abs=0.01)


# ---- IoU properties ---------------------------------------------------------------

finite = dict(allow_nan=False, allow_infinity=False)
box_strategy = st.tuples(
    st.floats(-5, 5, **finite), st.floats(-5, 5, **finite), st.floats(-1, 1, **finite),
    st.floats(0.5, 6, **finite), st.floats(0.5, 3, **finite), st.floats(0.5, 3, **finite),
    st.floats(-4, 4, **finite),
).map(lambda t: np.array([t]))


@settings(max_examples=60, deadline=None)
@given(box_strategy, box_strategy, st.floats(-50, 50), st.floats(-50, 50), st.floats(-4, 4))
def test_iou_symmetric_bounded_and_invariant_to_a_common_rigid_motion(a, b, tx, ty, yaw):
    ab = iou1(a, b)
    assert 0.0 <= ab <= 1.0
    assert ab == pytest.approx(iou1(b, a), abs=1e-9)
    t = pose(tx, ty, yaw)
    assert ab == pytest.approx(iou1(transform_boxes(a, t), transform_boxes(b, t)), abs=1e-9)
    assert iou1(a, a) == pytest.approx(1.0)


@settings(max_examples=60, deadline=None)
@given(box_strategy, box_strategy, st.sampled_from([0.0, math.pi / 2, math.pi, -math.pi / 2]))
def test_axis_aligned_iou_matches_the_interval_formula(a, b, quarter_turn):
    a, b = a.copy(), b.copy()
    a[0, 6] = 0.0
    b[0, 6] = quarter_turn
    b_l, b_w = (b[0, 3], b[0, 4]) if quarter_turn in (0.0, math.pi) else (b[0, 4], b[0, 3])
    ox = max(0.0, min(a[0, 0] + a[0, 3] / 2, b[0, 0] + b_l / 2)
             - max(a[0, 0] - a[0, 3] / 2, b[0, 0] - b_l / 2))
    oy = max(0.0, min(a[0, 1] + a[0, 4] / 2, b[0, 1] + b_w / 2)
             - max(a[0, 1] - a[0, 4] / 2, b[0, 1] - b_w / 2))
    inter = ox * oy
    want = inter / (a[0, 3] * a[0, 4] + b_l * b_w - inter)
    assert iou1(a, b) == pytest.approx(want, abs=1e-9)


# ---- encode / decode, transforms --------------------------------------------------

@settings(max_examples=60, deadline=None)
@given(box_strategy)
def test_encode_decode_round_trip(b):
    back = decode(encode(b))
    np.testing.assert_allclose(back[:, :6], b[:, :6], rtol=1e-12, atol=1e-12)
    assert float(wrap_angle(back[0, 6] - b[0, 6])) == pytest.approx(0.0, abs=1e-9)


def test_encode_refuses_non_positive_sizes():
    with pytest.raises(ValueError):
        encode(box(l=0.0))


def test_transform_boxes_by_hand_and_back():
    # An agent at (10, 5) facing +y: its +x axis is the ego's +y.
    t = pose(10.0, 5.0, math.pi / 2)
    got = transform_boxes(box(2.0, 0.0, l=4.0, w=2.0, yaw=0.0, z=0.8), t)
    np.testing.assert_allclose(got, [[10.0, 7.0, 0.8, 4.0, 2.0, 1.0, math.pi / 2]], atol=1e-12)
    back = transform_boxes(got, np.linalg.inv(t))
    np.testing.assert_allclose(back, box(2.0, 0.0, l=4.0, w=2.0, z=0.8), atol=1e-12)


def test_transform_boxes_refuses_a_tilt():
    tilt = np.eye(4)
    tilt[1:3, 1:3] = [[0.0, -1.0], [1.0, 0.0]]  # 90 deg about x
    with pytest.raises(ValueError):
        transform_boxes(box(), tilt)


# ---- NMS ---------------------------------------------------------------------------

def test_nms_keeps_the_best_and_suppresses_its_overlaps_in_score_order():
    boxes = np.concatenate([box(x=0.5), box(), box(x=10.0), box(x=10.25)])
    scores = np.array([0.6, 0.9, 0.3, 0.7])
    kept = nms_bev(boxes, scores, 0.2)
    assert kept.dtype == np.int64
    # 1 (0.9) suppresses 0 (IoU 1/3); 3 (0.7) suppresses 2 (IoU 0.6).
    assert kept.tolist() == [1, 3]


def test_nms_threshold_edge_is_strict():
    boxes = np.concatenate([box(), box(x=0.5)])  # IoU exactly 1/3
    scores = np.array([0.9, 0.8])
    assert nms_bev(boxes, scores, 1.0 / 3.0).tolist() == [0, 1]  # IoU == threshold: kept
    assert nms_bev(boxes, scores, 1.0 / 3.0 - 1e-9).tolist() == [0]


def test_nms_does_not_chain_through_a_suppressed_box():
    # 0 suppresses 1; 1 would have suppressed 2, but a suppressed box suppresses nothing.
    boxes = np.concatenate([box(), box(x=0.5), box(x=1.0)])
    assert nms_bev(boxes, np.array([0.9, 0.8, 0.7]), 0.2).tolist() == [0, 2]


def test_nms_of_nothing():
    assert nms_bev(np.zeros((0, 7)), np.zeros(0), 0.5).tolist() == []


# ---- merging duplicates ---------------------------------------------------------------

def test_merging_two_views_of_one_object_adds_their_evidence_and_averages_the_box():
    # IoU 2.0 / 2.2: duplicates at merge_iou 0.5; yaw pi is the same rectangle turned
    # round. The far box stays alone.
    boxes = np.concatenate([box(x=0.1, l=2.0, yaw=math.pi), box(l=2.2), box(x=9.0)])
    merged, scores = merge_bev(boxes, np.array([0.3, 0.5, 0.7]), 0.15, 0.5)
    assert scores == pytest.approx([0.7, 1 - 0.5 * 0.7])        # noisy-or; still best first
    assert merged[1, 0] == pytest.approx(0.3 * 0.1 / 0.8)        # score-weighted
    assert merged[1, 3] == pytest.approx((0.3 * 2.0 + 0.5 * 2.2) / 0.8)
    assert merged[1, 6] == 0.0                                  # the best view's yaw
    assert merged[0].tolist() == box(x=9.0)[0].tolist()


def test_a_suppressed_box_below_the_merge_iou_is_dropped_without_counting():
    boxes = np.concatenate([box(), box(x=0.5)])                 # IoU 1/3: in (0.15, 0.5]
    merged, scores = merge_bev(boxes, np.array([0.9, 0.8]), 0.15, 0.5)
    assert scores.tolist() == [0.9] and merged.tolist() == box().tolist()


def test_a_merged_cluster_can_outrank_a_single_more_confident_box():
    boxes = np.concatenate([box(x=20.0), box(), box(x=0.1), box(x=-0.1)])
    merged, scores = merge_bev(boxes, np.array([0.6, 0.4, 0.4, 0.4]), 0.15, 0.5)
    assert scores == pytest.approx([1 - 0.6 ** 3, 0.6])
    assert merged[0, 0] == pytest.approx(0.0) and merged[1, 0] == 20.0


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_merging_at_iou_one_is_plain_nms(seed):
    rng = np.random.default_rng(seed)
    boxes = np.concatenate([box(x, y, l, w, yaw) for x, y, l, w, yaw in
                            zip(*rng.uniform([-5, -5, 1, 1, -3], [5, 5, 4, 2, 3], (12, 5)).T)])
    scores = rng.uniform(0, 1, 12)
    merged, merged_scores = merge_bev(boxes, scores, 0.15, 1.0)
    kept = nms_bev(boxes, scores, 0.15)
    assert np.array_equal(merged, boxes[kept]) and np.array_equal(merged_scores, scores[kept])


def test_with_quality_a_cluster_reports_its_best_placed_box_whole_and_the_same_score():
    # three views of one object, the least confident predicted best placed
    boxes = np.concatenate([box(x=0.1, l=2.0, yaw=math.pi), box(l=2.2), box(x=-0.1, l=2.1, yaw=0.05),
                            box(x=9.0)])
    scores = np.array([0.5, 0.6, 0.2, 0.7])
    merged, merged_scores = merge_bev(boxes, scores, 0.15, 0.5, quality=np.array([0.6, 0.5, 0.9, 0.1]))
    assert merged_scores == pytest.approx([1 - 0.5 * 0.4 * 0.8, 0.7])   # the noisy-or, unchanged
    assert merged[0].tolist() == boxes[2].tolist()                      # yaw and all
    assert merged[1].tolist() == box(x=9.0)[0].tolist()                 # alone: its own box
    # equal quality: the first in score order; and the shape is checked
    tied, _ = merge_bev(boxes, scores, 0.15, 0.5, quality=np.array([0.5, 0.5, 0.5, 0.5]))
    assert tied[0].tolist() == boxes[1].tolist()
    with pytest.raises(ValueError, match="quality"):
        merge_bev(boxes, scores, 0.15, 0.5, quality=np.ones(3))


def test_a_finite_quality_power_weighs_each_duplicate_by_score_times_quality_to_that_power():
    boxes = np.concatenate([box(x=0.0, l=2.0), box(x=0.3, l=2.2)])
    scores = np.array([0.6, 0.3])
    quality = np.array([0.5, 0.9])
    plain, plain_scores = merge_bev(boxes, scores, 0.15, 0.5)
    for power in (0.0, 1.0, 3.0):
        merged, merged_scores = merge_bev(boxes, scores, 0.15, 0.5, quality=quality, quality_power=power)
        w = scores * quality ** power
        assert merged[0, 0] == pytest.approx(0.3 * w[1] / w.sum())
        assert merged[0, 3] == pytest.approx((2.0 * w[0] + 2.2 * w[1]) / w.sum())
        assert merged_scores == pytest.approx(plain_scores)   # the noisy-or, unchanged
    same, _ = merge_bev(boxes, scores, 0.15, 0.5, quality=quality, quality_power=0.0)
    assert np.allclose(same, plain)   # power 0: the score-weighted merge
    with pytest.raises(ValueError, match="quality_power"):
        merge_bev(boxes, scores, 0.15, 0.5, quality=quality, quality_power=-1.0)


def test_merge_thresholds_are_checked():
    with pytest.raises(ValueError, match="merge_iou"):
        merge_bev(box(), np.array([0.5]), 0.5, 0.3)
    assert merge_bev(np.zeros((0, 7)), np.zeros(0), 0.15, 0.5)[0].shape == (0, 7)


# ---- points in boxes ---------------------------------------------------------------

def test_points_in_a_rotated_box():
    b = np.concatenate([box(10.0, 0.0, l=4.0, w=2.0, yaw=math.pi / 2, z=1.0, h=2.0),
                        box(-5.0, 0.0)])
    pts = np.array([
        [10.0, 1.9, 1.0],   # along the turned length: inside
        [11.9, 0.0, 1.0],   # along the world x it is only 1 m wide: outside
        [10.9, -1.9, 0.1],  # near a bottom corner: inside
        [10.0, 0.0, 2.5],   # above the roof
        [-5.0, 0.0, 0.0],   # in the second box
    ])
    assert points_in_boxes(pts, b).tolist() == [0, -1, 0, -1, 1]
    assert points_in_boxes(pts, np.zeros((0, 7))).tolist() == [-1] * 5
