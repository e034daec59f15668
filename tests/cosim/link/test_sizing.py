"""Message sizing: airtime <-> payload, the fixed budget, the fair share of the air, and
ETSI's LIMERIC duty cycle."""

from __future__ import annotations

import math

import pytest

from hypothesis import given, strategies as st

from cosim.core.config import ChannelConfig, DccConfig, SizingConfig
from cosim.link.medium import SLOT_S, Medium
from cosim.link.sizing import (FairShare, Fixed, Limeric, airtime_of_bits, bits_for_airtime,
                               build_sizing)

MEDIUM = Medium()                      # 6 Mbps, EDCA AC_BE, ITS-G5 headers
MTU_BITS = 1398 * 8.0
ACCESS_S = MEDIUM.aifs_s + 7.5 * SLOT_S          # AC_BE: AIFS + CWmin 15 / 2 slots


@given(allowance_ms=st.floats(0.0, 200.0))
def test_bits_for_airtime_is_the_largest_message_that_fits(allowance_ms):
    allowance = allowance_ms / 1e3
    bits = bits_for_airtime(allowance, MEDIUM, MTU_BITS, ACCESS_S)
    assert bits >= 0 and bits % 1 == 0
    if bits:
        assert airtime_of_bits(bits, MEDIUM, MTU_BITS, ACCESS_S) <= allowance + 1e-12
    # one OFDM symbol's worth more (48 bits at 6 Mbps) no longer fits, unless a whole
    # fragment's room is left unused because the next one needs its own access and PLCP
    more = airtime_of_bits(bits + 48, MEDIUM, MTU_BITS, ACCESS_S)
    assert more > allowance or bits % MTU_BITS == 0


def test_a_fragment_by_hand():
    # 1,398 B + 169 B of headers at 6 Mbps: ceil((16 + 12,536 + 6) / 48) = 262 symbols
    each = 40e-6 + 262 * 8e-6 + ACCESS_S
    assert airtime_of_bits(MTU_BITS, MEDIUM, MTU_BITS, ACCESS_S) == pytest.approx(each)
    assert bits_for_airtime(each, MEDIUM, MTU_BITS, ACCESS_S) == MTU_BITS
    assert bits_for_airtime(each - 1e-6, MEDIUM, MTU_BITS, ACCESS_S) < MTU_BITS


def fair(**kw) -> FairShare:
    return FairShare(MEDIUM, MTU_BITS, air_s=0.078, window_s=0.1, **kw)


@given(budget=st.floats(0, 5e6), neighbours=st.integers(1, 12), cbr=st.floats(0, 1),
       heard=st.lists(st.floats(0, 0.05), max_size=8), policy=st.sampled_from(["fair", "dcc"]))
def test_sizing_never_exceeds_the_budget(budget, neighbours, cbr, heard, policy):
    sizing = fair() if policy == "fair" else Limeric(MEDIUM, MTU_BITS, 0.1)
    for _ in range(3):
        assert 0 <= sizing.budget_bits(7, budget, neighbours=neighbours) <= budget
        sizing.observe(cbr=cbr, senders={i: a for i, a in enumerate(heard)})


def test_one_sender_on_an_idle_medium_sends_what_fixed_sizing_sends():
    for budget in (0.02e6, 0.1e6, 0.25e6):
        assert fair().budget_bits(1, budget, neighbours=1) == Fixed().budget_bits(
            1, budget, neighbours=1) == budget
    # and the air caps a budget it cannot carry: 78 ms x 0.8 at 6 Mbps holds 26 whole
    # fragments of 2,331 us (air, AIFS and a mean backoff) and part of a 27th
    capped = fair().budget_bits(1, 10e6, neighbours=1)
    assert capped == bits_for_airtime(0.078 * 0.8, MEDIUM, MTU_BITS, ACCESS_S)
    assert MEDIUM.mean_access_s == pytest.approx(ACCESS_S)
    assert 26 * MTU_BITS < capped < 27 * MTU_BITS


