import numpy as np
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
    assert not torch.equal(a.reference, c.reference)
    assert (a.reference >= 0).all() and (a.reference <= 1).all()


def test_batched_equals_one_by_one_in_eval_mode_including_empty_cloud():
    det = build_detector(CFG, 0).eval()
    cs = clouds(2) + [np.zeros((0, 4), np.float32)]
    with torch.no_grad():
        batched = det(cs)
        for i, c in enumerate(cs):
            single = det([c])
            torch.testing.assert_close(batched.layer_codes[:, i], single.layer_codes[:, 0], atol=1e-4, rtol=1e-4)
            torch.testing.assert_close(batched.scores[i], single.scores[0], atol=1e-5, rtol=1e-4)


def test_forward_backward_reaches_every_stage():
    det = build_detector(CFG, 0).train()
    out = det(clouds(2))
    (out.layer_codes.sum() + out.layer_logits.sum()).backward()
    for name in ("reference", "pillars.linear.weight", "backbone.neck.0.weight"):
        p = dict(det.named_parameters())[name]
        assert p.grad is not None and p.grad.abs().sum() > 0, name
