import math

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from cocmt.heads import DetectionHead, boxes_to_codes, codes_to_boxes, foreground_scores
from cocmt.init import initialise

finite = st.floats(-50, 50, allow_nan=False)
size = st.floats(0.1, 20, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(st.tuples(finite, finite, finite, size, size, size, st.floats(-math.pi + 1e-3, math.pi)))
def test_box_code_round_trip(box):
    b = torch.tensor([box], dtype=torch.float64)
    back = codes_to_boxes(boxes_to_codes(b))
    np.testing.assert_allclose(back.numpy(), b.numpy(), rtol=1e-9, atol=1e-9)


def head(softmax: bool) -> DetectionHead:
    h = DetectionHead(width=16, hidden=8, num_logits=2 if softmax else 1, range_xy_m=10.0,
                      z_min_m=-3.0, z_max_m=1.0, softmax=softmax)
    initialise(h, torch.Generator().manual_seed(0))
    return h


def test_zero_deltas_put_centre_on_reference_and_centres_stay_in_range():
    h = head(True)
    for m in (h.center, h.height):
        torch.nn.init.zeros_(m[-1].weight)
    ref = torch.tensor([[[0.5, 0.25, 0.75]]])
    codes, logits = h(torch.randn(1, 1, 16), ref)
    torch.testing.assert_close(codes[0, 0, :3], torch.tensor([0.0, -5.0, 0.0]))
    h2 = head(True)
    codes, _ = h2(torch.randn(3, 50, 16) * 100, torch.rand(3, 50, 3))
    assert codes[..., :2].abs().max() <= 10.0 and codes[..., 2].min() >= -3.0 and codes[..., 2].max() <= 1.0


def test_class_bias_gives_prior_probability_one_tenth():
    for softmax in (True, False):
        h = head(softmax)
        torch.nn.init.zeros_(h.cls[-1].weight)
        _, logits = h(torch.randn(1, 4, 16), torch.rand(1, 4, 3))
        p = foreground_scores(logits, "softmax" if softmax else "focal")
        torch.testing.assert_close(p, torch.full((1, 4), 0.1), atol=2e-3, rtol=0)


def test_head_backward():
    h = head(False)
    x = torch.randn(2, 3, 16, requires_grad=True)
    codes, logits = h(x, torch.rand(2, 3, 3))
    assert codes.shape == (2, 3, 8) and logits.shape == (2, 3, 1)
    (codes.sum() + logits.sum()).backward()
    assert x.grad.abs().sum() > 0


def test_with_zero_residuals_a_prior_passes_through_and_residuals_add_to_it():
    h = head(False)
    h.zero_residuals()
    x, ref = torch.randn(2, 5, 16), torch.rand(2, 5, 3)
    prior_codes, prior_logits = torch.randn(2, 5, 8), torch.randn(2, 5, 1)
    codes, logits = h(x, ref, prior_codes, prior_logits)
    torch.testing.assert_close(codes[..., 3:], prior_codes[..., 3:])    # sizes and rotation
    torch.testing.assert_close(logits, prior_logits)
    plain, plain_logits = h(x, ref)
    torch.testing.assert_close(codes[..., :3], plain[..., :3])          # the reference places it
    torch.nn.init.normal_(h.size[-1].weight, generator=torch.Generator().manual_seed(1))
    moved, _ = h(x, ref, prior_codes, prior_logits)
    torch.testing.assert_close(moved[..., 3:6] - prior_codes[..., 3:6], h(x, ref)[0][..., 3:6])
