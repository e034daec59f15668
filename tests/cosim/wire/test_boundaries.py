"""The wire's boundaries, hit exactly: a budget equal to an encoded size (and one bit
below it), fragments and chunks that fill the MTU to the byte (and an MTU one byte
short), the reassembler's MTU check at the MTU and one byte over.

Random budgets and MTUs land on these edges almost never, so each is built here from
the documented sizes: a record is 88 B of overhead plus its items, a compact
fragment 31 B plus its items, a chunk 10 B plus its share of the record.
"""

from __future__ import annotations

import numpy as np
import pytest

from cosim import wire
from cosim.core.errors import PacketError
from cosim.wire import BoxPacket, QueryPacket, Reassembler
from cosim.scene.world import pose_matrix

WIDTH = 16
LAYOUTS = ["per_fragment", "whole_message", "message"]
KINDS = [("query", "fp32"), ("query", "fp16"), ("query", "int8"), ("query_centre", "fp32"),
         ("query_centre", "fp16"), ("query_centre", "int8"), ("box", "fp32")]
RECORD_OVERHEAD, FRAGMENT_OVERHEAD, CHUNK_HEADER = 88, 31, 10


def item_size(kind: str, precision: str) -> int:
    """Bytes of one item, from the documented column blocks."""
    if kind == "box":
        return 4 * 8
    floats = (4 if kind == "query_centre" else 8) + (precision == "int8")
    return 4 * floats + WIDTH * {"fp32": 4, "fp16": 2, "int8": 1}[precision]


