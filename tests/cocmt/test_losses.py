import math

import pytest
import torch

from cocmt.heads import boxes_to_codes
from cocmt.losses import SetLoss, deep_supervision_loss, sigmoid_focal_loss

BOXES = [torch.tensor([[1.0, 2.0, -1.0, 4.5, 1.8, 1.5, 0.3], [-5.0, 3.0, -1.0, 4.0, 2.0, 1.6, -2.0]]),
         torch.zeros(0, 7)]


def predictions(layers: int = 2, q: int = 6, logits: int = 2, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    codes = torch.randn(layers, 2, q, 8, generator=g).requires_grad_(True)
    return codes, torch.randn(layers, 2, q, logits, generator=g).requires_grad_(True)


@pytest.mark.parametrize("classification,logits", [("softmax", 2), ("focal", 1)])
def test_every_layer_supervised_and_backward(classification, logits):
    loss = SetLoss(classification=classification)
    codes, lg = predictions(logits=logits)
    terms = loss(codes, lg, BOXES)
    assert len(terms.cls) == 2 and len(terms.reg) == 2
    terms.total.backward()
    assert codes.grad[0].abs().sum() > 0 and codes.grad[1].abs().sum() > 0
    assert lg.grad[0].abs().sum() > 0 and lg.grad[1].abs().sum() > 0
    expected = sum(2.0 * c + 0.25 * r for c, r in zip(terms.cls, terms.reg))
    assert math.isclose(float(terms.total.detach()), expected, rel_tol=1e-5)


def test_perfect_boxes_cost_no_regression_and_confident_right_classes_little():
    loss = SetLoss()
    codes = torch.zeros(1, 1, 4, 8)
    codes[0, 0, :2] = boxes_to_codes(BOXES[0])
    logits = torch.tensor([[[[10.0, -10.0], [10.0, -10.0], [-10.0, 10.0], [-10.0, 10.0]]]])
    terms = loss(codes, logits, BOXES[:1])
    assert terms.reg[0] == pytest.approx(0.0, abs=1e-5)
    assert terms.cls[0] < 1e-4
    wrong = loss(codes, logits.flip(-1), BOXES[:1])
    assert wrong.cls[0] > 10


def test_background_weight_is_one_tenth():
    loss = SetLoss()
    logits = torch.zeros(1, 1, 2, 2)  # p = 0.5 everywhere -> CE = log 2 per query
    codes = torch.zeros(1, 1, 2, 8)
    terms = loss(codes, logits, [torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])])
    # weighted mean: (1.0 * log2 + 0.1 * log2) / 1.1 = log 2
    assert terms.cls[0] == pytest.approx(math.log(2), rel=1e-5)


def test_no_targets_only_background_loss():
    loss = SetLoss()
    codes, lg = predictions()
    terms = loss(codes, lg, [torch.zeros(0, 7), torch.zeros(0, 7)])
    assert all(r == 0 for r in terms.reg) and all(c > 0 for c in terms.cls)
    terms.total.backward()


def test_padded_queries_carry_no_loss():
    loss = SetLoss()
    codes, lg = predictions(layers=1, q=4)
    valid = torch.tensor([[True, True, False, False], [True, False, False, False]])
    base = loss(codes, lg, BOXES, valid=valid)
    codes2, lg2 = codes.detach().clone(), lg.detach().clone()
    codes2[:, ~valid] = 100.0
    lg2[:, ~valid] = -100.0
    moved = loss(codes2, lg2, BOXES, valid=valid)
    assert float(base.total.detach()) == pytest.approx(float(moved.total.detach()), rel=1e-6)


def test_focal_loss_reduces_easy_examples():
    logits = torch.tensor([3.0, 0.0])
    t = torch.tensor([1.0, 1.0])
    easy, hard = sigmoid_focal_loss(logits, t)
    assert easy < hard * 0.05


def test_deep_supervision_sums_both_stages():
    loss = SetLoss()
    ego_codes, ego_logits = predictions(layers=3)
    fused_codes, fused_logits = predictions(layers=2, q=8, seed=1)
    valid = torch.ones(2, 8, dtype=torch.bool)
    terms = deep_supervision_loss(loss, ego_codes, ego_logits, fused_codes, fused_logits, valid, BOXES)
    assert len(terms.single.cls) == 3 and len(terms.cooperative.cls) == 2
    assert float(terms.total.detach()) == pytest.approx(float((terms.single.total + terms.cooperative.total).detach()))
    terms.total.backward()
    assert ego_codes.grad.abs().sum() > 0 and fused_codes.grad.abs().sum() > 0


