"""The wire format: round trips, exact sizes, corruption, reassembly under loss."""

from __future__ import annotations

import binascii
import math
import struct

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hypothesis import example, given, settings, strategies as st

from cosim.wire import checks

from cosim import wire
from cosim.wire import BoxPacket, QueryPacket, Reassembler
from cosim.wire.format import MAX_COMPACT_POSITION_M
from cosim.core.errors import PacketError
from cosim.scene.world import pose_matrix


def make_queries(k: int, width: int = 256, seed: int = 0, agent: int = 3,
                 frame: int = 7) -> QueryPacket:
    rng = np.random.default_rng(seed)
    return QueryPacket(
        agent_id=agent, frame=frame, timestamp_s=12.3,
        pose=pose_matrix(105.0, -42.5, 1.9, 0.7),
        queries=rng.standard_normal((k, width)).astype(np.float32),
        boxes=query_boxes(rng, k),
        scores=np.sort(rng.random(k).astype(np.float32))[::-1].copy())


def query_boxes(rng: np.random.Generator, k: int) -> np.ndarray:
    """(k, 7) boxes: centres within 30 m or so, sizes of vehicles, any yaw."""
    return np.c_[rng.standard_normal((k, 3)) * 30, rng.uniform(1, 12, (k, 3)),
                 rng.uniform(-math.pi, math.pi, k)].astype(np.float32)


def make_boxes(n: int, seed: int = 0) -> BoxPacket:
    rng = np.random.default_rng(seed)
    boxes = rng.standard_normal((n, 7)).astype(np.float32)
    boxes[:, 3:6] = np.abs(boxes[:, 3:6]) + 1
    return BoxPacket(5, 9, 1.0, np.eye(4), boxes, rng.random(n).astype(np.float32))


def same_queries(a: QueryPacket, b: QueryPacket, atol: float = 0.0) -> None:
    assert (a.agent_id, a.frame, a.timestamp_s) == (b.agent_id, b.frame, b.timestamp_s)
    np.testing.assert_allclose(a.pose, b.pose, atol=1e-4, rtol=0)
    np.testing.assert_array_equal(a.boxes, b.boxes)
    np.testing.assert_array_equal(a.scores, b.scores)
    np.testing.assert_allclose(a.queries, b.queries, atol=atol, rtol=0)


# ---------------------------------------------------------------- sizes


def test_paper_payload_and_fp32_query_size():
    # 256 features + 3 centre + 1 score at 32 bit, the paper's count, and the box's
    # size and yaw: 4 more
    assert wire.item_bytes("query", "fp32", 256) == 1040 + 16
    assert 50 * wire.item_bytes() * 8 == 416_000 + 6_400
    assert wire.item_bytes("query", "fp16", 256) == 544
    assert wire.item_bytes("query", "int8", 256) == 292


def test_whole_message_overhead_within_one_percent():
    bits = wire.encoded_bits(50, layout="whole_message")
    assert bits <= 422_400 * 1.01
    # 88 B of record header and check value, 10 B per chunk, ceil(52,888 / 1,388) = 39
    assert bits == 8 * (52_800 + 88 + 39 * 10)


def test_per_fragment_overhead_within_three_percent():
    assert wire.items_per_fragment("query", "fp32", 256, 1398) == 1
    assert wire.fragment_count(50, layout="per_fragment") == 50
    bits = wire.encoded_bits(50, layout="per_fragment")
    assert bits == 8 * 50 * (1056 + 31)
    assert bits - 422_400 <= 0.03 * 422_400
    packets = wire.fragment(make_queries(50), layout="per_fragment")
    assert [len(p) for p in packets] == [1087] * 50


def test_a_fragment_holds_at_most_255_items():
    assert wire.items_per_fragment("query", "int8", 1, 65535) == 255
    assert wire.fragment_count(600, precision="int8", width=1, mtu_bytes=65535) == 3