def message(kind: str, k: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    boxes = np.c_[rng.uniform(-30, 30, (k, 3)), rng.uniform(1, 5, (k, 3)),
                  rng.uniform(-3, 3, k)].astype(np.float32)
    scores = rng.random(k).astype(np.float32)
    pose = pose_matrix(12.0, -7.0, 1.5, 0.4)
    if kind == "box":
        return BoxPacket(2, 5, 1.5, pose, boxes, scores)
    if kind == "query_centre":
        boxes = boxes[:, :3].copy()
    return QueryPacket(2, 5, 1.5, pose, rng.standard_normal((k, WIDTH)).astype(np.float32),
                       boxes, scores)


# ---------------------------------------------------------------- a budget equal to a size


def sizes(kind: str, precision: str, layout: str, mtu: int = 1398):
    """k -> the exact bits of a k-item message."""
    def bits(k: int) -> int:
        return wire.encoded_bits(k, kind=kind, precision=precision, width=WIDTH, layout=layout,
                                 mtu_bytes=mtu)
    return bits


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("kind, precision", KINDS)
def test_fit_k_takes_a_budget_equal_to_an_encoded_size(kind, precision, layout):
    bits = sizes(kind, precision, layout)

    def fit(budget: float, k_max: int) -> tuple:
        return wire.fit_k(budget, k_max, precisions=(precision,), kind=kind, width=WIDTH,
                          layout=layout)

    # k = 1 and a few more, on both sides of a fragment boundary (fp32 16-wide: 14 a fragment)
    for k in (1, 2, 13, 14, 15, 28, 29, 40):
        exact = bits(k)
        assert fit(exact, 100) == (k, precision, exact)             # the budget is met exactly
        assert fit(exact - 1, 100) == (k - 1, precision, bits(k - 1))   # one bit short
        assert fit(exact, k) == (k, precision, exact)               # k_max itself, exactly
        assert fit(float(exact) - 1e-6, k)[0] == k - 1              # budgets are floats
    # the empty message: exactly its overhead sends it, a bit less sends nothing
    assert fit(bits(0), 100) == (0, precision, bits(0))
    assert fit(bits(0) - 1, 100) == (0, precision, 0)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_fit_k_keeps_the_preferred_precision_at_an_exact_budget(layout):
    # fp32 carries all 20 queries at exactly its size; one bit less, fp16 carries them
    exact = sizes("query", "fp32", layout)(20)
    assert wire.fit_k(exact, 20, precisions=("fp32", "fp16"), width=WIDTH,
                      layout=layout) == (20, "fp32", exact)
    assert wire.fit_k(exact - 1, 20, precisions=("fp32", "fp16"), width=WIDTH,
                      layout=layout) == (20, "fp16", sizes("query", "fp16", layout)(20))
    # int8 alone at exactly the size of 20 of its queries: neither fp32 nor fp16 fits more
    exact = sizes("query", "int8", layout)(20)
    k, precision, bits = wire.fit_k(exact, 20, precisions=("fp32", "fp16", "int8"),
                                    width=WIDTH, layout=layout)
    assert (k, precision, bits) == (20, "int8", exact)


# ---------------------------------------------------------------- fragments at the MTU


@pytest.mark.parametrize("per", [1, 2, 5])
@pytest.mark.parametrize("kind, precision", KINDS)
def test_fragments_fill_the_mtu_to_the_byte(kind, precision, per):
    size = FRAGMENT_OVERHEAD + per * item_size(kind, precision)
    mtu = size                                      # whole fragments fill it exactly
    k = 3 * per
    msg = message(kind, k)
    pieces = wire.fragment(msg, precision, mtu_bytes=mtu)
    assert [len(p) for p in pieces] == [mtu] * 3
    assert wire.items_per_fragment(kind, precision, WIDTH, mtu) == per
    assert wire.fragment_count(k, kind=kind, precision=precision, width=WIDTH,
                               mtu_bytes=mtu) == 3
    assert wire.encoded_bits(k, kind=kind, precision=precision, width=WIDTH,
                             mtu_bytes=mtu) == 8 * sum(map(len, pieces))
    # a reassembler with that MTU takes them all
    (got,), rejected = wire.reassemble(pieces, mtu_bytes=mtu)
    assert rejected == 0 and got.complete and got.fragments == 3
    # one byte less: a fragment holds one item fewer, so the count changes
    short = mtu - 1
    assert wire.items_per_fragment(kind, precision, WIDTH, short) == per - 1
    if per == 1:
        with pytest.raises(ValueError):
            wire.fragment(msg, precision, mtu_bytes=short)
    else:
        fewer = wire.fragment(msg, precision, mtu_bytes=short)
        assert len(fewer) == -(-k // (per - 1)) > 3       # 3 per / (per - 1) > 3
        assert max(map(len, fewer)) == FRAGMENT_OVERHEAD + (per - 1) * item_size(kind, precision)
    # one byte more: still `per` items, the same fragments
    assert wire.fragment(msg, precision, mtu_bytes=mtu + 1) == pieces


def test_a_fragment_of_255_items_fills_its_mtu_and_no_more_items_join():
    mtu = FRAGMENT_OVERHEAD + 255 * item_size("box", "fp32")
    assert wire.items_per_fragment("box", "fp32", 7, mtu) == 255
    assert wire.items_per_fragment("box", "fp32", 7, mtu - 1) == 254
    assert wire.items_per_fragment("box", "fp32", 7, mtu + 32) == 255    # n is 8 bits
    pieces = wire.fragment(message("box", 256), mtu_bytes=mtu)
    assert [len(p) for p in pieces] == [mtu, FRAGMENT_OVERHEAD + 32]
    (got,), rejected = wire.reassemble(pieces, mtu_bytes=mtu)
    assert rejected == 0 and got.complete


@pytest.mark.parametrize("kind, precision", KINDS)
def test_chunks_fill_the_mtu_to_the_byte(kind, precision):
    k = 6
    record = RECORD_OVERHEAD + k * item_size(kind, precision)
    assert record % 4 == 0                          # every item size is a multiple of 4 B
    mtu = CHUNK_HEADER + record // 4                # four chunks, each exactly the MTU
    msg = message(kind, k)
    chunks = wire.fragment(msg, precision, mtu_bytes=mtu, layout="whole_message")
    assert [len(c) for c in chunks] == [mtu] * 4
    assert wire.fragment_count(k, kind=kind, precision=precision, width=WIDTH,
                               layout="whole_message", mtu_bytes=mtu) == 4
    (got,), rejected = wire.reassemble(chunks, mtu_bytes=mtu)
    assert rejected == 0 and got.complete
    # one byte less: a fifth chunk carries what no longer fits
    fewer = wire.fragment(msg, precision, mtu_bytes=mtu - 1, layout="whole_message")
    assert len(fewer) == 5 and max(map(len, fewer)) == mtu - 1
    assert wire.encoded_bits(k, kind=kind, precision=precision, width=WIDTH,
                             layout="whole_message", mtu_bytes=mtu - 1) == 8 * sum(map(len, fewer))


# ---------------------------------------------------------------- the reassembler's MTU


@pytest.mark.parametrize("layout", LAYOUTS)
def test_the_reassembler_takes_a_packet_of_exactly_its_mtu_and_refuses_one_byte_more(layout):
    k = 3
    per = FRAGMENT_OVERHEAD + item_size("query", "fp32")
    whole = RECORD_OVERHEAD + k * item_size("query", "fp32")
    mtu = {"per_fragment": per, "whole_message": CHUNK_HEADER + whole // 2,
           "message": whole}[layout]
    packets = wire.fragment(message("query", k), mtu_bytes=mtu, layout=layout)
    assert max(map(len, packets)) == mtu
    exactly = Reassembler(mtu_bytes=mtu)
    for packet in packets:
        exactly.add(packet)
    (got,) = exactly.finish()
    assert got.complete
    for packet in packets:
        if len(packet) == mtu:
            with pytest.raises(PacketError, match="MTU"):
                Reassembler(mtu_bytes=mtu - 1).add(packet)


@pytest.mark.parametrize("layout", ["per_fragment", "whole_message"])
def test_fit_mixed_fills_the_budget_with_the_most_queries_beside_their_boxes(layout):
    rng = np.random.default_rng(3)
    fit = dict(width=WIDTH, layout=layout)
    for _ in range(200):
        ranks = rng.integers(0, 30, size=rng.integers(0, 25))
        budget = float(rng.integers(0, 80_000))
        k, precision, boxes, bits = wire.fit_mixed(budget, 20, ranks, precisions=("fp16",),
                                                   **fit)

        def cost(q: int) -> int:
            n = int((ranks >= q).sum())
            return ((wire.encoded_bits(q, precision="fp16", **fit) if q else 0)
                    + (wire.encoded_bits(n, kind="box", layout=layout) if n else 0))
        assert bits <= budget
        if k > 0 or boxes == len(ranks):           # every box it owes travels
            assert boxes == int((ranks >= k).sum()) and bits == cost(k)
            assert all(cost(q) > budget for q in range(k + 1, 21))   # no larger k fits
        else:                                       # not even the boxes alone fit
            assert cost(0) > budget and boxes < len(ranks)
            assert boxes == 0 or wire.encoded_bits(boxes, kind="box", layout=layout) == bits