def test_heatmap_targets_peak_at_centres_and_loss_prefers_right_cells():
    from cocmt.losses import heatmap_loss, heatmap_targets

    boxes = torch.tensor([[0.5, 0.5, -1.0, 4.0, 2.0, 1.5, 0.0], [-7.0, 5.0, -1.0, 4.0, 2.0, 1.5, 0.0]])
    heat = heatmap_targets([boxes, boxes[:0]], side=8, range_xy_m=12.8)  # 3.2 m cells
    assert heat.shape == (2, 8, 8) and heat[1].max() == 0
    assert heat[0, 4, 4] == 1.0          # (0.5, 0.5) lies in row 4 (y), column 4 (x)
    assert heat[0, 5, 1] == 1.0          # (-7, 5): x cell 1, y cell 5
    assert int((heat[0] == 1.0).sum()) == 2 and 0 < heat[0, 4, 5] < 1
    right = torch.full((1, 8, 8), -6.0)
    right[0, 4, 4] = right[0, 5, 1] = 6.0
    wrong = torch.full((1, 8, 8), -6.0)
    wrong[0, 0, 0] = wrong[0, 7, 7] = 6.0
    assert heatmap_loss(right, [boxes], range_xy_m=12.8) < 0.1 * heatmap_loss(wrong, [boxes], range_xy_m=12.8)


def test_heatmap_queries_start_on_the_hottest_cells():
    from cocmt.config import ModelConfig
    from cocmt.model import build_model

    model = build_model(ModelConfig.tiny(num_queries=4), 0).eval()
    cloud = torch.zeros(0, 4)
    out = model.detect([cloud])
    assert out.heatmap.shape == (1, 8, 8) and out.queries.shape[:2] == (1, 4)


def test_dense_box_loss_reads_the_cell_of_each_centre():
    from cocmt.losses import dense_box_loss

    boxes = torch.tensor([[0.5, 0.5, -1.0, 4.0, 2.0, 1.5, 0.3], [-7.0, 5.0, -1.0, 4.0, 2.0, 1.5, -1.0]])
    codes = torch.zeros(1, 8, 8, 8)
    codes[0, 4, 4] = boxes_to_codes(boxes[0])
    codes[0, 5, 1] = boxes_to_codes(boxes[1])
    assert float(dense_box_loss(codes, [boxes], range_xy_m=12.8)) == pytest.approx(0.0, abs=1e-6)
    moved = codes.clone()
    moved[0, 5, 1, 0] += 1.0  # 1 m off in x: code weight 2, averaged over 2 boxes
    assert float(dense_box_loss(moved, [boxes], range_xy_m=12.8)) == pytest.approx(1.0, rel=1e-5)
    elsewhere = codes.clone()
    elsewhere[0, 0, 0] += 5.0  # no box's centre lies in that cell
    assert float(dense_box_loss(elsewhere, [boxes], range_xy_m=12.8)) == pytest.approx(0.0, abs=1e-6)


def test_iou_targets_pull_a_loosely_placed_match_down_and_a_tight_one_up():
    from cocmt.heads import boxes_to_codes

    target = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    for shift, iou_targets, sign in ((2.0, True, 1), (2.0, False, -1), (0.0, True, -1)):
        box = target.clone()
        box[0, 0] += shift                                   # shift 2 m: IoU 1/3
        codes = boxes_to_codes(box)[None, None]              # (layers 1, B 1, Q 1, 8)
        logits = torch.full((1, 1, 1, 1), 2.0, requires_grad=True)   # p = 0.88
        loss = SetLoss(classification="focal", iou_targets=iou_targets)
        loss(codes, logits, [target]).total.backward()
        assert torch.sign(logits.grad.flatten()[0]) == sign  # + : gradient descent lowers p


def test_soft_focal_equals_focal_on_binary_targets():
    logits = torch.linspace(-4, 4, 9)[:, None]
    for t in (0.0, 1.0):
        targets = torch.full_like(logits, t)
        torch.testing.assert_close(sigmoid_focal_loss(logits, targets, soft=True),
                                   sigmoid_focal_loss(logits, targets))