def filled_mtu(k: int, kind: str, precision: str, width: int, layout: str, mtu: int) -> int:
    """An MTU near ``mtu`` that every fragment (or every chunk but the last) of a k-item
    message fills to the byte, from the documented sizes: 31 B a fragment, 10 B a chunk."""
    item = wire.item_bytes(kind, precision, width)
    if layout == "per_fragment":
        return 31 + max(1, min(255, (mtu - 31) // item)) * item
    record = 88 + k * item
    chunks = -(-record // (mtu - 10))
    return 10 + -(-record // chunks)


@settings(max_examples=150, deadline=None)
@given(k=st.integers(0, 120), width=st.integers(1, 300),
       precision=st.sampled_from(["fp32", "fp16", "int8"]),
       layout=st.sampled_from(["per_fragment", "whole_message", "message"]),
       mtu=st.integers(100, 4000), boxes=st.booleans(), snap=st.sampled_from([None, -1, 0, 1]))
@example(k=3, width=16, precision="fp32", layout="per_fragment", mtu=31 + 2 * 96, boxes=False,
         snap=None)                                  # two queries fill a fragment exactly
@example(k=3, width=16, precision="fp32", layout="per_fragment", mtu=31 + 2 * 96 - 1,
         boxes=False, snap=None)                     # one byte short of that
@example(k=4, width=16, precision="fp32", layout="whole_message", mtu=10 + (88 + 4 * 96) // 2,
         boxes=False, snap=None)                     # two chunks of exactly the MTU
def test_encoded_bits_is_exact(k, width, precision, layout, mtu, boxes, snap):
    msg = make_boxes(k, seed=k) if boxes else make_queries(k, width, seed=k)
    kind, precision, width = ("box", "fp32", 7) if boxes else ("query", precision, width)
    if snap is not None and layout != "message":     # random MTUs almost never land here
        mtu = filled_mtu(k, kind, precision, width, layout, mtu) + snap
    if layout == "per_fragment" and wire.items_per_fragment(kind, precision, width, mtu) == 0:
        with pytest.raises(ValueError):
            wire.fragment(msg, precision, mtu_bytes=mtu, layout=layout)
        return
    packets = wire.fragment(msg, precision, mtu_bytes=mtu, layout=layout)
    assert all(len(p) <= mtu for p in packets) or layout == "message"
    item = wire.item_bytes(kind, precision, width)
    if layout == "per_fragment":     # no fragment but the last has room for one more item
        assert all(len(p) + item > mtu or len(p) == 31 + 255 * item for p in packets[:-1])
    if layout == "whole_message":    # every chunk but the last fills the MTU
        assert all(len(p) == mtu for p in packets[:-1])
    assert 8 * sum(map(len, packets)) == wire.encoded_bits(
        k, kind=kind, precision=precision, width=width, layout=layout, mtu_bytes=mtu)
    assert len(packets) == wire.fragment_count(k, kind=kind, precision=precision, width=width,
                                                layout=layout, mtu_bytes=mtu)


@settings(max_examples=80, deadline=None)
@given(budget=st.floats(0, 2e6), k_max=st.integers(0, 200),
       layout=st.sampled_from(["per_fragment", "whole_message", "message"]),
       precisions=st.sampled_from([("fp32",), ("fp16",), ("fp32", "fp16", "int8")]),
       exact=st.one_of(st.none(), st.tuples(st.integers(0, 200), st.integers(0, 2),
                                            st.sampled_from([0, -1]))))
@example(budget=0.0, k_max=50, layout="per_fragment", precisions=("fp32",),
         exact=(26, 0, 0))                           # the size of 26 fp32 queries, exactly
@example(budget=0.0, k_max=50, layout="whole_message", precisions=("fp32", "fp16", "int8"),
         exact=(50, 0, 0))                           # fp32 carries all 50 at exactly its size
@example(budget=0.0, k_max=50, layout="per_fragment", precisions=("fp32",), exact=(0, 0, 0))
def test_fit_k_is_the_largest_k_that_fits(budget, k_max, layout, precisions, exact):
    if exact is not None:            # a budget of exactly some k's size, or one bit below
        size_of, which, offset = exact
        budget = wire.encoded_bits(size_of, precision=precisions[which % len(precisions)],
                                   layout=layout) + offset
    k, precision, bits = wire.fit_k(budget, k_max, precisions=precisions, layout=layout)
    assert precision in precisions and 0 <= k <= k_max
    if bits == 0:
        assert all(wire.encoded_bits(0, precision=p, layout=layout) > budget for p in precisions)
        return
    assert bits == wire.encoded_bits(k, precision=precision, layout=layout) <= budget
    for p in precisions:   # no allowed precision carries more queries within the budget
        more = min(k + 1, k_max)
        assert k == k_max or wire.encoded_bits(more, precision=p, layout=layout) > budget


def test_fit_k_prefers_fidelity_when_all_queries_fit():
    assert wire.fit_k(1e7, 50, precisions=("fp32", "int8"))[:2] == (50, "fp32")
    # 25 fp16 fragments of two queries: 25 x (31 + 2 x 544) B = 223,800 bit; fp32 holds 26
    k, precision, bits = wire.fit_k(230_000, 50, precisions=("fp32", "fp16", "int8"))
    assert (k, precision, bits) == (50, "fp16", 223_800)
    assert wire.fit_k(230_000, 50, precisions=("fp32",))[0] == 230_000 // 8 // 1087 == 26
    assert wire.fit_k(422_400, 50)[0] == 48  # headers cost two fp32 queries of the payload


def test_fit_k_stays_within_what_a_fragment_can_number():
    assert wire.fit_k(1e12, 10_000, width=1)[0] == wire.MAX_FRAGMENTED_K
    assert wire.fit_k(1e12, 10_000, width=1, layout="whole_message")[0] == 10_000


# ---------------------------------------------------------------- round trips


@settings(max_examples=60, deadline=None)
@given(k=st.integers(0, 80), width=st.integers(0, 300),
       precision=st.sampled_from(["fp32", "fp16", "int8"]), seed=st.integers(0, 2**16))
@example(k=0, width=0, precision="int8", seed=0)     # nothing at all, and no int8 scale
@example(k=1, width=0, precision="int8", seed=1)     # a query of no features
def test_round_trip_every_precision(k, width, precision, seed):
    msg = make_queries(k, width, seed)
    out = wire.decode(wire.encode(msg, precision, message_id=seed))
    assert out.precision == precision and out.queries.dtype == np.float32
    assert out.queries.shape == (k, width) and out.queries.flags.writeable
    peak = np.abs(msg.queries).max(axis=1, keepdims=True) if k and width else 0.0
    tol = {"fp32": 0.0, "fp16": 1e-3 * 8, "int8": 0.0}[precision]
    if precision == "int8":    # half a quantisation step of each query's own scale
        assert (np.abs(out.queries - msg.queries) <= peak / 254 * 1.001 + 1e-12).all()
    else:
        same_queries(out, msg, atol=tol)
    # the decoder's output re-encodes to the same bytes: nothing drifts on a second hop
    again = wire.encode(out, precision, message_id=seed)
    assert again == wire.encode(wire.decode(again), precision, message_id=seed)


@settings(max_examples=30, deadline=None)
@given(n=st.integers(0, 200), layout=st.sampled_from(["per_fragment", "whole_message"]))
@example(n=0, layout="per_fragment")                 # one empty fragment
@example(n=43, layout="per_fragment")                # 42 boxes fill a fragment, then one more
def test_box_round_trip(n, layout):
    msg = make_boxes(n, seed=n)
    got = wire.reassemble(wire.fragment(msg, layout=layout, message_id=4))[0][0]
    assert got.complete and isinstance(got.packet, BoxPacket)
    np.testing.assert_array_equal(got.packet.boxes, msg.boxes)
    np.testing.assert_array_equal(got.packet.scores, msg.scores)


def test_box_messages_refuse_reduced_precision():
    with pytest.raises(ValueError):
        wire.encode(make_boxes(3), "fp16")


# ---------------------------------------------------------------- check values


def test_check_value_is_xxh3_64():
    # the reference implementation's value for the empty input, and the trailer itself
    assert checks.check_value(b"") == 0x2D06800538D394C2
    record = wire.encode(make_queries(3, 8))
    assert struct.unpack("<Q", record[-8:])[0] == checks.check_value(record[:-8])
    assert record[1] >> 4 == wire.VERSION == 4


def word_swaps(data: bytes, start: int, stop: int):
    """(offset, data) with one aligned 32-bit word turned 0x00000000 <-> 0xFFFFFFFF."""
    for at in range(start, stop - 3, 4):
        word = data[at:at + 4]
        if word in (b"\0" * 4, b"\xff" * 4):
            yield at, data[:at] + bytes(0xFF - b for b in word) + data[at + 4:]


def test_every_zero_to_all_ones_word_swap_is_caught():
    # Fletcher-64 (version 3) took 0x00000000 and 0xFFFFFFFF for the same word: agent
    # id, frame and message id 0 became 4,294,967,295 unseen
    msg = QueryPacket(0, 0, 0.0, np.eye(4), np.zeros((3, 8), np.float32),
                      np.zeros((3, 7), np.float32), np.zeros(3, np.float32), "int8")
    record = wire.encode(msg, "int8", message_id=0)
    swaps = list(word_swaps(record, 0, len(record) - 8))
    assert len(swaps) > 20 and {4, 8, 12} <= {at for at, _ in swaps}
    for at, bad in swaps:
        with pytest.raises(PacketError):
            wire.decode(bad)
    # the compact fragment's CRC-16 catches them too, at any byte offset (fragment
    # words are not aligned): the all-ones burst is no multiple of its polynomial
    piece = wire.fragment(msg, "fp32", mtu_bytes=200)[0]
    for at in range(len(piece) - 5):
        word = piece[at:at + 4]
        if word in (b"\0" * 4, b"\xff" * 4):
            with pytest.raises(PacketError):
                wire.read_header(piece[:at] + bytes(0xFF - b for b in word) + piece[at + 4:])


def test_crc16_is_ccitt_false():
    assert checks.crc16(b"123456789") == 0x29B1          # the catalogue's check value
    assert checks.crc16(b"1234", b"56789") == 0x29B1
    rng = np.random.default_rng(1)
    for size in (0, 1, 7, 8, 9, 1069, 4000):                # slicing-by-8 and its tail
        data = rng.bytes(size)
        assert checks.crc16(data) == binascii.crc_hqx(data, 0xFFFF)


def flip_every_bit(data: bytes):
    for i in range(8 * len(data)):
        out = bytearray(data)
        out[i // 8] ^= 1 << (i % 8)
        yield bytes(out)


def test_every_single_bit_error_is_caught():
    record = wire.encode(make_queries(2, 4), "int8", message_id=3)
    piece = wire.fragment(make_queries(2, 4), "fp16", mtu_bytes=75)[1]
    for bad in flip_every_bit(record):
        with pytest.raises(PacketError):
            wire.decode(bad)
    for bad in flip_every_bit(piece):
        with pytest.raises(PacketError):
            wire.read_header(bad)


def test_bursts_of_up_to_16_bits_are_caught_in_a_fragment():
    piece = wire.fragment(make_queries(1), layout="per_fragment")[0]
    rng = np.random.default_rng(0)
    for _ in range(300):
        length = int(rng.integers(1, 17))
        start = int(rng.integers(0, 8 * len(piece) - length + 1))
        # a burst: first and last bits flipped, the ones between at random
        bits = [0, length - 1] + [i for i in range(1, length - 1) if rng.random() < 0.5]
        bad = bytearray(piece)
        for b in set(bits):
            bad[(start + b) // 8] ^= 1 << ((start + b) % 8)
        with pytest.raises(PacketError):
            wire.read_header(bytes(bad))


# ---------------------------------------------------------------- compact fragments

angles = st.floats(-math.pi, math.pi)


def rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Z-Y'-X'' (intrinsic): Rz(yaw) Ry(pitch) Rx(roll), from scipy, independent of the wire."""
    return Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()


def one_fragment_alone(msg, precision="fp32", **kw):
    (got,), rejected = wire.reassemble(wire.fragment(msg, precision, **kw)[:1])
    assert rejected == 0
    return got


@settings(max_examples=200, deadline=None)
@given(yaw=angles, pitch=st.one_of(st.floats(-math.pi / 2, math.pi / 2),
                                   st.sampled_from([math.pi / 2, -math.pi / 2, 1.5707963])),
       roll=angles, position=st.lists(st.floats(-8000, 8000), min_size=3, max_size=3))
@example(yaw=math.pi, pitch=0.0, roll=-math.pi,      # the compact range's ends, to the mm
         position=[MAX_COMPACT_POSITION_M, -MAX_COMPACT_POSITION_M, 0.0])
def test_compact_pose_error_is_bounded(yaw, pitch, roll, position):
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation(yaw, pitch, roll), position
    msg = QueryPacket(1, 2, 0.5, pose, np.ones((1, 4), np.float32), np.ones((1, 7), np.float32),
                      np.ones(1, np.float32))
    out = one_fragment_alone(msg).packet.pose
    assert out.dtype == np.float64 and out.shape == (4, 4)
    np.testing.assert_allclose(out[:3, :3] @ out[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_array_equal(out[3], [0, 0, 0, 1])
    assert np.abs(out[:3, 3] - pose[:3, 3]).max() <= 0.5e-3 + 1e-9          # millimetres
    assert np.abs(out[:3, :3] - pose[:3, :3]).max() <= 1.5e-4              # three angle steps
    # what it costs a point 60 m away, in every direction: under a centimetre
    directions = np.random.default_rng(0).standard_normal((64, 3))
    points = 60 * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    moved = np.linalg.norm((points @ out[:3, :3].T + out[:3, 3])
                           - (points @ pose[:3, :3].T + pose[:3, 3]), axis=1)
    assert moved.max() <= 9.5e-3


@settings(max_examples=100, deadline=None)
@given(yaw=angles, x=st.floats(-8000, 8000), y=st.floats(-8000, 8000))
def test_compact_yaw_only_pose_moves_a_point_60m_away_by_under_3mm(yaw, x, y):
    pose = pose_matrix(x, y, 1.9, yaw)
    msg = QueryPacket(1, 2, 0.5, pose, np.ones((1, 4), np.float32), np.ones((1, 7), np.float32),
                      np.ones(1, np.float32))
    out = one_fragment_alone(msg).packet.pose
    far = np.array([60.0 * math.cos(0.3), 60.0 * math.sin(0.3), 0.0])
    assert np.linalg.norm(out[:3, :3] @ far + out[:3, 3] - (pose[:3, :3] @ far + pose[:3, 3])) \
        <= 60 * math.pi / 65536 + 0.9e-3


def test_every_fragment_decodes_alone():
    msg = make_queries(5, 32, agent=4, frame=9)
    pieces = wire.fragment(msg, "fp16", mtu_bytes=230, message_id=8)
    assert len(pieces) == 3                      # 2 + 2 + 1 queries of 96 B
    reference = wire.decode(wire.encode(msg, "fp16"))
    for i, piece in enumerate(pieces):
        (got,), _ = wire.reassemble([piece], sender=4)
        rows = np.arange(2 * i, min(5, 2 * i + 2))
        np.testing.assert_array_equal(got.indices, rows)
        assert (got.k, got.message_id, got.packet.agent_id, got.packet.frame) == (5, 8, 4, 9)
        assert got.packet.timestamp_s == 12.3 and got.packet.precision == "fp16"
        np.testing.assert_array_equal(got.packet.queries, reference.queries[rows])
        np.testing.assert_array_equal(got.packet.boxes, msg.boxes[rows])


def test_compact_fields_wrap_and_round_as_documented():
    msg = QueryPacket(7, 70_000, 12.3004, pose_matrix(1.0, 2.0, 0.0, 0.1),
                      np.ones((1, 8), np.float32), np.ones((1, 7), np.float32),
                      np.ones(1, np.float32))
    (got,), _ = wire.reassemble(wire.fragment(msg, message_id=70_001))
    assert got.message_id == 70_001 % 65_536 and got.packet.frame == 70_000 % 65_536
    assert got.packet.timestamp_s == 12.3                 # whole milliseconds
    whole = wire.decode(wire.encode(msg, message_id=70_001))
    assert whole.frame == 70_000 and whole.timestamp_s == 12.3004      # the full header


@pytest.mark.parametrize("change", ["agent", "far", "k"])
def test_what_a_compact_fragment_cannot_carry_is_refused(change):
    msg = make_queries(4096 if change == "k" else 2, 1)
    if change == "agent":
        msg = QueryPacket(256, 1, 0.0, msg.pose, msg.queries, msg.boxes, msg.scores)
    if change == "far":
        msg = QueryPacket(1, 1, 0.0, pose_matrix(8400.0, 0.0, 0.0, 0.0), msg.queries,
                          msg.boxes, msg.scores)
    with pytest.raises(PacketError, match="whole_message"):
        wire.fragment(msg, layout="per_fragment")
    chunks = wire.fragment(msg, layout="whole_message", mtu_bytes=65535)
    (got,), _ = wire.reassemble(chunks, max_items=5000, mtu_bytes=65535)
    assert got.complete


# ---------------------------------------------------------------- corruption


def resign(data: bytes) -> bytes:
    """Re-sign a tampered record so that only the checks behind the check value see it."""
    if data and data[0] >> 4 == wire.FRAGMENT_TAG >> 4:
        return data[:-2] + struct.pack("<H", checks.crc16(data[:-2])) if len(data) > 2 else data
    return data[:-8] + struct.pack("<Q", checks.check_value(data[:-8])) if len(data) > 8 else data


def patch(data: bytes, offset: int, fmt: str, value) -> bytes:
    buf = bytearray(data)
    struct.pack_into(fmt, buf, offset, value)
    return resign(bytes(buf))


def valid() -> bytes:
    return wire.encode(make_queries(4, 16), "int8", message_id=11)


def valid_fragment() -> bytes:
    return wire.fragment(make_queries(4, 16), "int8", mtu_bytes=140, message_id=11)[1]


def kfn(k: int, first: int, n: int) -> int:
    return k | first << 12 | n << 24


CORRUPTIONS = {
    "empty": lambda b: b"",
    "truncated": lambda b: b[:-1],
    "header only": lambda b: b[:40],
    "oversized": lambda b: b + b"\0",
    "bad checksum": lambda b: b[:-1] + bytes([b[-1] ^ 1]),
    "flipped body bit": lambda b: b[:100] + bytes([b[100] ^ 0x10]) + b[101:],
    "wrong magic": lambda b: patch(b, 0, "<B", 0x00),
    "version 1": lambda b: patch(b, 1, "<B", 1 << 4 | 1),
    "version 3 (Fletcher-64)": lambda b: patch(b, 1, "<B", 3 << 4 | 1),
    "version 2 (centres only)": lambda b: patch(b, 1, "<B", 2 << 4 | 1),
    "chunk type": lambda b: patch(b, 1, "<B", wire.VERSION << 4 | 3),
    "unknown type": lambda b: patch(b, 1, "<B", wire.VERSION << 4 | 9),
    "version 1 fragment type": lambda b: patch(b, 1, "<B", wire.VERSION << 4 | 4),
    "bad precision": lambda b: patch(b, 2, "<B", 7),
    "reserved flag set": lambda b: patch(b, 3, "<B", 2),
    "centres flag on a record with boxes": lambda b: patch(b, 3, "<B", 1),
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
    "negative box size": lambda b: patch(b, 96 + 12, "<f", -1.0),
    "NaN yaw": lambda b: patch(b, 96 + 24, "<f", float("nan")),
    "score above 1": lambda b: patch(b, 208, "<f", 1.5),
}

# the fragment: int8, 16 wide, queries 2 and 3 of 52 B (scales at 29, boxes 37, scores 93)
FRAGMENT_CORRUPTIONS = {
    "empty": lambda b: b"",
    "truncated": lambda b: b[:-1],
    "header only": lambda b: b[:20],
    "oversized": lambda b: b + b"\0",
    "bad checksum": lambda b: b[:-1] + bytes([b[-1] ^ 1]),
    "flipped body bit": lambda b: b[:100] + bytes([b[100] ^ 0x10]) + b[101:],
    "version 2 fragment": lambda b: patch(b, 0, "<B", 0xD2),
    "precision 3": lambda b: patch(b, 0, "<B", 0xE3),
    "centres flag on a box": lambda b: patch(b, 0, "<B", 0xEC),
    "box at int8": lambda b: patch(b, 0, "<B", 0xE6),
    "box length": lambda b: patch(b, 0, "<B", 0xE4),
    "k above max": lambda b: patch(b, 10, "<I", kfn(4000, 2, 2)),
    "n above k": lambda b: patch(b, 10, "<I", kfn(4, 3, 2)),
    "empty of a non-empty message": lambda b: resign(patch(b, 10, "<I", kfn(4, 0, 0))),
    "length not n items": lambda b: patch(b, 10, "<I", kfn(8, 2, 5)),
    "resigned shorter": lambda b: resign(b[:-3] + b[-2:]),
    "NaN scale": lambda b: patch(b, 29, "<f", float("nan")),
    "negative scale": lambda b: patch(b, 29, "<f", -1.0),
    "NaN centre": lambda b: patch(b, 37, "<f", float("nan")),
    "negative box size": lambda b: patch(b, 37 + 12, "<f", -1.0),
    "score above 1": lambda b: patch(b, 93, "<f", 1.5),
}


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_every_corruption_is_a_packet_error(name):
    bad = CORRUPTIONS[name](valid())
    with pytest.raises(PacketError):
        wire.decode(bad)
    r = Reassembler()
    try:
        r.add(bad)
    except PacketError:
        return
    # what passes the header and check value (a re-typed chunk, re-signed bad values)
    # yields nothing
    got = r.finish()
    assert got and all(m.packet is None for m in got)
    assert name == "chunk type" or (got[0].rejected == 1 and got[0].error)


@pytest.mark.parametrize("name", sorted(FRAGMENT_CORRUPTIONS))
def test_every_fragment_corruption_is_a_packet_error(name):
    bad = FRAGMENT_CORRUPTIONS[name](valid_fragment())
    with pytest.raises(PacketError):
        wire.decode(bad)
    r = Reassembler()
    try:
        r.add(bad)
    except PacketError:
        return
    (got,) = r.finish()            # header and CRC passed: the values fail in finish
    assert got.packet is None and got.rejected == 1 and got.error


def test_bad_values_drop_only_their_fragment():
    pieces = wire.fragment(make_queries(3, 16), layout="per_fragment", mtu_bytes=130)
    assert len(pieces) == 3
    bad = patch(pieces[1], 29, "<f", float("nan"))     # re-signed: passes header and CRC
    (got,), rejected = wire.reassemble([pieces[0], bad, pieces[2]])
    assert rejected == 0 and got.rejected == 1 and list(got.indices) == [0, 2]


def test_per_fragment_record_is_not_a_message():
    piece = wire.fragment(make_queries(3), layout="per_fragment")[0]
    with pytest.raises(PacketError, match="Reassembler"):
        wire.decode(piece)


def test_non_bytes_input_is_a_packet_error():
    for junk in (None, 42, "text", np.zeros(3)):
        with pytest.raises(PacketError):
            wire.decode(junk)
        with pytest.raises(PacketError):
            Reassembler().add(junk)


def test_a_huge_length_field_allocates_nothing():
    # a chunk claiming 65,535 parts of a message: only what arrived is stored
    chunk = struct.pack("<BBIHH", wire.MAGIC, wire.VERSION << 4 | 3, 1, 0, 0xFFFF) + b"x" * 8
    r = Reassembler(max_fragments=0xFFFF)
    r.add(chunk)
    (got,) = r.finish()
    assert got.packet is None and got.expected == 0xFFFF and got.fragments == 1
    with pytest.raises(PacketError):
        Reassembler().add(chunk)      # beyond the default limit of 4,096 chunks


def test_encoder_rejects_nonsense():
    good = make_queries(3)
    for bad in (
        QueryPacket(1, 1, 0.0, np.full((4, 4), np.nan), good.queries, good.boxes, good.scores),
        QueryPacket(1, 1, float("nan"), good.pose, good.queries, good.boxes, good.scores),
        QueryPacket(1, 1, 0.0, good.pose, good.queries * np.nan, good.boxes, good.scores),
        QueryPacket(1, 1, 0.0, good.pose, good.queries, good.boxes, good.scores + 2),
        QueryPacket(1, 1, 0.0, good.pose, good.queries, good.boxes[:2], good.scores),
        QueryPacket(1, 1, 0.0, good.pose, good.queries, good.boxes[:, :5], good.scores),
        QueryPacket(1, 1, 0.0, good.pose, good.queries, good.boxes * [1, 1, 1, -1, 1, 1, 1],
                    good.scores),
        QueryPacket(1, 1, 0.0, good.pose, good.queries, good.boxes * np.nan, good.scores),
        QueryPacket(-1, 1, 0.0, good.pose, good.queries, good.boxes, good.scores),
    ):
        with pytest.raises(PacketError):
            wire.encode(bad)


# ---------------------------------------------------------------- reassembly


@settings(max_examples=60, deadline=None)
@given(k=st.integers(1, 60), precision=st.sampled_from(["fp32", "fp16", "int8"]),
       layout=st.sampled_from(["per_fragment", "whole_message"]), data=st.data())
def test_reassembly_under_shuffle_duplicates_and_loss(k, precision, layout, data):
    msg = make_queries(k, seed=k)
    reference = wire.decode(wire.encode(msg, precision))
    packets = wire.fragment(msg, precision, layout=layout, message_id=77)
    kept = data.draw(st.lists(st.sampled_from(range(len(packets))), max_size=3 * len(packets)))
    order = data.draw(st.permutations(kept))
    messages, rejected = wire.reassemble([packets[i] for i in order], sender=2)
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
    per = wire.items_per_fragment("query", precision, 256)
    expect = np.array(sorted(q for i in set(order) for q in range(i * per, min(k, i * per + per))))
    np.testing.assert_array_equal(got.indices, expect)
    assert got.k == k and got.complete == (len(expect) == k)
    np.testing.assert_array_equal(got.packet.queries, reference.queries[expect])
    np.testing.assert_array_equal(got.packet.boxes, reference.boxes[expect])


def test_messages_of_several_senders_stay_apart():
    r = Reassembler()
    a, b = make_queries(3, agent=1), make_queries(5, agent=2, seed=1)
    for sender, msg in ((1, a), (2, b)):
        for piece in wire.fragment(msg, layout="per_fragment", message_id=0):
            r.add(piece, sender)
    got = r.finish()
    assert [(m.sender, m.k, m.packet.agent_id) for m in got] == [(1, 3, 1), (2, 5, 2)]
    assert r.finish() == []


def test_contradicting_fragments_are_rejected_and_the_first_kept():
    first = wire.fragment(make_queries(3, frame=1), layout="per_fragment", message_id=5)
    other = wire.fragment(make_queries(3, frame=2), layout="per_fragment", message_id=5)
    r = Reassembler()
    r.add(first[0])
    with pytest.raises(PacketError):
        r.add(other[1])              # same message id, another frame
    r.add(first[1])
    (got,) = r.finish()
    assert got.packet.frame == 1 and list(got.indices) == [0, 1]


def test_whole_message_with_a_corrupted_chunk_reports_the_error():
    chunks = wire.fragment(make_queries(4), layout="whole_message", mtu_bytes=1398)
    bad = chunks[0][:50] + bytes([chunks[0][50] ^ 1]) + chunks[0][51:]
    (got,), rejected = wire.reassemble([bad, *chunks[1:]])
    assert rejected == 0 and got.packet is None and "checksum" in got.error
    assert got.rejected == len(chunks)          # every chunk of it is malformed


def test_open_messages_are_bounded():
    r = Reassembler(max_messages=2)
    for mid in range(2):
        r.add(wire.encode(make_queries(1), message_id=mid))
    with pytest.raises(PacketError):
        r.add(wire.encode(make_queries(1), message_id=2))
    assert len(r.finish()) == 2


SEEDS = [wire.encode(make_queries(3, 8), p, message_id=i) for i, p in enumerate(["fp32", "int8"])]
SEEDS += wire.fragment(make_queries(4, 8), "fp16", layout="per_fragment", mtu_bytes=120)
SEEDS += wire.fragment(make_queries(4, 8), layout="whole_message", mtu_bytes=120, message_id=9)
SEEDS += wire.fragment(make_boxes(5), layout="per_fragment", mtu_bytes=150, message_id=3)


@settings(max_examples=400, deadline=None)
@given(seed=st.sampled_from(SEEDS), edits=st.lists(st.tuples(st.integers(0, 400),
                                                             st.integers(0, 255)), max_size=4),
       cut=st.integers(0, 500), sign=st.booleans(), noise=st.binary(max_size=64))
def test_mutated_packets_only_ever_raise_packet_error(seed, edits, cut, sign, noise):
    data = bytearray(seed[:cut] + noise if cut < len(seed) else seed)
    for offset, value in edits:
        if offset < len(data):
            data[offset] = value
    data = resign(bytes(data)) if sign else bytes(data)
    try:
        wire.decode(data)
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


# ---------------------------------------------------------------- the paper's message


def centres_only(msg: QueryPacket) -> QueryPacket:
    return QueryPacket(msg.agent_id, msg.frame, msg.timestamp_s, msg.pose, msg.queries,
                       msg.boxes[:, :3].copy(), msg.scores, msg.precision)


def test_the_papers_message_sends_each_query_with_its_centre_alone():
    assert wire.item_bytes("query_centre", "fp32", 256) == 1040
    assert 50 * wire.item_bytes("query_centre") * 8 == 416_000
    assert wire.encoded_bits(50, kind="query_centre", layout="whole_message") == 419_744
    assert wire.encoded_bits(50, kind="query_centre", layout="per_fragment") == 428_400
    assert wire.fit_k(416_000, 50, kind="query_centre")[0] == 48


@pytest.mark.parametrize("precision", ["fp32", "fp16", "int8"])
@pytest.mark.parametrize("layout", ["message", "whole_message", "per_fragment"])
def test_centres_only_round_trip_in_every_layout(precision, layout):
    msg = centres_only(make_queries(7, 24, seed=3))
    assert msg.kind == "query_centre"
    packets = wire.fragment(msg, precision, layout=layout, mtu_bytes=400)
    assert 8 * sum(map(len, packets)) == wire.encoded_bits(
        7, kind="query_centre", precision=precision, width=24, layout=layout, mtu_bytes=400)
    (got,), rejected = wire.reassemble(packets)
    assert rejected == 0 and got.complete and got.packet.boxes.shape == (7, 3)
    same_queries(got.packet, wire.decode(wire.encode(msg, precision)))
    np.testing.assert_array_equal(got.packet.centres, msg.centres)
    # the same queries with their boxes are a different message, 16 B per query longer
    boxed = wire.fragment(make_queries(7, 24, seed=3), precision, layout="message")
    assert len(boxed[0]) - len(wire.encode(msg, precision)) == 7 * 16


def test_fragments_with_and_without_boxes_never_mix():
    with_boxes = wire.fragment(make_queries(2, 16), layout="per_fragment", mtu_bytes=140)
    without = wire.fragment(centres_only(make_queries(2, 16)), layout="per_fragment",
                             mtu_bytes=140)
    (got,), rejected = wire.reassemble([with_boxes[0], without[1]])
    assert rejected == 1 and got.packet.boxes.shape == (1, 7)    # the first kept


# ---------------------------------------------------------------- value bounds

# byte offsets in valid(): int8, k = 4, D = 16: scales at 80, boxes 96, scores 208,
# features 224; the pose's translation column at 32 + 12, 32 + 28, 32 + 44
OUT_OF_BOUNDS = {
    "huge scale": (80, 1e30),                   # features = int8 x scale
    "scale just past the feature bound": (80, 2.1 * wire.MAX_FEATURE_ABS / 127),
    "centre x far away": (96, 1e4),
    "centre z far away": (96 + 8, -2 * wire.MAX_CENTRE_M),
    "box longer than a vehicle": (96 + 12, 100.0),
    "box height huge": (96 + 20, 1e30),
    "yaw of many turns": (96 + 24, 40.0),
    "pose far away": (32 + 12, 2 * wire.MAX_POSITION_M),
}


@pytest.mark.parametrize("name", sorted(OUT_OF_BOUNDS))
def test_finite_but_absurd_values_are_malformed(name):
    offset, value = OUT_OF_BOUNDS[name]
    bad = patch(valid(), offset, "<f", value)           # re-signed: only the bounds see it
    with pytest.raises(PacketError):
        wire.decode(bad)
    r = Reassembler()
    try:
        r.add(bad)
    except PacketError:                   # the pose: refused with the header
        return
    (got,) = r.finish()
    assert got.packet is None and got.rejected == 1


@pytest.mark.parametrize("feature", [1e30, -1e30, 3e38, wire.MAX_FEATURE_ABS, -1e4])
def test_an_absurd_fp32_feature_is_malformed(feature):
    # one CAV's 1e30 made the shipped model fuse no box at all, the ego's own included
    msg = make_queries(3, 16)
    record = bytearray(wire.encode(msg))
    struct.pack_into("<f", record, 80 + 8 * 4 * 3 + 4 * 17, feature)   # query 1, feature 1
    with pytest.raises(PacketError, match="feature"):
        wire.decode(resign(bytes(record)))
    pieces = wire.fragment(msg, mtu_bytes=200)
    assert len(pieces) == 3
    bad = bytearray(pieces[1])
    struct.pack_into("<f", bad, wire.FRAGMENT_HEADER_BYTES + 32 + 4 * 5, feature)
    (got,), rejected = wire.reassemble([pieces[0], resign(bytes(bad)), pieces[2]])
    assert rejected == 0 and got.rejected == 1 and list(got.indices) == [0, 2]


def test_values_within_the_bounds_pass_at_every_precision():
    msg = make_queries(4, 16)
    edge = msg.queries.copy()
    edge[0, 0], edge[1, 1] = 0.99 * wire.MAX_FEATURE_ABS, -0.99 * wire.MAX_FEATURE_ABS
    boxes = msg.boxes.copy()
    boxes[0, :3] = wire.MAX_CENTRE_M
    boxes[1, 3:6] = wire.MAX_BOX_SIZE_M
    boxes[2, 6] = -0.999 * wire.MAX_YAW_RAD      # float32(2 pi) lies above 2 pi
    edgy = QueryPacket(1, 2, 3.0, msg.pose, edge, boxes, msg.scores)
    for precision in ("fp32", "fp16", "int8"):
        got = wire.decode(wire.encode(edgy, precision))
        np.testing.assert_array_equal(got.boxes, boxes)


def test_the_encoder_refuses_what_the_decoder_would():
    good = make_queries(2, 8)
    far = good.boxes.copy()
    far[0, 0] = 2 * wire.MAX_CENTRE_M
    for bad in (QueryPacket(1, 1, 0.0, good.pose, good.queries * 1e30, good.boxes, good.scores),
                QueryPacket(1, 1, 0.0, good.pose, good.queries, far, good.scores),
                QueryPacket(1, 1, 0.0, pose_matrix(2e5, 0.0, 0.0, 0.0), good.queries,
                            good.boxes, good.scores),
                QueryPacket(1, 1, 1e9, good.pose, good.queries, good.boxes, good.scores)):
        for precision in ("fp32", "int8"):
            with pytest.raises(PacketError):
                wire.encode(bad, precision)


def test_the_feature_scan_is_exact_at_its_bound():
    below = np.nextafter(np.float32(wire.MAX_FEATURE_ABS), np.float32(0))
    for n in (1, 2, 7, 64):             # both 64-bit lanes, and the odd last word
        for i in range(n):
            x = np.zeros(n, np.float32)
            x[i] = below
            checks.check_features(x)
            x[i] = -wire.MAX_FEATURE_ABS
            with pytest.raises(PacketError):
                checks.check_features(x)
            x[i] = np.nan
            with pytest.raises(PacketError):
                checks.check_features(x)


# ---------------------------------------------------------------- the expected frame


def test_records_of_another_frame_or_time_are_malformed_when_the_receiver_says_so():
    msg = make_queries(3, 16, frame=70_007)                       # timestamp 12.3 s
    expect = wire.Expected(frame=70_007, time_s=12.3)
    for layout in ("message", "whole_message", "per_fragment"):
        packets = wire.fragment(msg, layout=layout, mtu_bytes=300)
        (got,), rejected = wire.reassemble(packets, expect=expect, mtu_bytes=2000)
        assert rejected == 0 and got.complete, layout
        for other in (wire.Expected(70_008, 12.3), wire.Expected(70_007, 12.4)):
            messages, rejected = wire.reassemble(packets, expect=other, mtu_bytes=2000)
            if layout == "whole_message":       # the frame is in the reassembled record
                (got,) = messages
                assert got.packet is None and ("expected" in got.error or "from" in got.error)
            else:
                assert rejected == len(packets) and messages == []
    # a receiver that takes captures up to 150 ms old: 12.3 s is the frame at 12.4 s's,
    # one captured after the frame or older still is not
    for layout in ("whole_message", "per_fragment"):
        packets = wire.fragment(msg, layout=layout, mtu_bytes=300)
        for time_s, ok in ((12.4, True), (12.45, True), (12.46, False), (12.29, False)):
            aged = wire.Expected(70_007, time_s, max_age_s=0.15)
            messages, _ = wire.reassemble(packets, expect=aged, mtu_bytes=2000)
            assert bool(messages and messages[0].complete) == ok, (layout, time_s)
    # a compact fragment carries the frame modulo 65,536
    assert wire.decode(wire.encode(msg), expect=expect).frame == 70_007
    with pytest.raises(PacketError):
        wire.decode(wire.encode(msg), expect=wire.Expected(70_007 - 65_536, 12.3))


# ---------------------------------------------------------------- reassembler memory


def test_a_packet_longer_than_the_mtu_is_malformed():
    # version 3 took 1,024 open messages of a 1 MB chunk each (~8 GB per reassembler)
    chunk = struct.pack("<BBIHH", wire.MAGIC, wire.VERSION << 4 | 3, 1, 0, 2) + bytes(10**6)
    with pytest.raises(PacketError, match="MTU"):
        Reassembler().add(chunk)
    record = wire.encode(make_queries(2))                   # 2,200 B: fits no 1,398 B MTU
    with pytest.raises(PacketError, match="MTU"):
        Reassembler().add(record)
    Reassembler(mtu_bytes=len(record)).add(record)
    pieces = wire.fragment(make_queries(3, 16), mtu_bytes=300)
    with pytest.raises(PacketError, match="MTU"):
        Reassembler(mtu_bytes=len(pieces[0]) - 1).add(pieces[0])


def test_the_bytes_held_across_open_messages_are_bounded():
    from cosim.wire.reassembly import PACKET_COST_BYTES

    limit = 200_000
    r = Reassembler(max_held_bytes=limit)
    size = wire.DEFAULT_MTU_BYTES - 10
    refused = 0
    for mid in range(1024):                  # 1,024 messages, each opened by one full chunk
        chunk = struct.pack("<BBIHH", wire.MAGIC, wire.VERSION << 4 | 3, mid, 0, 4) + bytes(size)
        try:
            r.add(chunk, sender=mid % 3)
        except PacketError:
            refused += 1
    held = 1024 - refused
    assert held == limit // (size + PACKET_COST_BYTES) and r.held_bytes <= limit
    assert len(r.finish()) == held and r.held_bytes == 0
    r.add(chunk)                              # emptied: room again
    # the default bound: 32 MiB, whatever the input claims
    assert Reassembler().max_held_bytes == 32 * 2**20


# ---------------------------------------------------------------- the scenario's MTU


def test_an_mtu_that_carries_no_query_names_its_key():
    from cosim.core.config import CodecConfig
    from cosim.core.errors import ConfigError

    wire.check_codec(CodecConfig())
    with pytest.raises(ConfigError) as info:
        wire.check_codec(CodecConfig(mtu_bytes=300))          # a 1,056 B fp32 query
    assert info.value.path == "channel.codec.mtu_bytes" and "256-wide fp32" in str(info.value)
    wire.check_codec(CodecConfig(mtu_bytes=300), width=32)    # a narrow model's queries fit
    wire.check_codec(CodecConfig(mtu_bytes=300, layout="whole_message"))   # chunks carry any
    with pytest.raises(ConfigError):
        wire.check_codec(CodecConfig(mtu_bytes=600, precisions=("int8", "fp32")))
