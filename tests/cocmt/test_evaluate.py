"""AP against hand-computed cases (OpenCOOD matching, VOC2010 all-point area)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cocmt.evaluate import APAccumulator, FrameMatch, average_precision, match_frame, voc_ap


def square(x=0.0, y=0.0, yaw=0.0, size=1.0) -> np.ndarray:
    return np.array([[x, y, 0.0, size, size, 1.0, yaw]])


def stack(*boxes: np.ndarray) -> np.ndarray:
    return np.concatenate(boxes) if boxes else np.zeros((0, 7))


NO_BOXES = np.zeros((0, 7))


def ap_of(frames) -> dict[float, float]:
    acc = APAccumulator()
    for pred, scores, gt in frames:
        acc.add(pred, np.asarray(scores, dtype=float), gt)
    return acc.ap()


def test_a_perfect_box_has_ap_one():
    assert ap_of([(square(), [0.9], square())]) == {0.3: 1.0, 0.5: 1.0, 0.7: 1.0}


def test_a_box_shifted_to_iou_0_6_is_tp_at_0_3_and_0_5_but_fp_at_0_7():
    # unit squares 0.25 apart: overlap 0.75, union 1.25, IoU 0.6
    assert ap_of([(square(x=0.25), [0.9], square())]) == {0.3: 1.0, 0.5: 1.0, 0.7: 0.0}


def test_duplicate_detection_lowers_precision():
    # Two GT; detections by score: on A (TP), duplicate on A (FP), on B (TP).
    # recall 0.5, 0.5, 1; precision 1, 1/2, 2/3; envelope 1, 2/3, 2/3.
    # AP = 0.5 * 1 + 0.5 * 2/3 = 5/6.
    gt = stack(square(), square(x=10.0))
    pred = stack(square(), square(x=0.05), square(x=10.0))
    ap = ap_of([(pred, [0.9, 0.8, 0.7], gt)])
    assert ap[0.5] == pytest.approx(5.0 / 6.0)


def test_duplicate_after_full_recall_costs_nothing():
    # TP then FP: recall reaches 1 at precision 1 before the FP arrives.
    ap = ap_of([(stack(square(), square()), [0.9, 0.8], square())])
    assert ap[0.5] == pytest.approx(1.0)


def test_empty_frames_change_nothing():
    frames = [(square(x=0.25), [0.9], square()), (NO_BOXES, [], NO_BOXES)]
    assert ap_of(frames) == {0.3: 1.0, 0.5: 1.0, 0.7: 0.0}


def test_rotated_boxes_use_rotated_iou():
    # Unit square against itself turned 45 deg: IoU 1/sqrt2 = 0.707 >= 0.7.
    ap = ap_of([(square(yaw=math.pi / 4), [0.5], square())])
    assert ap == {0.3: 1.0, 0.5: 1.0, 0.7: 1.0}
    # A 4x2 box and its 90 deg turn: IoU 1/3, a TP only at 0.3.
    gt = np.array([[0.0, 0, 0, 4, 2, 1, 0]])
    pred = np.array([[0.0, 0, 0, 4, 2, 1, math.pi / 2]])
    assert ap_of([(pred, [0.5], gt)]) == {0.3: 1.0, 0.5: 0.0, 0.7: 0.0}


def test_yaw_flipped_by_pi_is_still_a_match():
    assert ap_of([(square(yaw=math.pi), [0.5], square())])[0.7] == 1.0


def test_no_detections_at_all_gives_zero():
    assert ap_of([(NO_BOXES, [], square()), (NO_BOXES, [], NO_BOXES)]) == {
        0.3: 0.0, 0.5: 0.0, 0.7: 0.0}


def test_no_ground_truth_anywhere_gives_nan():
    ap = ap_of([(square(), [0.9], NO_BOXES)])
    assert all(math.isnan(v) for v in ap.values())
    assert all(math.isnan(v) for v in APAccumulator().ap().values())


def test_false_positive_from_a_frame_without_ground_truth_ranks_globally():
    hit = (square(), [0.5], square())
    # Stray detection scored above the hit: recall 0, 1; precision 0, 1/2 -> AP 1/2.
    assert ap_of([hit, (square(x=50.0), [0.9], NO_BOXES)])[0.5] == pytest.approx(0.5)
    # Scored below the hit: the hit already reached recall 1 at precision 1.
    assert ap_of([hit, (square(x=50.0), [0.1], NO_BOXES)])[0.5] == pytest.approx(1.0)


def test_missed_ground_truth_caps_recall():
    # Two GT, one found: recall 1/2 at precision 1 -> AP 1/2.
    ap = ap_of([(square(), [0.9], stack(square(), square(x=10.0)))])
    assert ap[0.5] == pytest.approx(0.5)


def test_greedy_matching_takes_highest_iou_among_unmatched_ground_truth():
    # GT at x=0 and x=0.5. The best detection (x=0.3) overlaps both: IoU 0.7/1.3 = 0.54
    # with the first, 0.8/1.2 = 0.67 with the second, so it takes the second. The next
    # (x=0.5) then only has the first left, at IoU 0.5/1.5 = 1/3.
    gt = stack(square(), square(x=0.5))
    pred = stack(square(x=0.5), square(x=0.3))  # given out of score order
    m = match_frame(pred, np.array([0.8, 0.9]), gt, thresholds=(0.3, 0.5))
    np.testing.assert_allclose(m.scores, [0.9, 0.8])
    assert m.tp[0.5].tolist() == [True, False]
    assert m.tp[0.3].tolist() == [True, True]
    assert m.n_gt == 2


def test_voc_ap_directly():
    # recall 0.5, 0.5, 1 and precision 1, 0.5, 2/3, as in the duplicate case.
    assert voc_ap(np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3])) == pytest.approx(5 / 6)
    # precision only ever rises: the envelope lifts the early points to the best later one
    assert voc_ap(np.array([0.5, 1.0]), np.array([0.5, 1.0])) == pytest.approx(1.0)
    assert average_precision(np.array([0.9, 0.8]), np.array([False, True]), 1) == pytest.approx(0.5)


def test_merge_equals_one_accumulator_and_counts_add_up():
    frames = [
        (stack(square(), square(x=0.05), square(x=10.0)), [0.9, 0.8, 0.7],
         stack(square(), square(x=10.0))),
        (square(x=50.0), [0.85], NO_BOXES),
        (square(x=0.25), [0.6], square()),
    ]
    whole = APAccumulator()
    first, second = APAccumulator(), APAccumulator()
    for k, (pred, scores, gt) in enumerate(frames):
        whole.add(pred, np.array(scores), gt)
        (first if k < 2 else second).add(pred, np.array(scores), gt)
    assert first.merge(second).ap() == whole.ap()
    assert whole.counts() == (3, 5)


def test_stored_frame_records_rebuild_the_same_ap():
    acc = APAccumulator()
    records = [acc.add(square(x=0.25), np.array([0.9]), square()),
               acc.add(square(x=7.0), np.array([0.4]), square())]
    rebuilt = APAccumulator()
    for r in records:
        rebuilt.add_match(r)
    assert rebuilt.ap() == acc.ap()
    with pytest.raises(ValueError):
        rebuilt.add_match(FrameMatch(scores=np.zeros(0), tp={0.5: np.zeros(0, bool)}, n_gt=0))


def test_merge_refuses_different_thresholds():
    with pytest.raises(ValueError):
        APAccumulator().merge(APAccumulator(thresholds=(0.5,)))


def test_iou_equal_to_the_threshold_is_a_true_positive():
    # unit squares half a side apart: IoU exactly 1/3 (exact in floating point here)
    m = match_frame(square(x=0.5), np.array([0.9]), square(), thresholds=(1.0 / 3.0,))
    assert m.tp[1.0 / 3.0].tolist() == [True]


def test_equal_iou_goes_to_the_first_ground_truth_box():
    # The first detection sits halfway between GT 0 (x=0) and GT 1 (x=1), IoU 1/3 with
    # each; taking GT 0, as argmax does, leaves GT 1 for the exact second detection.
    gt = stack(square(), square(x=1.0))
    m = match_frame(stack(square(x=0.5), square(x=1.0)), np.array([0.9, 0.8]), gt,
                    thresholds=(0.3,))
    assert m.tp[0.3].tolist() == [True, True]
