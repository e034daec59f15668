"""The erasure code of whole messages: field arithmetic, the MDS property, and the coded
layout's sizes and budgets (its bytes against the documented table: test_layout.py)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from hypothesis import given, settings, strategies as st

from cosim import wire
from cosim.core.errors import PacketError
from cosim.wire import erasure
from cosim.wire.decoding import read_coded

from tests.cosim.wire.test_codec import make_boxes, make_queries
from tests.cosim.wire.test_layout import gf_mul


def test_the_product_table_is_the_field_of_0x11d():
    a = np.arange(256)
    reference = np.array([[gf_mul(int(x), int(y)) for y in range(256)] for x in range(256)])
    assert (erasure.PRODUCT == reference).all()
    assert (erasure.PRODUCT[a[1:], erasure.inverse(a[1:])] == 1).all()


def chunks_of(rng: np.random.Generator, data: int, parity: int, length: int = 37):
    pieces = rng.integers(0, 256, (data, length), dtype=np.uint8)
    coded = erasure.parity_chunks(pieces, parity)
    return pieces, {i: (pieces[i] if i < data else coded[i - data]) for i in range(data + parity)}


@pytest.mark.parametrize("data, parity", [(1, 1), (1, 4), (3, 3), (4, 2), (5, 1)])
def test_every_data_of_the_chunks_rebuild_the_message(data, parity):
    pieces, everything = chunks_of(np.random.default_rng(data * 10 + parity), data, parity)
    for kept in itertools.combinations(range(data + parity), data):
        got = erasure.recover({i: everything[i] for i in kept}, data, data + parity)
        assert (got == pieces).all(), kept


def test_a_large_code_rebuilds_from_random_survivors():
    rng = np.random.default_rng(7)
    pieces, everything = chunks_of(rng, 120, 135, length=64)     # 255 chunks, the most
    for _ in range(5):
        kept = rng.choice(255, 120, replace=False)
        got = erasure.recover({int(i): everything[int(i)] for i in kept}, 120, 255)
        assert (got == pieces).all()


def test_fewer_chunks_than_data_cannot_rebuild():
    _, everything = chunks_of(np.random.default_rng(1), 4, 3)
    with pytest.raises(PacketError, match="cannot rebuild"):
        erasure.recover({i: everything[i] for i in (0, 5, 6)}, 4, 7)
    with pytest.raises(ValueError, match="255"):
        erasure.parity_chunks(np.zeros((200, 8), np.uint8), 56)


@settings(max_examples=60, deadline=None)
@given(k=st.integers(0, 60), precision=st.sampled_from(["fp32", "fp16", "int8"]),
       parity=st.sampled_from([0.25, 0.5, 1.0, 1.5, 4.0]), mtu=st.integers(300, 3000),
       boxes=st.booleans(), seed=st.integers(0, 2**16))
def test_a_coded_message_decodes_exactly_when_data_chunks_arrive(k, precision, parity, mtu,
                                                                  boxes, seed):
    msg = make_boxes(k, seed=seed) if boxes else make_queries(k, 24, seed=seed)
    kind, precision, width = ("box", "fp32", 7) if boxes else ("query", precision, 24)
    shape = dict(kind=kind, precision=precision, width=width, layout="whole_message",
                 mtu_bytes=mtu, parity=parity)
    packets = wire.fragment(msg, precision, mtu_bytes=mtu, layout="whole_message",
                            message_id=seed, parity=parity)
    assert all(len(p) <= mtu for p in packets)
    assert len(packets) == wire.fragment_count(k, **shape)
    assert 8 * sum(map(len, packets)) == wire.encoded_bits(k, **shape)
    plain = wire.fragment_count(k, kind=kind, precision=precision, width=width,
                                layout="whole_message", mtu_bytes=mtu)
    data = read_coded(packets[0]).data
    assert data in (plain, plain + 1)        # a coded chunk has 6 B more of header
    assert len(packets) - data == np.ceil(parity * data - 1e-9)
    rng = np.random.default_rng(seed)
    arrived = [packets[i] for i in rng.permutation(len(packets))[:rng.integers(1, len(packets) + 1)]]
    (got,), rejected = wire.reassemble(arrived, sender=2, mtu_bytes=mtu)
    assert rejected == 0 and got.expected == len(packets)
    assert (got.packet is not None) == (len(arrived) >= data)
    if got.packet is not None:
        assert got.complete and got.k == k
        want = wire.decode(wire.encode(msg, precision))
        for name in ("boxes", "scores") + (() if boxes else ("queries",)):
            assert np.array_equal(getattr(got.packet, name), getattr(want, name))


@settings(max_examples=60, deadline=None)
@given(budget=st.floats(0, 3e6), k_max=st.integers(0, 400),
       parity=st.sampled_from([0.0, 0.5, 1.0, 3.0]),
       precisions=st.sampled_from([("fp32",), ("fp32", "fp16", "int8")]))
def test_fit_k_counts_the_parity_within_the_budget(budget, k_max, parity, precisions):
    k, precision, bits = wire.fit_k(budget, k_max, precisions=precisions,
                                    layout="whole_message", parity=parity)
    if bits == 0:
        return
    assert bits == wire.encoded_bits(k, precision=precision, layout="whole_message",
                                     parity=parity) <= budget
    more = k + 1
    if k < k_max:            # one more does not fit, or needs more chunks than the code has
        for p in precisions:
            try:
                assert wire.encoded_bits(more, precision=p, layout="whole_message",
                                         parity=parity) > budget
            except ValueError as exc:
                assert "255" in str(exc)
    mixed = wire.fit_mixed(budget, min(k_max, 64), np.arange(10), precisions=precisions,
                           layout="whole_message", parity=parity)
    assert mixed[3] <= budget


def test_parity_halves_what_a_budget_carries_at_one():
    plain = wire.fit_k(0.5e6, 1024, layout="whole_message")[0]
    coded = wire.fit_k(0.5e6, 1024, layout="whole_message", parity=1.0)[0]
    assert coded < plain / 2 + 1 and coded > plain / 2 - 2


def test_parity_is_for_whole_messages_only():
    with pytest.raises(ValueError, match="whole messages only"):
        wire.fit_k(1e6, 50, parity=0.5)
    with pytest.raises(ValueError, match="whole messages only"):
        wire.fragment(make_queries(3), parity=0.5)
    with pytest.raises(ValueError, match="parity must lie"):
        wire.encoded_bits(3, layout="whole_message", parity=-1.0)