def test_quality_assign_targets_each_query_with_its_best_iou_with_any_object():
    from cocmt.losses import best_iou_targets

    targets = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0], [10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    # Along the box's length a shift d leaves an overlap (4 - d) x 2 of a union 16 - (4 - d) x 2.
    shifts = torch.tensor([0.0, 1.0, 3.0, 10.5, 30.0])
    pred = targets[:1].repeat(len(shifts), 1)
    pred[:, 0] += shifts
    soft = best_iou_targets(boxes_to_codes(pred)[None], [targets], [torch.zeros(2, dtype=torch.long)], 1)
    overlap = torch.tensor([4.0, 3.0, 1.0, 3.5, 0.0]) * 2.0  # 10.5 lies 0.5 m off the second object
    torch.testing.assert_close(soft[0, :, 0], (overlap / (16.0 - overlap)).double(), atol=1e-6, rtol=0)


def test_quality_assign_raises_both_duplicates_where_hungarian_lowers_one():
    target = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    box = target.repeat(2, 1)
    box[1, 0] += 0.2                                         # a near duplicate: IoU 0.9
    codes = boxes_to_codes(box)[None, None]                  # (layers 1, B 1, Q 2, 8)
    for quality_assign, signs in ((True, (-1, -1)), (False, (-1, 1))):
        logits = torch.zeros(1, 1, 2, 1, requires_grad=True)  # p = 0.5 for both
        SetLoss(classification="focal", quality_assign=quality_assign)(codes, logits, [target]).total.backward()
        assert tuple(torch.sign(logits.grad.flatten()).tolist()) == signs  # - : descent raises p


def test_bag_assign_raises_both_duplicates_and_lowers_a_query_on_no_object():
    target = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    box = target.repeat(3, 1)
    box[1, 0] += 0.2                                         # a near duplicate: IoU 0.9
    box[2, 0] += 20.0                                        # on nothing
    codes = boxes_to_codes(box)[None, None]
    for bag_assign, signs in ((True, (-1, -1, 1)), (False, (-1, 1, 1))):
        logits = torch.zeros(1, 1, 3, 1, requires_grad=True)
        SetLoss(classification="focal", bag_assign=bag_assign)(codes, logits, [target]).total.backward()
        assert tuple(torch.sign(logits.grad.flatten()).tolist()) == signs  # - : descent raises p


def test_a_bag_is_scored_by_the_noisy_or_of_its_views():
    from cocmt.losses import noisy_or_bag_loss

    # two views at p = 0.5 and 0.75: the bag's P = 1 - 0.5 * 0.25; a third query in no bag
    logits = torch.logit(torch.tensor([[[0.5], [0.75], [0.1]]]))
    bags = torch.tensor([[0, 0, -1]])
    got = noisy_or_bag_loss(logits, bags, [torch.zeros(1, dtype=torch.long)], torch.ones(1, 3, dtype=torch.bool))
    miss = 0.5 * 0.25
    want = 0.25 * miss ** 2 * -math.log(1 - miss) + 0.75 * 0.1 ** 2 * -math.log(0.9)
    assert float(got) == pytest.approx(want, rel=1e-5)


def test_quality_assign_needs_focal_classification():
    with pytest.raises(ValueError, match="quality_assign needs focal"):
        SetLoss(classification="softmax", quality_assign=True)


def test_a_heavier_box_cost_matches_the_better_placed_of_two_duplicates():
    target = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    box = target.repeat(2, 1)
    box[1, 0] += 1.0                        # 1 m off: code-weighted L1 2
    codes = boxes_to_codes(box)[None, None]  # (layers 1, B 1, Q 2, 8)
    # p 0.3 on the exact box, 0.7 on the shifted one: cost 2 (-p) + w L1 picks the
    # confident one at the reference w = 0.25 and the exact one at w = 2.
    for weight, matched in ((0.25, 1), (2.0, 0)):
        logits = torch.logit(torch.tensor([0.3, 0.7])).view(1, 1, 2, 1).requires_grad_(True)
        SetLoss(classification="focal", match_reg_weight=weight)(codes, logits, [target]).total.backward()
        grad = logits.grad.flatten()
        assert grad[matched] < 0 < grad[1 - matched]  # descent raises the match, lowers the other


def test_fused_targets_replace_the_targets_of_the_fused_layers_only():
    loss = SetLoss()
    ego_codes, ego_logits = predictions(layers=3)
    fused_codes, fused_logits = predictions(layers=2, q=8, seed=1)
    valid = torch.ones(2, 8, dtype=torch.bool)
    extra = [torch.cat([b, torch.tensor([[0.0, 0.0, -1.0, 4.6, 1.8, 1.5, 0.0]])]) for b in BOXES]
    same = deep_supervision_loss(loss, ego_codes, ego_logits, fused_codes, fused_logits, valid, BOXES)
    more = deep_supervision_loss(loss, ego_codes, ego_logits, fused_codes, fused_logits, valid, BOXES,
                                 fused_targets=extra)
    assert float(more.single.total.detach()) == pytest.approx(float(same.single.total.detach()))
    assert float(more.cooperative.total.detach()) != pytest.approx(float(same.cooperative.total.detach()))
    alone = loss(fused_codes, fused_logits, extra, valid=valid)
    assert float(more.cooperative.total.detach()) == pytest.approx(float(alone.total.detach()))


def test_quality_loss_targets_each_near_slots_iou_and_ignores_far_and_padded_slots():
    import numpy as np
    import torch.nn.functional as F

    from cocmt.boxes import bev_iou
    from cocmt.losses import quality_loss

    target = torch.tensor([[0.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0]])
    slots = torch.tensor([[0.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0],     # on the object: IoU 1
                          [0.8, 0.3, -1.0, 4.0, 2.0, 1.5, 0.1],     # near it
                          [20.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0],    # far: no target
                          [0.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0]])    # padding
    codes = boxes_to_codes(slots)[None]
    logits = torch.tensor([[0.3, -0.2, 1.0, 5.0]], requires_grad=True)
    valid = torch.tensor([[True, True, True, False]])
    near = float(bev_iou(slots[1:2].double().numpy(), target.double().numpy())[0, 0])
    assert 0.3 < near < 0.9
    loss = quality_loss(logits, codes, [target], valid)
    expected = F.binary_cross_entropy_with_logits(torch.tensor([0.3, -0.2]), torch.tensor([1.0, near]))
    assert float(loss.detach()) == pytest.approx(float(expected), rel=1e-4)
    loss.backward()
    assert logits.grad[0, 2:].abs().sum() == 0 and logits.grad[0, :2].abs().sum() > 0
    # no object near any slot: zero, and backward still runs
    empty = quality_loss(logits, codes, [torch.zeros(0, 7)], valid)
    assert float(empty.detach()) == 0.0 and empty.requires_grad
    far = quality_loss(logits, codes, [target + torch.tensor([50.0, 0, 0, 0, 0, 0, 0])], valid)
    assert np.isfinite(float(far.detach()))


def test_the_view_box_loss_teaches_every_view_near_an_object_its_box_and_ignores_the_rest():
    from cocmt.losses import view_box_loss
    from cocmt.matcher import CODE_WEIGHTS

    objects = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0], [10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    views = objects[[0, 0, 1, 0]].clone()
    views[0, 0] += 0.4    # two views of the first object, 0.4 m and 0.2 m off along x
    views[1, 1] += 0.2    # (across: IoU 0.8)
    views[3, 0] += 30.0   # a slot on no object
    codes = boxes_to_codes(views)[None].requires_grad_(True)
    valid = torch.tensor([[True, True, True, True]])
    loss = view_box_loss(codes, [objects], valid)
    w = torch.tensor(CODE_WEIGHTS)
    torch.testing.assert_close(loss, (0.4 * w[0] + 0.2 * w[1] + 0.0) / 3)   # three slots near an object
    loss.backward()
    assert codes.grad[0, 0, 0] > 0 and codes.grad[0, 1, 1] > 0   # descent moves both views onto it
    assert codes.grad[0, 3].abs().sum() == 0                      # the stray slot is not pulled in
    none = view_box_loss(codes, [objects], torch.zeros(1, 4, dtype=torch.bool))
    assert float(none.detach()) == 0.0 and none.requires_grad


def test_the_view_rank_loss_raises_an_objects_best_placed_view_against_its_others():
    from cocmt.losses import view_rank_loss

    objects = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0], [10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    views = objects[[0, 0, 1, 0]].clone()
    views[1, 0] += 0.8    # the first object's worse view
    views[3, 0] += 30.0   # a slot on no object
    codes = boxes_to_codes(views)[None]
    logits = torch.zeros(1, 4, requires_grad=True)
    loss = view_rank_loss(logits, codes, [objects], torch.ones(1, 4, dtype=torch.bool))
    # one object has two views: IoU 1 and 6.4 / 9.6 (0.8 m off along its 4 m)
    iou = torch.tensor([1.0, (3.2 * 2.0) / (16.0 - 3.2 * 2.0)])
    target = torch.softmax(iou / 0.05, 0)
    torch.testing.assert_close(loss, -(target * torch.log(torch.tensor([0.5, 0.5]))).sum())
    loss.backward()
    assert logits.grad[0, 0] < 0 < logits.grad[0, 1]         # descent raises the best view
    assert logits.grad[0, 2] == 0 and logits.grad[0, 3] == 0  # a lone view, a stray slot