def test_the_share_shrinks_with_senders_heard_and_with_other_traffic():
    one = fair()
    alone = one.budget_bits(1, 10e6, neighbours=1)
    four = fair().budget_bits(1, 10e6, neighbours=4)
    assert four < alone / 3
    heard = fair()
    heard.observe(cbr=0.6, senders={1: 0.02, 2: 0.02, 3: 0.02, 4: 0.0})   # 4 senders heard
    assert heard.budget_bits(1, 10e6, neighbours=1) == pytest.approx(four, abs=MTU_BITS)
    busy = fair()
    busy.observe(cbr=0.5, senders={1: 0.01})          # 40 ms of other traffic per 100 ms
    quiet = fair()
    quiet.observe(cbr=0.1, senders={1: 0.01})
    assert busy.budget_bits(1, 10e6, neighbours=1) < quiet.budget_bits(1, 10e6, neighbours=1)
    saturated = fair()
    saturated.observe(cbr=1.0, senders={1: 0.001})
    assert saturated.budget_bits(1, 10e6, neighbours=1) == 0


def test_a_silent_frame_leaves_the_share_to_the_beaconed_neighbours():
    four = fair().budget_bits(1, 10e6, neighbours=4)
    silent = fair()
    silent.observe(cbr=0.0, senders={})        # nobody sent: not a sign of being alone
    assert silent.budget_bits(1, 10e6, neighbours=4) == four
    assert silent.budget_bits(1, 10e6, neighbours=1) == fair().budget_bits(1, 10e6,
                                                                           neighbours=1)


def test_limeric_starts_at_its_cap_and_steps_toward_the_target_every_200_ms():
    dcc = Limeric(MEDIUM, MTU_BITS, 0.1)
    cap = dcc.budget_bits(3, 10e6, neighbours=4)
    assert cap == bits_for_airtime(0.003, MEDIUM, MTU_BITS, ACCESS_S)
    assert 0 < cap < 2 * MTU_BITS                      # ~18 kbit of air per 100 ms
    dcc.observe(cbr=0.9, senders={})
    assert dcc.delta[3] == 0.03                        # 100 ms: no update yet
    dcc.observe(cbr=0.9, senders={})
    # (1 - 0.016) x 0.03 + max(-0.00025, 0.0012 x (0.68 - 0.9)) = 0.02952 - 0.00025
    assert dcc.delta[3] == pytest.approx(0.984 * 0.03 - 0.00025)
    for _ in range(400):
        dcc.observe(cbr=0.9, senders={})
    assert dcc.delta[3] == pytest.approx(0.0006)       # held at delta_min
    assert dcc.budget_bits(3, 10e6, neighbours=4) < cap
    idle = Limeric(MEDIUM, MTU_BITS, 0.1, delta_max=0.5)
    idle.budget_bits(3, 10e6, neighbours=1)
    for _ in range(4000):
        idle.observe(cbr=0.0, senders={})
    # fixed point of delta = 0.984 delta + 0.0005: 0.03125, below the raised cap
    assert idle.delta[3] == pytest.approx(0.0005 / 0.016, rel=1e-3)


def test_build_sizing_reads_the_config():
    assert isinstance(build_sizing(ChannelConfig(), MEDIUM, 0.1), FairShare)   # the default
    assert isinstance(build_sizing(ChannelConfig(sizing=SizingConfig(policy="fixed")),
                                   MEDIUM, 0.1), Fixed)
    share = build_sizing(ChannelConfig(sizing=SizingConfig(policy="fair_share",
                                                          utilisation=0.7)), MEDIUM, 0.1)
    # 100 ms deadline - 10 ms fixed latency - 2.372 x 5 ms of jitter
    assert isinstance(share, FairShare) and share.air_s == pytest.approx(0.1 - 0.01 - 0.01186)
    assert share.utilisation == 0.7
    dcc = build_sizing(ChannelConfig(sizing=SizingConfig(policy="dcc",
                                                        dcc=DccConfig(delta_max=0.2))),
                       MEDIUM, 0.1)
    assert isinstance(dcc, Limeric) and dcc.delta_max == 0.2 and math.isclose(dcc.alpha, 0.016)
