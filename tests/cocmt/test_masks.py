import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from cocmt.masks import attention_mask, combine_masks, proximity_mask, score_mask, validity_mask


@st.composite
def sequences(draw):
    b = draw(st.integers(1, 2))
    s = draw(st.integers(1, 12))
    seed = draw(st.integers(0, 2**31 - 1))
    g = torch.Generator().manual_seed(seed)
    valid = torch.rand(b, s, generator=g) > draw(st.floats(0.0, 1.0))
    centres = torch.randn(b, s, 3, generator=g) * draw(st.floats(0.1, 30.0))
    scores = torch.rand(b, s, generator=g)
    return valid, centres, scores


@settings(max_examples=60, deadline=None)
@given(sequences(), st.floats(0.0, 40.0), st.floats(0.0, 1.0))
def test_identity_always_allowed(seq, tau, theta):
    valid, centres, scores = seq
    m = attention_mask(valid, centres, scores, tau_m=tau, theta=theta)
    assert not m.diagonal(dim1=1, dim2=2).any()


@settings(max_examples=60, deadline=None)
@given(sequences(), st.floats(0.0, 40.0))
def test_proximity_symmetric_and_by_3d_distance(seq, tau):
    _, centres, _ = seq
    m = proximity_mask(centres, tau)
    assert torch.equal(m, m.transpose(1, 2))
    d = (centres[:, :, None] - centres[:, None]).norm(dim=-1)
    assert torch.equal(m[(d - tau).abs() > 1e-4], (d > tau)[(d - tau).abs() > 1e-4])


@settings(max_examples=60, deadline=None)
@given(sequences(), st.floats(0.0, 40.0), st.floats(0.0, 1.0))
def test_padding_and_real_queries_never_see_each_other(seq, tau, theta):
    valid, centres, scores = seq
    m = attention_mask(valid, centres, scores, tau_m=tau, theta=theta)
    cross = valid[:, :, None] != valid[:, None, :]  # one real, one padded
    assert m[cross].all()
    pad_rows = ~valid[:, :, None] & ~torch.eye(valid.shape[1], dtype=torch.bool)
    assert m[pad_rows.expand_as(m)].all()  # a padded query sees only itself


@settings(max_examples=60, deadline=None)
@given(sequences(), st.floats(0.0, 40.0), st.floats(0.0, 1.0))
def test_combination_is_and_of_allowed_or_identity(seq, tau, theta):
    valid, centres, scores = seq
    allowed = ~validity_mask(valid) & ~proximity_mask(centres, tau) & ~score_mask(scores, theta)
    allowed = allowed | torch.eye(valid.shape[1], dtype=torch.bool)
    assert torch.equal(attention_mask(valid, centres, scores, tau_m=tau, theta=theta), ~allowed)


def test_score_mask_needs_both_above_theta():
    m = score_mask(torch.tensor([[0.9, 0.2, 0.3]]), 0.2)
    assert m.tolist() == [[[False, True, False], [True, True, True], [False, True, False]]]


def test_each_mask_switches_off():
    valid = torch.tensor([[True, False]])
    centres = torch.tensor([[[0.0, 0, 0], [100.0, 0, 0]]])
    scores = torch.tensor([[0.0, 0.0]])
    none = attention_mask(valid, centres, scores, tau_m=None, theta=None, use_validity=False)
    assert not none.any()
    only_far = attention_mask(valid, centres, scores, tau_m=10.0, theta=None, use_validity=False)
    assert only_far.tolist() == [[[False, True], [True, False]]]
    assert not attention_mask(valid, centres, scores, tau_m=float("inf"), theta=None, use_validity=False).any()
    assert combine_masks(size=3, batch=2).shape == (2, 3, 3)


def test_thresholds_at_their_exact_values():
    # tau blocks only beyond it: a pair exactly tau apart (a 3-4-5 triangle) may attend
    centres = torch.tensor([[[0.0, 0.0, 0.0], [3.0, 4.0, 0.0]]])
    assert not proximity_mask(centres, 5.0).any()
    assert proximity_mask(centres, 4.999)[0, 0, 1] and proximity_mask(centres, 4.999)[0, 1, 0]
    # theta needs a score above it: a score exactly theta is not confident
    scores = torch.tensor([[0.25, 0.5]])
    assert score_mask(scores, 0.25)[0, 0, 1] and not score_mask(scores, 0.2)[0, 0, 1]


def test_isolated_blocks_every_pair_but_each_query_itself():
    valid = torch.tensor([[True, True, False, True]])
    centres = torch.zeros(1, 4, 3)                     # all near each other
    scores = torch.ones(1, 4)                          # all confident
    open_ = attention_mask(valid, centres, scores)
    assert not open_[0, 0, 1]                          # the other masks let 0 and 1 meet
    blocked = attention_mask(valid, centres, scores, isolated=True)
    assert torch.equal(blocked[0], ~torch.eye(4, dtype=torch.bool))
