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


# ---------------------------------------------------------------- the masks' wiring
# Inputs that differ only in the quantity a mask reads: an EQFormer that drops the mask,
# or builds it from another threshold than its config's, gives outputs that change where
# they must not, or stay where they must change. Attention over a blocked key adds an
# exact 0, so "unchanged" is bit for bit.

S = 4   # one sequence of 4 real queries, all within a metre of each other


def near_inputs(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(1, S, D, generator=g)
    ref = torch.rand(1, S, 3, generator=g)
    valid = torch.ones(1, S, dtype=torch.bool)
    centres = torch.rand(1, S, 3, generator=g) * 0.5
    scores = torch.full((1, S), 0.9)
    return x, ref, valid, centres, scores


def run(net, x, ref, valid, centres, scores):
    with torch.no_grad():
        return net(x, ref, valid, centres, scores)


def test_a_score_crossing_the_configured_threshold_changes_what_the_others_fuse():
    x, ref, valid, centres, scores = near_inputs()
    above, below = scores.clone(), scores.clone()
    above[0, 3], below[0, 3] = 0.55, 0.45                   # either side of theta = 0.5
    net = eqformer(score_threshold=0.5)
    a, b = run(net, x, ref, valid, centres, above), run(net, x, ref, valid, centres, below)
    assert not a.blocked[0, :3, 3].any() and b.blocked[0, :3, 3].all() and b.blocked[0, 3, :3].all()
    for i in range(3):                                      # every query that attended to it
        assert not torch.allclose(a.layer_codes[:, 0, i], b.layer_codes[:, 0, i])
    # Under theta = 0.4 both scores are confident; without the score mask no score counts.
    for net in (eqformer(score_threshold=0.4), eqformer(score_threshold=0.5, use_score_mask=False)):
        a, b = run(net, x, ref, valid, centres, above), run(net, x, ref, valid, centres, below)
        assert not a.blocked.any() and not b.blocked.any()
        assert torch.equal(a.layer_codes, b.layer_codes)
        assert torch.equal(a.layer_logits, b.layer_logits)


def test_an_unconfident_query_gets_exactly_zero_weight_and_sees_only_itself():
    x, ref, valid, centres, scores = near_inputs(1)
    scores[0, 2] = 0.1                                      # below the default theta = 0.2
    y = x.clone()
    y[0, 2] = torch.randn(D, generator=torch.Generator().manual_seed(9)) * 20
    net = eqformer()
    a, b = run(net, x, ref, valid, centres, scores), run(net, y, ref, valid, centres, scores)
    others = [0, 1, 3]
    assert torch.equal(a.layer_codes[:, 0, others], b.layer_codes[:, 0, others])
    z = x.clone()
    z[0, others] += 3.0                                     # nor does it see the others
    c = run(net, z, ref, valid, centres, scores)
    assert torch.equal(a.layer_codes[:, 0, 2], c.layer_codes[:, 0, 2])


def test_the_configured_proximity_decides_which_pairs_are_blocked():
    x, ref, valid, centres, scores = near_inputs(2)
    centres[0, 3] = torch.tensor([7.0, 0.0, 0.0])          # 6.5..7.6 m from the others
    y = x.clone()
    y[0, 3] += 4.0
    for tau_m, blocked in ((5.0, True), (9.0, False)):
        net = eqformer(proximity_m=tau_m)
        a, b = run(net, x, ref, valid, centres, scores), run(net, y, ref, valid, centres, scores)
        assert a.blocked[0, :3, 3].tolist() == [blocked] * 3
        assert a.blocked[0, 3, :3].tolist() == [blocked] * 3
        assert not a.blocked[0, :3, :3].any()
        assert torch.equal(a.layer_codes[:, 0, :3], b.layer_codes[:, 0, :3]) == blocked
    net = eqformer(proximity_m=5.0, use_proximity_mask=False)
    a, b = run(net, x, ref, valid, centres, scores), run(net, y, ref, valid, centres, scores)
    assert not a.blocked.any()
    assert not torch.allclose(a.layer_codes[:, 0, :3], b.layer_codes[:, 0, :3])


def test_without_the_validity_mask_padded_content_reaches_real_queries():
    x, ref, valid, centres, scores = inputs(3)
    scores = torch.full_like(scores, 0.9)                   # the score mask blocks none
    centres = torch.zeros_like(centres)                     # nor does proximity
    y = x.clone()
    y[~valid] += 5.0
    on, off = eqformer(), eqformer(use_validity_mask=False)
    a, b = run(on, x, ref, valid, centres, scores), run(on, y, ref, valid, centres, scores)
    assert torch.equal(a.layer_codes[:, valid], b.layer_codes[:, valid])
    a, b = run(off, x, ref, valid, centres, scores), run(off, y, ref, valid, centres, scores)
    assert not a.blocked.any()
    assert not torch.allclose(a.layer_codes[:, valid], b.layer_codes[:, valid])
