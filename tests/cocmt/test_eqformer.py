import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from cocmt.config import ModelConfig
from cocmt.fusion import build_eqformer
from cocmt.init import seeded_build

CFG = ModelConfig.tiny()
L, N, D = 3, 4, CFG.width


def eqformer(**overrides):
    return seeded_build(lambda: build_eqformer(ModelConfig.tiny(**overrides)), 0).eval()


def inputs(seed: int):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(1, L * N, D, generator=g)
    centres = torch.randn(1, L * N, 3, generator=g) * 6
    ref = torch.rand(1, L * N, 3, generator=g)
    scores = torch.rand(1, L * N, generator=g)
    valid = torch.rand(1, L * N, generator=g) > 0.3
    return x, ref, valid, centres, scores


def test_shapes_every_layer_has_a_co_head_and_backward():
    net = eqformer().train()
    x, ref, valid, centres, scores = inputs(0)
    x.requires_grad_(True)
    out = net(x, ref, valid, centres, scores)
    layers = CFG.eqformer_layers
    assert out.layer_features.shape == (layers, 1, L * N, D)
    assert out.layer_codes.shape == (layers, 1, L * N, 8) and out.layer_logits.shape == (layers, 1, L * N, CFG.num_logits)
    assert out.blocked.shape == (1, L * N, L * N)
    (out.layer_codes.sum() + out.layer_logits.sum()).backward()
    assert x.grad.abs().sum() > 0


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10_000), st.permutations(list(range(L))))
def test_reordering_agents_only_permutes_outputs(seed, order):
    net = eqformer()
    x, ref, valid, centres, scores = inputs(seed)
    perm = torch.cat([torch.arange(a * N, (a + 1) * N) for a in order])
    with torch.no_grad():
        a = net(x, ref, valid, centres, scores)
        b = net(x[:, perm], ref[:, perm], valid[:, perm], centres[:, perm], scores[:, perm])
    torch.testing.assert_close(b.layer_codes, a.layer_codes[:, :, perm], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(b.layer_logits, a.layer_logits[:, :, perm], atol=1e-5, rtol=1e-5)


def test_padded_content_never_reaches_real_queries():
    net = eqformer()
    x, ref, valid, centres, scores = inputs(3)
    assert valid.any() and (~valid).any()
    y = x.clone()
    y[~valid] = torch.randn(int((~valid).sum()), D) * 50
    with torch.no_grad():
        a, b = net(x, ref, valid, centres, scores), net(y, ref, valid, centres, scores)
    torch.testing.assert_close(a.layer_codes[:, valid], b.layer_codes[:, valid])


def test_far_queries_do_not_interact_but_near_ones_do():
    net = eqformer()
    x, ref, _, _, _ = inputs(4)
    valid = torch.ones(1, L * N, dtype=torch.bool)
    scores = torch.full((1, L * N), 0.9)
    centres = torch.zeros(1, L * N, 3)
    centres[0, 1:, 0] = 100.0 + 50.0 * torch.arange(L * N - 1)  # query 0 alone within 10 m
    y = x.clone()
    y[0, 1:] += 5.0
    with torch.no_grad():
        a, b = net(x, ref, valid, centres, scores), net(y, ref, valid, centres, scores)
    torch.testing.assert_close(a.layer_codes[:, 0, 0], b.layer_codes[:, 0, 0])
    centres[0, 1] = 0.5  # now query 1 is near query 0
    with torch.no_grad():
        a, b = net(x, ref, valid, centres, scores), net(y, ref, valid, centres, scores)
    assert not torch.allclose(a.layer_codes[:, 0, 0], b.layer_codes[:, 0, 0])
