"""The wire format: round trips, exact sizes, corruption, reassembly under loss."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from hypothesis import given, settings, strategies as st

from cosim import codec
from cosim.codec import BoxPacket, QueryPacket, Reassembler
from cosim.errors import PacketError
from cosim.world import pose_matrix


def make_queries(k: int, width: int = 256, seed: int = 0, agent: int = 3,
                 frame: int = 7) -> QueryPacket:
    rng = np.random.default_rng(seed)
    return QueryPacket(
        agent_id=agent, frame=frame, timestamp_s=12.3,
        pose=pose_matrix(105.0, -42.5, 1.9, 0.7),
        queries=rng.standard_normal((k, width)).astype(np.float32),
        centres=(rng.standard_normal((k, 3)) * 30).astype(np.float32),
        scores=np.sort(rng.random(k).astype(np.float32))[::-1].copy())


def make_boxes(n: int, seed: int = 0) -> BoxPacket:
    rng = np.random.default_rng(seed)
    boxes = rng.standard_normal((n, 7)).astype(np.float32)
    boxes[:, 3:6] = np.abs(boxes[:, 3:6]) + 1
    return BoxPacket(5, 9, 1.0, np.eye(4), boxes, rng.random(n).astype(np.float32))


def same_queries(a: QueryPacket, b: QueryPacket, atol: float = 0.0) -> None:
    assert (a.agent_id, a.frame, a.timestamp_s) == (b.agent_id, b.frame, b.timestamp_s)
    np.testing.assert_allclose(a.pose, b.pose, atol=1e-4, rtol=0)
    np.testing.assert_array_equal(a.centres, b.centres)
    np.testing.assert_array_equal(a.scores, b.scores)
    np.testing.assert_allclose(a.queries, b.queries, atol=atol, rtol=0)


# ---------------------------------------------------------------- sizes


def test_paper_payload_and_fp32_query_size():
    # 256 features + 3 centre + 1 score at 32 bit, the paper's count
    assert codec.item_bytes("query", "fp32", 256) == 1040
    assert 50 * codec.item_bytes() * 8 == 416_000


def test_whole_message_overhead_within_one_percent():
    bits = codec.encoded_bits(50, layout="whole_message")
    assert bits <= 416_000 * 1.01
    # 84 B of record header and CRC, 10 B per chunk, ceil(52,084 / 1,388) = 38 chunks
    assert bits == 8 * (52_000 + 84 + 38 * 10)


def test_per_fragment_carries_one_fp32_query_per_fragment():
    assert codec.items_per_fragment("query", "fp32", 256, 1398) == 1
    assert codec.fragment_count(50, layout="per_fragment") == 50
    assert codec.encoded_bits(50, layout="per_fragment") == 8 * 50 * (1040 + 84)


@settings(max_examples=60, deadline=None)
@given(k=st.integers(0, 120), width=st.integers(1, 300),
       precision=st.sampled_from(["fp32", "fp16", "int8"]),
       layout=st.sampled_from(["per_fragment", "whole_message", "message"]),
       mtu=st.integers(1100, 4000))
def test_encoded_bits_is_exact(k, width, precision, layout, mtu):
    msg = make_queries(k, width, seed=k)
    if layout == "per_fragment" and codec.items_per_fragment("query", precision, width, mtu) == 0:
        with pytest.raises(ValueError):
            codec.fragment(msg, precision, mtu_bytes=mtu, layout=layout)
        return
    packets = codec.fragment(msg, precision, mtu_bytes=mtu, layout=layout)
    assert all(len(p) <= mtu for p in packets) or layout == "message"
    assert 8 * sum(map(len, packets)) == codec.encoded_bits(
        k, precision=precision, width=width, layout=layout, mtu_bytes=mtu)
    assert len(packets) == codec.fragment_count(k, precision=precision, width=width,
                                                layout=layout, mtu_bytes=mtu)


@settings(max_examples=80, deadline=None)
@given(budget=st.floats(0, 2e6), k_max=st.integers(0, 200),
       layout=st.sampled_from(["per_fragment", "whole_message"]),
       precisions=st.sampled_from([("fp32",), ("fp16",), ("fp32", "fp16", "int8")]))
def test_fit_k_is_the_largest_k_that_fits(budget, k_max, layout, precisions):
    k, precision, bits = codec.fit_k(budget, k_max, precisions=precisions, layout=layout)
    assert precision in precisions and 0 <= k <= k_max
    if bits == 0:
        assert all(codec.encoded_bits(0, precision=p, layout=layout) > budget for p in precisions)
        return
    assert bits == codec.encoded_bits(k, precision=precision, layout=layout) <= budget
    for p in precisions:   # no allowed precision carries more queries within the budget
        more = min(k + 1, k_max)
        assert k == k_max or codec.encoded_bits(more, precision=p, layout=layout) > budget


def test_fit_k_prefers_fidelity_when_all_queries_fit():
    assert codec.fit_k(1e7, 50, precisions=("fp32", "int8"))[:2] == (50, "fp32")
    # 25 fp16 fragments of two queries: 25 x (84 + 2 x 528) B = 228,000 bit; fp32 holds 25
    k, precision, bits = codec.fit_k(230_000, 50, precisions=("fp32", "fp16", "int8"))
    assert (k, precision, bits) == (50, "fp16", 228_000)
    assert codec.fit_k(230_000, 50, precisions=("fp32",))[0] == 230_000 // 8 // 1124
    assert codec.fit_k(416_000, 50)[0] == 46  # headers cost four fp32 queries at 0.416 Mb


# ---------------------------------------------------------------- round trips


@settings(max_examples=60, deadline=None)
@given(k=st.integers(0, 80), width=st.integers(0, 300),
       precision=st.sampled_from(["fp32", "fp16", "int8"]), seed=st.integers(0, 2**16))
def test_round_trip_every_precision(k, width, precision, seed):
    msg = make_queries(k, width, seed)
    out = codec.decode(codec.encode(msg, precision, message_id=seed))
    assert out.precision == precision and out.queries.dtype == np.float32
    assert out.queries.shape == (k, width) and out.queries.flags.writeable
    peak = np.abs(msg.queries).max(axis=1, keepdims=True) if k and width else 0.0
    tol = {"fp32": 0.0, "fp16": 1e-3 * 8, "int8": 0.0}[precision]
    if precision == "int8":    # half a quantisation step of each query's own scale
        assert (np.abs(out.queries - msg.queries) <= peak / 254 * 1.001 + 1e-12).all()
    else:
        same_queries(out, msg, atol=tol)
    # the decoder's output re-encodes to the same bytes: nothing drifts on a second hop
    again = codec.encode(out, precision, message_id=seed)
    assert again == codec.encode(codec.decode(again), precision, message_id=seed)


@settings(max_examples=30, deadline=None)
@given(n=st.integers(0, 200), layout=st.sampled_from(["per_fragment", "whole_message"]))
def test_box_round_trip(n, layout):
    msg = make_boxes(n, seed=n)
    got = codec.reassemble(codec.fragment(msg, layout=layout, message_id=4))[0][0]
    assert got.complete and isinstance(got.packet, BoxPacket)
    np.testing.assert_array_equal(got.packet.boxes, msg.boxes)
    np.testing.assert_array_equal(got.packet.scores, msg.scores)


def test_box_messages_refuse_reduced_precision():
    with pytest.raises(ValueError):
        codec.encode(make_boxes(3), "fp16")


# ---------------------------------------------------------------- corruption


def valid() -> bytes:
    return codec.encode(make_queries(4, 16), "int8", message_id=11)


def with_crc(body: bytes) -> bytes:
    """Re-sign a tampered record so that only the semantic checks can catch it."""
    return body[:-4] + struct.pack("<I", zlib.crc32(body[:-4]))


def patch(data: bytes, offset: int, fmt: str, value) -> bytes:
    buf = bytearray(data)
    struct.pack_into(fmt, buf, offset, value)
    return with_crc(bytes(buf))


CORRUPTIONS = {
    "empty": lambda b: b"",
    "truncated": lambda b: b[:-1],
    "header only": lambda b: b[:40],
    "oversized": lambda b: b + b"\0",
    "bad checksum": lambda b: b[:-1] + bytes([b[-1] ^ 1]),
    "flipped body bit": lambda b: b[:100] + bytes([b[100] ^ 0x10]) + b[101:],
    "wrong magic": lambda b: patch(b, 0, "<B", 0x00),
    "wrong version": lambda b: patch(b, 1, "<B", 2 << 4 | 1),
    "chunk type": lambda b: patch(b, 1, "<B", 1 << 4 | 3),
    "unknown type": lambda b: patch(b, 1, "<B", 1 << 4 | 9),
    "bad precision": lambda b: patch(b, 2, "<B", 7),
    "flags set": lambda b: patch(b, 3, "<B", 1),
    "k above max": lambda b: patch(patch(b, 16, "<H", 5000), 20, "<H", 5000),
    "n above k": lambda b: patch(b, 20, "<H", 5),
    "first not 0": lambda b: patch(b, 18, "<H", 1),
    "wrong width": lambda b: patch(b, 22, "<H", 17),
    "NaN timestamp": lambda b: patch(b, 24, "<d", float("nan")),
    "negative timestamp": lambda b: patch(b, 24, "<d", -1.0),
    "NaN pose": lambda b: patch(b, 32, "<f", float("nan")),
    "non-rigid pose": lambda b: patch(b, 32, "<f", 2.0),
    "NaN scale": lambda b: patch(b, 80, "<f", float("nan")),
    "negative scale": lambda b: patch(b, 80, "<f", -1.0),
    "NaN centre": lambda b: patch(b, 96, "<f", float("nan")),
    "score above 1": lambda b: patch(b, 144, "<f", 1.5),
}


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_every_corruption_is_a_packet_error(name):
    bad = CORRUPTIONS[name](valid())
    with pytest.raises(PacketError):
        codec.decode(bad)
    r = Reassembler()
    try:
        r.add(bad)
    except PacketError:
        return
    # what passes the header and CRC (a re-typed chunk, re-signed bad values) yields nothing
    got = r.finish()
    assert got and all(m.packet is None for m in got)
    assert name == "chunk type" or (got[0].rejected == 1 and got[0].error)


def test_bad_values_drop_only_their_fragment():
    pieces = codec.fragment(make_queries(3, 16), layout="per_fragment", mtu_bytes=200)
    assert len(pieces) == 3
    bad = patch(pieces[1], 80, "<f", float("nan"))     # re-signed: passes header and CRC
    (got,), rejected = codec.reassemble([pieces[0], bad, pieces[2]])
    assert rejected == 0 and got.rejected == 1 and list(got.indices) == [0, 2]


def test_per_fragment_record_is_not_a_message():
    piece = codec.fragment(make_queries(3), layout="per_fragment")[0]
    with pytest.raises(PacketError, match="Reassembler"):
        codec.decode(piece)


def test_non_bytes_input_is_a_packet_error():
    for junk in (None, 42, "text", np.zeros(3)):
        with pytest.raises(PacketError):
            codec.decode(junk)
        with pytest.raises(PacketError):
            Reassembler().add(junk)


def test_a_huge_length_field_allocates_nothing():
    # a chunk claiming 65,535 parts of a message: only what arrived is stored
    chunk = struct.pack("<BBIHH", codec.MAGIC, 1 << 4 | 3, 1, 0, 0xFFFF) + b"x" * 8
    r = Reassembler(max_fragments=0xFFFF)
    r.add(chunk)
    (got,) = r.finish()
    assert got.packet is None and got.expected == 0xFFFF and got.fragments == 1
    with pytest.raises(PacketError):
        Reassembler().add(chunk)      # beyond the default limit of 4,096 chunks


def test_encoder_rejects_nonsense():
    good = make_queries(3)
    for bad in (
        QueryPacket(1, 1, 0.0, np.full((4, 4), np.nan), good.queries, good.centres, good.scores),
        QueryPacket(1, 1, float("nan"), good.pose, good.queries, good.centres, good.scores),
        QueryPacket(1, 1, 0.0, good.pose, good.queries * np.nan, good.centres, good.scores),
        QueryPacket(1, 1, 0.0, good.pose, good.queries, good.centres, good.scores + 2),
        QueryPacket(1, 1, 0.0, good.pose, good.queries, good.centres[:2], good.scores),
        QueryPacket(-1, 1, 0.0, good.pose, good.queries, good.centres, good.scores),
    ):
        with pytest.raises(PacketError):
            codec.encode(bad)


# ---------------------------------------------------------------- reassembly


@settings(max_examples=60, deadline=None)
@given(k=st.integers(1, 60), precision=st.sampled_from(["fp32", "fp16", "int8"]),
       layout=st.sampled_from(["per_fragment", "whole_message"]), data=st.data())
def test_reassembly_under_shuffle_duplicates_and_loss(k, precision, layout, data):
    msg = make_queries(k, seed=k)
    reference = codec.decode(codec.encode(msg, precision))
    packets = codec.fragment(msg, precision, layout=layout, message_id=77)
    kept = data.draw(st.lists(st.sampled_from(range(len(packets))), max_size=3 * len(packets)))
    order = data.draw(st.permutations(kept))
    messages, rejected = codec.reassemble([packets[i] for i in order], sender=2)
    assert rejected == 0
    if not order:
        assert messages == []
        return
    (got,) = messages
    assert (got.sender, got.message_id, got.fragments) == (2, 77, len(set(order)))
    assert got.duplicates == len(order) - len(set(order))
    if layout == "whole_message":
        assert got.expected == len(packets)
        if len(set(order)) < len(packets):     # all or nothing
            assert got.packet is None and not got.complete
            return
        assert got.complete
        same_queries(got.packet, reference)
        return
    # per fragment: exactly the queries of the fragments that arrived, in rank order
    per = codec.items_per_fragment("query", precision, 256)
    expect = np.array(sorted(q for i in set(order) for q in range(i * per, min(k, i * per + per))))
    np.testing.assert_array_equal(got.indices, expect)
    assert got.k == k and got.complete == (len(expect) == k)
    np.testing.assert_array_equal(got.packet.queries, reference.queries[expect])
    np.testing.assert_array_equal(got.packet.centres, reference.centres[expect])


def test_messages_of_several_senders_stay_apart():
    r = Reassembler()
    a, b = make_queries(3, agent=1), make_queries(5, agent=2, seed=1)
    for sender, msg in ((1, a), (2, b)):
        for piece in codec.fragment(msg, layout="per_fragment", message_id=0):
            r.add(piece, sender)
    got = r.finish()
    assert [(m.sender, m.k, m.packet.agent_id) for m in got] == [(1, 3, 1), (2, 5, 2)]
    assert r.finish() == []


def test_contradicting_fragments_are_rejected_and_the_first_kept():
    first = codec.fragment(make_queries(3, frame=1), layout="per_fragment", message_id=5)
    other = codec.fragment(make_queries(3, frame=2), layout="per_fragment", message_id=5)
    r = Reassembler()
    r.add(first[0])
    with pytest.raises(PacketError):
        r.add(other[1])              # same message id, another frame
    r.add(first[1])
    (got,) = r.finish()
    assert got.packet.frame == 1 and list(got.indices) == [0, 1]


def test_whole_message_with_a_corrupted_chunk_reports_the_error():
    chunks = codec.fragment(make_queries(4), layout="whole_message", mtu_bytes=1398)
    bad = chunks[0][:50] + bytes([chunks[0][50] ^ 1]) + chunks[0][51:]
    (got,), rejected = codec.reassemble([bad, *chunks[1:]])
    assert rejected == 0 and got.packet is None and "checksum" in got.error


def test_open_messages_are_bounded():
    r = Reassembler(max_messages=2)
    for mid in range(2):
        r.add(codec.encode(make_queries(1), message_id=mid))
    with pytest.raises(PacketError):
        r.add(codec.encode(make_queries(1), message_id=2))
    assert len(r.finish()) == 2


SEEDS = [codec.encode(make_queries(3, 8), p, message_id=i) for i, p in enumerate(["fp32", "int8"])]
SEEDS += codec.fragment(make_queries(4, 8), "fp16", layout="per_fragment", mtu_bytes=120)
SEEDS += codec.fragment(make_queries(4, 8), layout="whole_message", mtu_bytes=120, message_id=9)
SEEDS += codec.fragment(make_boxes(5), layout="per_fragment", mtu_bytes=150, message_id=3)


@settings(max_examples=400, deadline=None)
@given(seed=st.sampled_from(SEEDS), edits=st.lists(st.tuples(st.integers(0, 400),
                                                             st.integers(0, 255)), max_size=4),
       cut=st.integers(0, 500), resign=st.booleans(), noise=st.binary(max_size=64))
def test_mutated_packets_only_ever_raise_packet_error(seed, edits, cut, resign, noise):
    data = bytearray(seed[:cut] + noise if cut < len(seed) else seed)
    for offset, value in edits:
        if offset < len(data):
            data[offset] = value
    data = with_crc(bytes(data)) if resign and len(data) > 4 else bytes(data)
    try:
        codec.decode(data)
    except PacketError:
        pass
    r = Reassembler()
    for piece in (data, *SEEDS):
        try:
            r.add(piece, sender=1)
        except PacketError:
            pass
    for message in r.finish():
        assert message.packet is None or len(message.indices) == message.packet.k
