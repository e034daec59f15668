import numpy as np
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from cocmt.init import initialise
from cocmt.mln import MotionLayerNorm, pose_encoding


def transform(yaw: float, x: float, y: float) -> torch.Tensor:
    c, s = np.cos(yaw), np.sin(yaw)
    return torch.tensor([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float32)


def mln() -> MotionLayerNorm:
    m = MotionLayerNorm(width=32, frequencies=6)
    initialise(m, torch.Generator().manual_seed(0))
    return m


def test_encoding_is_144_wide_for_six_frequencies():
    assert pose_encoding(torch.eye(4)[None], 6).shape == (1, 144)


@settings(max_examples=25, deadline=None)
@given(st.floats(-3.1, 3.1), st.floats(-70, 70), st.floats(-70, 70))
def test_starts_as_plain_layer_norm_for_any_pose(yaw, x, y):
    m = mln()
    q = torch.randn(2, 5, 32)
    t = transform(yaw, x, y).expand(2, 4, 4)
    torch.testing.assert_close(m(q, t), F.layer_norm(q, (32,)), atol=1e-5, rtol=1e-5)


def test_learns_to_use_the_pose():
    m = mln()
    q = torch.randn(2, 5, 32)
    t = torch.stack([transform(0.3, 10, 0), transform(-1.0, 0, 20)])
    out = m(q, t)
    out.square().sum().backward()
    assert m.gamma.weight.grad.abs().sum() > 0 and m.beta.weight.grad.abs().sum() > 0
    torch.nn.init.normal_(m.gamma.weight, std=0.1, generator=torch.Generator().manual_seed(1))
    a = m(q[:1], t[:1])
    b = m(q[:1], t[1:])
    assert not torch.allclose(a, b)


def trained_mln() -> MotionLayerNorm:
    """An MLN whose gamma and beta read the pose, as after training."""
    m = mln()
    g = torch.Generator().manual_seed(3)
    torch.nn.init.normal_(m.gamma.weight, std=0.1, generator=g)
    torch.nn.init.normal_(m.beta.weight, std=0.1, generator=g)
    return m.eval()


def test_each_query_is_aligned_on_its_own_and_only_its_pose_counts():
    m = trained_mln()
    g = torch.Generator().manual_seed(4)
    q = torch.randn(2, 5, 32, generator=g)
    t = torch.stack([transform(0.3, 10, 0), transform(0.3, 10, 0)])   # two agents, one pose
    order = torch.randperm(5, generator=g)
    with torch.no_grad():
        out = m(q, t)
        reordered = m(q[:, order], t)
        rescaled = m(3.0 * q + 2.0, t)      # layer norm first: scale and offset do not count
        same_pose = m(q[1:], t[:1])
    torch.testing.assert_close(reordered, out[:, order])
    torch.testing.assert_close(rescaled, out, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(same_pose, out[1:])    # the agent's index plays no part


def test_an_age_input_starts_at_zero_and_then_moves_only_aged_agents():
    plain, timed = mln(), MotionLayerNorm(width=32, frequencies=6, time=True)
    initialise(timed, torch.Generator().manual_seed(0))
    timed.load_state_dict(plain.state_dict(), strict=False)
    g = torch.Generator().manual_seed(5)
    torch.nn.init.normal_(plain.gamma.weight, std=0.1, generator=g)
    timed.gamma.load_state_dict(plain.gamma.state_dict())
    q = torch.randn(2, 5, 32, generator=g)
    t = torch.stack([transform(0.3, 10, 0), transform(-1.0, 0, 20)])
    ages = torch.tensor([0.0, 0.25])
    with torch.no_grad():
        torch.testing.assert_close(timed(q, t, age_s=ages), plain(q, t))   # zero at the start
        torch.nn.init.normal_(timed.time.weight, std=0.5, generator=g)
        moved = timed(q, t, age_s=ages)
        fresh = timed(q, t, age_s=torch.zeros(2))
        unaged = timed(q, t)                                            # None reads as age 0
    torch.testing.assert_close(unaged, fresh)
    assert not torch.allclose(moved[1], fresh[1])                       # the aged agent moves
    # age 0 still feeds the encoding's cosines, so agent 0 keeps its own value either way
    torch.testing.assert_close(moved[0], fresh[0])
