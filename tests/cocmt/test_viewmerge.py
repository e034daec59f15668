import math

import torch

from cocmt.heads import boxes_to_codes, codes_to_boxes
from cocmt.viewmerge import SELF_BIAS_INIT, ViewMerge

WIDTH = 16


def merge(radius_m: float = 2.0, self_bias: float = SELF_BIAS_INIT) -> ViewMerge:
    m = ViewMerge(width=WIDTH, hidden=8, radius_m=radius_m, range_xy_m=50.0)
    m.reset_extra_parameters(torch.Generator().manual_seed(0))
    with torch.no_grad():
        m.self_bias.fill_(self_bias)
    return m


def views(boxes: list[list[float]], valid: list[bool] | None = None):
    b = torch.tensor([boxes], dtype=torch.float32)
    n = b.shape[1]
    g = torch.Generator().manual_seed(1)
    valid = torch.ones(1, n, dtype=torch.bool) if valid is None else torch.tensor([valid])
    return (torch.randn(1, n, WIDTH, generator=g), boxes_to_codes(b), torch.rand(1, n, generator=g),
            torch.rand(1, n, generator=g) * 40, valid)


def test_a_slot_with_no_view_within_the_radius_keeps_its_own_box_whatever_the_weights():
    m = merge()
    with torch.no_grad():
        m.out.weight.normal_()   # any trained pairwise term
    features, codes, scores, far, valid = views([[0, 0, 0, 4, 2, 1.5, 0.3], [5, 0, 0, 4, 2, 1.5, 1.0]])
    merged, weights = m(features, codes, scores, far, valid)
    torch.testing.assert_close(weights[0], torch.eye(2))
    torch.testing.assert_close(codes_to_boxes(merged), codes_to_boxes(codes))


def test_equal_weights_average_the_views_centres_and_sizes_and_fold_opposite_headings():
    m = merge(self_bias=0.0)   # zero pairwise term, zero self bias: a plain mean of the views
    a = [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3]
    b = [1.0, 0.4, 0.2, 4.4, 1.8, 1.6, 0.3 + math.pi + 0.2]   # the same car seen the other way round
    features, codes, scores, far, valid = views([a, b])
    merged, weights = m(features, codes, scores, far, valid)
    torch.testing.assert_close(weights[0], torch.full((2, 2), 0.5))
    out = codes_to_boxes(merged.detach())[0].double()
    torch.testing.assert_close(out[0, :3], torch.tensor([0.5, 0.2, 0.1], dtype=torch.float64), atol=1e-5, rtol=0)
    torch.testing.assert_close(out[0, 3:6], torch.tensor([math.sqrt(4 * 4.4), math.sqrt(2 * 1.8),
                                                          math.sqrt(1.5 * 1.6)], dtype=torch.float64),
                               atol=1e-5, rtol=0)   # log sizes averaged: geometric means
    assert abs(math.remainder(float(out[0, 6]) - 0.4, 2 * math.pi)) < 1e-5   # a 0.1 turn, not pi / 2
    assert abs(math.remainder(float(out[1, 6]) - (0.4 + math.pi), 2 * math.pi)) < 1e-5   # keeps its heading


def test_padding_and_far_slots_get_no_weight_and_the_start_keeps_most_of_a_slots_own_box():
    m = merge()
    box = [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]
    features, codes, scores, far, valid = views([box, [0.5, 0, 0, 4, 2, 1.5, 0], [0.2, 0, 0, 4, 2, 1.5, 0]],
                                                valid=[True, True, False])
    _, weights = m(features, codes, scores, far, valid)
    assert weights[0, 0, 2] == 0 and weights[0, 1, 2] == 0
    expected = math.exp(SELF_BIAS_INIT) / (math.exp(SELF_BIAS_INIT) + 1)
    torch.testing.assert_close(weights[0, 0, :2], torch.tensor([expected, 1 - expected]))


def test_its_loss_trains_the_weights_and_never_reaches_the_sent_boxes():
    m = merge(self_bias=0.0)
    features, codes, scores, far, valid = views([[0, 0, 0, 4, 2, 1.5, 0], [1.0, 0, 0, 4, 2, 1.5, 0]])
    codes.requires_grad_(True)
    features.requires_grad_(True)
    merged, _ = m(features, codes, scores, far, valid)
    (merged[0, 0, 0] - 1.0).abs().backward()   # the truth sits on the second view
    assert codes.grad is None or codes.grad.abs().sum() == 0
    assert m.self_bias.grad > 0   # less of its own box
    assert m.out.weight.grad.abs().sum() > 0   # the pairwise term trains from its zero start


def test_views_sent_below_the_minimum_score_are_never_read():
    m = ViewMerge(width=WIDTH, hidden=8, radius_m=2.0, range_xy_m=50.0, min_score=0.5)
    m.reset_extra_parameters(torch.Generator().manual_seed(0))
    features, codes, _, far, valid = views([[0, 0, 0, 4, 2, 1.5, 0], [0.3, 0, 0, 4, 2, 1.5, 0],
                                            [0.6, 0, 0, 4, 2, 1.5, 0]])
    scores = torch.tensor([[0.9, 0.2, 0.7]])
    _, weights = m(features, codes, scores, far, valid)
    assert (weights[0, [0, 2], 1] == 0).all() and weights[0, 1, 1] > 0   # read by none but itself
    assert (weights[0, 1, [0, 2]] > 0).all()                            # while it reads the sure ones


def test_a_box_across_the_slots_heading_is_not_one_of_its_views():
    m = merge(self_bias=0.0)
    features, codes, scores, far, valid = views([[0, 0, 0, 4, 2, 1.5, 0.0], [0.5, 0, 0, 4, 2, 1.5, 1.2],
                                                 [0.3, 0, 0, 4, 2, 1.5, math.pi - 0.1]])
    _, weights = m(features, codes, scores, far, valid)
    assert weights[0, 0, 1] == 0 and weights[0, 1, 0] == 0   # 1.2 rad apart: another car
    torch.testing.assert_close(weights[0, 0, [0, 2]], torch.tensor([0.5, 0.5]))   # 0.1 rad modulo pi
