import numpy as np
import pytest
import torch

from cocmt.config import ModelConfig
from cocmt.detector import build_detector

CFG = ModelConfig.tiny()


def clouds(n: int, points: int = 300, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    lo, hi = np.array([-12.0, -12.0, -2.5, 0.0]), np.array([12.0, 12.0, 0.5, 1.0])
    return [(rng.random((points, 4)) * (hi - lo) + lo).astype(np.float32) for _ in range(n)]


def test_output_shapes_and_last_layer_fields():
    det = build_detector(CFG, 0).eval()
    out = det(clouds(3))
    L, Q = CFG.decoder_layers, CFG.num_queries
    assert out.layer_codes.shape == (L, 3, Q, 8) and out.layer_logits.shape == (L, 3, Q, CFG.num_logits)
    assert out.queries.shape == (3, Q, CFG.width) and out.centres.shape == (3, Q, 3)
    assert out.scores.shape == (3, Q) and out.batch_size == 3
    torch.testing.assert_close(out.centres, out.layer_codes[-1, ..., :3])
    assert ((out.scores > 0) & (out.scores < 1)).all()


def test_same_seed_same_model_other_seed_other_model():
    a, b, c = build_detector(CFG, 7), build_detector(CFG, 7), build_detector(CFG, 8)
    for (na, pa), (_, pb), (_, pc) in zip(a.named_parameters(), b.named_parameters(), c.named_parameters()):
        assert torch.equal(pa, pb), na
    assert not torch.equal(a.pillars.linear.weight, c.pillars.linear.weight)
    learned = build_detector(ModelConfig.tiny(query_init="learned"), 7)
    assert (learned.reference >= 0).all() and (learned.reference <= 1).all()


def _refined_detector():
    """A detector with the point refinement, its residuals non-zero so the points act."""
    det = build_detector(ModelConfig.tiny(refine_points=16), 0).eval()
    with torch.no_grad():
        for p in [*det.refiner.update[-1].parameters(), *det.refiner.residual[-1].parameters()]:
            p.normal_(0.0, 0.1, generator=torch.Generator().manual_seed(2))
    return det


@pytest.mark.parametrize("make", [lambda: build_detector(CFG, 0).eval(), _refined_detector],
                         ids=["decoder", "refined"])
def test_batched_equals_one_by_one_in_eval_mode_including_empty_cloud(make):
    det = make()
    cs = clouds(2) + [np.zeros((0, 4), np.float32)]
    with torch.no_grad():
        batched = det(cs)
        for i, c in enumerate(cs):
            single = det([c])
            torch.testing.assert_close(batched.layer_codes[:, i], single.layer_codes[:, 0], atol=1e-4, rtol=1e-4)
            torch.testing.assert_close(batched.scores[i], single.scores[0], atol=1e-5, rtol=1e-4)
            torch.testing.assert_close(batched.queries[i], single.queries[0], atol=1e-4, rtol=1e-4)
    if det.refiner is not None:  # the residual acts
        assert not torch.allclose(batched.layer_codes[-1], batched.layer_codes[-2])


def test_forward_backward_reaches_every_stage():
    det = build_detector(CFG, 0).train()
    out = det(clouds(2))
    (out.layer_codes.sum() + out.layer_logits.sum() + out.heatmap.sum() + out.dense_codes.sum()).backward()
    for name in ("centre.heat.0.weight", "pillars.linear.weight", "backbone.neck.0.weight"):
        p = dict(det.named_parameters())[name]
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_queries_start_on_the_dense_boxes_of_the_hottest_tokens():
    """At initialisation the decoder heads add no offset, so every query's centre is the
    regressed centre of the token it was picked from, and those are the Q hottest tokens."""
    det = build_detector(CFG, 0).eval()
    with torch.no_grad():
        det.centre.box[-1].bias[:2] = torch.tensor([0.3, -0.2])  # offsets of 0.3 / -0.2 cells
        out = det(clouds(1))
    dense = out.dense_codes[0].reshape(-1, 8)
    centres = out.layer_codes[0, 0, :, :2]
    distance = torch.cdist(centres, dense[:, :2])  # (Q, T)
    token = distance.argmin(1)
    assert distance.min(1).values.max() < 0.01  # sigmoid round trip in float32; cells are 3.2 m
    assert token.unique().numel() == CFG.num_queries
    heat = out.heatmap[0].reshape(-1)
    assert set(token.tolist()) == set(heat.argsort(descending=True)[:CFG.num_queries].tolist())
    cell = 2 * CFG.range_xy_m / CFG.token_grid_size
    offset = (dense[:, :2] - det.centre.cell_xy.reshape(-1, 2)) / cell
    torch.testing.assert_close(offset, torch.tensor([0.3, -0.2]).expand_as(offset))

