"""The wire layout against its documented table (cosim/wire/format.py), byte for byte.

Round trips cannot see a layout error that the encoder and decoder share (two header
fields swapped in both, column blocks in another order): every record here is packed
by hand from the table, with the offsets and struct formats written out below and
the check values computed by the reference implementations (the xxhash package's
XXH3-64, binascii's CRC-16/CCITT-FALSE), never from the codec's own constants. The
encoder must produce exactly these bytes, and the decoder must read every field of
them back.
"""

from __future__ import annotations

import binascii
import math
import struct

import numpy as np
import pytest
import xxhash
from scipy.spatial.transform import Rotation

from cosim import wire
from cosim.core.errors import PacketError
from cosim.wire import BoxPacket, QueryPacket, Reassembler
from cosim.wire.decoding import read_chunk

# ---------------------------------------------------------------- the documented table

# (offset, little-endian struct format or "i24", field) in the order of the table
FULL_HEADER = (
    (0, "B", "magic"), (1, "B", "version_type"), (2, "B", "precision"), (3, "B", "flags"),
    (4, "I", "message_id"), (8, "I", "agent_id"), (12, "I", "frame"), (16, "H", "k"),
    (18, "H", "first"), (20, "H", "n"), (22, "H", "width"), (24, "d", "timestamp_s"),
    (32, "12f", "pose"),
)
FULL_BODY_AT = 80
FULL_CHECK = "Q"                # XXH3-64, seed 0, of every preceding byte

FRAGMENT_HEADER = (
    (0, "B", "tag"), (1, "H", "message_id"), (3, "B", "agent_id"), (4, "H", "frame"),
    (6, "I", "timestamp_ms"), (10, "I", "kfn"), (14, "i24", "x_mm"), (17, "i24", "y_mm"),
    (20, "i24", "z_mm"), (23, "h", "yaw"), (25, "h", "pitch"), (27, "h", "roll"),
)
FRAGMENT_BODY_AT = 29
FRAGMENT_CHECK = "H"            # CRC-16/CCITT-FALSE of every preceding byte

CHUNK_HEADER = (
    (0, "B", "magic"), (1, "B", "version_type"), (2, "I", "message_id"), (6, "H", "index"),
    (8, "H", "count"),
)
CHUNK_BODY_AT = 10

CODED_HEADER = (
    (0, "B", "magic"), (1, "B", "version_type"), (2, "I", "message_id"), (6, "H", "index"),
    (8, "H", "data"), (10, "H", "count"), (12, "I", "length"),
)
CODED_BODY_AT = 16

MAGIC_BYTE, VERSION_4 = 0xC7, 4
TYPE_QUERY, TYPE_BOX, TYPE_CHUNK, TYPE_CODED = 1, 2, 3, 4
PRECISION_CODE = {"fp32": 0, "fp16": 1, "int8": 2}
ANGLE_UNIT_RAD = 2 * math.pi / 65536


def field_size(fmt: str) -> int:
    return 3 if fmt == "i24" else struct.calcsize("<" + fmt)


def pack(table, values: dict) -> bytearray:
    """A header packed field by field at the table's offsets."""
    out = bytearray(table[-1][0] + field_size(table[-1][1]))
    for offset, fmt, name in table:
        value = values[name]
        if fmt == "i24":
            out[offset:offset + 3] = int(value).to_bytes(3, "little", signed=True)
        elif fmt == "12f":
            struct.pack_into("<12f", out, offset, *value)
        else:
            struct.pack_into("<" + fmt, out, offset, value)
    return out


def signed_full(header: bytes, body: bytes) -> bytes:
    data = bytes(header) + body
    return data + struct.pack("<" + FULL_CHECK, xxhash.xxh3_64_intdigest(data))


def signed_fragment(header: bytes, body: bytes) -> bytes:
    data = bytes(header) + body
    return data + struct.pack("<" + FRAGMENT_CHECK, binascii.crc_hqx(data, 0xFFFF))


@pytest.mark.parametrize("table, body_at", [(FULL_HEADER, FULL_BODY_AT),
                                            (FRAGMENT_HEADER, FRAGMENT_BODY_AT),
                                            (CHUNK_HEADER, CHUNK_BODY_AT),
                                            (CODED_HEADER, CODED_BODY_AT)])
def test_the_table_is_contiguous(table, body_at):
    # the table as transcribed leaves no gap and no overlap, and ends where the body starts
    at = 0
    for offset, fmt, _ in table:
        assert offset == at
        at += field_size(fmt)
    assert at == body_at


# ---------------------------------------------------------------- the messages

# Values that every precision carries exactly: each query's features are int8 steps of
# a power-of-two scale, with one at +-127 (so int8's own scale is that power of two),
# and each step fits fp16's mantissa. Distinct, non-palindromic ids, so a swap or a
# byte-order slip shows.
K, WIDTH = 5, 6
SCALES = np.array([2.0**-4, 2.0**-2, 1.0, 2.0**-7, 2.0**-3], np.float32)
STEPS = np.array([[127, -3, 0, 45, -90, 1],
                  [-127, 8, 64, -1, 2, 100],
                  [5, 127, -17, 33, 0, -2],
                  [0, 0, -127, 0, 0, 9],
                  [12, -34, 56, -78, 127, 90]], np.int8)
FEATURES = (STEPS.astype(np.float32) * SCALES[:, None]).astype(np.float32)
BOXES = np.array([[10.5, -3.25, 0.75, 4.5, 1.875, 1.5, 0.25],
                  [-20.0, 7.5, 1.0, 12.0, 2.5, 3.75, -1.5],
                  [33.125, 40.0, -0.5, 0.5, 0.5, 0.5, 3.0],
                  [-1.0, -2.0, -3.0, 6.0, 2.0, 2.0, -3.0],
                  [0.0, 55.5, 2.0, 8.25, 2.25, 2.75, 1.125]], np.float32)
SCORES = np.array([0.875, 0.75, 0.5, 0.25, 0.125], np.float32)

# the sender's pose: a position of whole millimetres and Z-Y'-X'' angles of whole
# compact units, so the compact fragment carries it without rounding
POSITION_MM = (105_500, -42_250, 1_875)
ANGLE_UNITS = (9_001, -703, 355)       # yaw, pitch, roll
TIME_S, TIME_MS = 12.345, 12_345

FULL_IDS = {"message_id": 0x11223344, "agent_id": 0x00A1B2C3, "frame": 0x00D4E5F6}
FRAGMENT_IDS = {"message_id": 70_001, "agent_id": 203, "frame": 70_007}   # wrap at 65,536


def rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Z-Y'-X'' (intrinsic): Rz(yaw) Ry(pitch) Rx(roll), from scipy, independent of the wire."""
    return Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()


def sender_pose() -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = rotation(*(u * ANGLE_UNIT_RAD for u in ANGLE_UNITS))
    pose[:3, 3] = np.array(POSITION_MM) / 1000.0
    return pose


def query_message(ids: dict, centres: bool) -> QueryPacket:
    boxes = BOXES[:, :3].copy() if centres else BOXES.copy()
    return QueryPacket(ids["agent_id"], ids["frame"], TIME_S, sender_pose(), FEATURES.copy(),
                       boxes, SCORES.copy())


def box_message(ids: dict) -> BoxPacket:
    return BoxPacket(ids["agent_id"], ids["frame"], TIME_S, sender_pose(), BOXES.copy(),
                     SCORES.copy())


def body(kind: str, precision: str, rows: slice = slice(None)) -> bytes:
    """The documented column blocks of items ``rows``: float32 blocks first."""
    if kind == "box":
        return BOXES[rows].astype("<f4").tobytes() + SCORES[rows].astype("<f4").tobytes()
    boxes = BOXES[rows, :3] if kind == "query_centre" else BOXES[rows]
    lead = SCALES[rows].astype("<f4").tobytes() if precision == "int8" else b""
    features = {"fp32": lambda: FEATURES[rows].astype("<f4").tobytes(),
                "fp16": lambda: FEATURES[rows].astype("<f2").tobytes(),
                "int8": lambda: STEPS[rows].astype("i1").tobytes()}[precision]()
    return lead + boxes.astype("<f4").tobytes() + SCORES[rows].astype("<f4").tobytes() + features


KINDS = [("query", "fp32"), ("query", "fp16"), ("query", "int8"), ("query_centre", "fp32"),
         ("query_centre", "fp16"), ("query_centre", "int8"), ("box", "fp32")]


def message(kind: str, ids: dict):
    return box_message(ids) if kind == "box" else query_message(ids, kind == "query_centre")


def full_record(kind: str, precision: str, version: int = VERSION_4) -> bytes:
    rtype = TYPE_BOX if kind == "box" else TYPE_QUERY
    header = pack(FULL_HEADER, {
        "magic": MAGIC_BYTE, "version_type": version << 4 | rtype,
        "precision": PRECISION_CODE[precision], "flags": 1 if kind == "query_centre" else 0,
        **FULL_IDS, "k": K, "first": 0, "n": K, "width": 7 if kind == "box" else WIDTH,
        "timestamp_s": TIME_S,
        "pose": sender_pose()[:3].astype(np.float32).reshape(-1).tolist()})
    return signed_full(header, body(kind, precision))


def compact_fragment(kind: str, precision: str, first: int, n: int) -> bytes:
    tag = (0xE0 | (kind == "query_centre") << 3 | (kind == "box") << 2
           | PRECISION_CODE[precision])
    header = pack(FRAGMENT_HEADER, {
        "tag": tag, "message_id": FRAGMENT_IDS["message_id"] % 65536,
        "agent_id": FRAGMENT_IDS["agent_id"], "frame": FRAGMENT_IDS["frame"] % 65536,
        "timestamp_ms": TIME_MS, "kfn": K | first << 12 | n << 24,
        "x_mm": POSITION_MM[0], "y_mm": POSITION_MM[1], "z_mm": POSITION_MM[2],
        "yaw": ANGLE_UNITS[0], "pitch": ANGLE_UNITS[1], "roll": ANGLE_UNITS[2]})
    return signed_fragment(header, body(kind, precision, slice(first, first + n)))


def chunks(record: bytes, mtu: int, version: int = VERSION_4) -> list[bytes]:
    room = mtu - 10
    count = -(-len(record) // room)
    return [bytes(pack(CHUNK_HEADER, {"magic": MAGIC_BYTE,
                                      "version_type": version << 4 | TYPE_CHUNK,
                                      "message_id": FULL_IDS["message_id"], "index": i,
                                      "count": count}))
            + record[i * room:(i + 1) * room] for i in range(count)]


def item_size(kind: str, precision: str) -> int:
    if kind == "box":
        return 4 * 8
    floats = (4 if kind == "query_centre" else 8) + (precision == "int8")
    return 4 * floats + WIDTH * {"fp32": 4, "fp16": 2, "int8": 1}[precision]


def assert_carries(packet, kind: str, precision: str, ids: dict, rows=slice(None),
                   timestamp_s: float = TIME_S, pose: np.ndarray | None = None) -> None:
    """Every field of a decoded packet is what the hand-packed bytes hold."""
    assert (packet.agent_id, packet.frame, packet.timestamp_s) == (
        ids["agent_id"], ids["frame"], timestamp_s)
    np.testing.assert_array_equal(packet.pose, pose)
    np.testing.assert_array_equal(packet.scores, SCORES[rows])
    if kind == "box":
        assert isinstance(packet, BoxPacket)
        np.testing.assert_array_equal(packet.boxes, BOXES[rows])
        return
    assert isinstance(packet, QueryPacket) and packet.precision == precision
    assert packet.kind == kind
    np.testing.assert_array_equal(packet.boxes, BOXES[rows, :3] if kind == "query_centre"
                                  else BOXES[rows])
    np.testing.assert_array_equal(packet.queries, FEATURES[rows])


def full_pose() -> np.ndarray:
    """What a full record's f32[3, 4] pose rows decode to."""
    pose = np.eye(4)
    pose[:3] = sender_pose()[:3].astype(np.float32)
    return pose


# ---------------------------------------------------------------- full records


def test_the_hand_packed_record_is_the_documented_size():
    for kind, precision in KINDS:
        assert len(full_record(kind, precision)) == 88 + K * item_size(kind, precision)
        assert item_size(kind, precision) == wire.item_bytes(kind, precision, WIDTH)


@pytest.mark.parametrize("kind, precision", KINDS)
def test_the_encoder_writes_the_documented_full_record(kind, precision):
    ours = full_record(kind, precision)
    theirs = wire.encode(message(kind, FULL_IDS), precision, message_id=FULL_IDS["message_id"])
    assert theirs[:FULL_BODY_AT] == ours[:FULL_BODY_AT]                        # header
    assert theirs[FULL_BODY_AT:-8] == ours[FULL_BODY_AT:-8]                    # column blocks
    assert theirs[-8:] == ours[-8:]                                            # XXH3-64
    assert theirs == ours


@pytest.mark.parametrize("kind, precision", KINDS)
def test_the_decoder_reads_every_field_of_a_hand_packed_record(kind, precision):
    record = full_record(kind, precision)
    assert_carries(wire.decode(record), kind, precision, FULL_IDS, pose=full_pose())
    header = wire.read_header(record)
    assert (header.rtype, header.precision, header.message_id, header.agent_id, header.frame,
            header.k, header.first, header.n, header.width, header.timestamp_s) == (
        TYPE_BOX if kind == "box" else TYPE_QUERY, precision, FULL_IDS["message_id"],
        FULL_IDS["agent_id"], FULL_IDS["frame"], K, 0, K, 7 if kind == "box" else WIDTH,
        TIME_S)
    assert header.box_dim == (3 if kind == "query_centre" else 7)
    assert (header.body_start, header.body_stop) == (80, len(record) - 8)
    # the unfragmented layout through the reassembler: the same message
    (got,), rejected = wire.reassemble([record], mtu_bytes=len(record))
    assert rejected == 0 and got.layout == "message" and got.complete
    assert got.message_id == FULL_IDS["message_id"]
    assert_carries(got.packet, kind, precision, FULL_IDS, pose=full_pose())


@pytest.mark.parametrize("version", [v for v in range(16) if v != VERSION_4])
@pytest.mark.parametrize("kind", ["query", "query_centre", "box"])
def test_full_records_of_every_other_version_are_refused(kind, version):
    # versions 1 to 3 were real (3: Fletcher-64; 2: centres only), the rest never were;
    # each record is otherwise valid, its check value correct
    record = full_record(kind, "fp32", version)
    with pytest.raises(PacketError, match="version"):
        wire.decode(record)
    with pytest.raises(PacketError, match="version"):
        Reassembler(mtu_bytes=len(record)).add(record)
    assert wire.decode(full_record(kind, "fp32")).k == K       # version 4 is read


# ---------------------------------------------------------------- compact fragments

# per kind: the MTU that makes fragments of two items, so the message travels as
# items [0, 2), [2, 4), [4, 5)
SPLITS = ((0, 2), (2, 2), (4, 1))


def fragment_mtu(kind: str, precision: str) -> int:
    return 29 + 2 + 2 * item_size(kind, precision)


def fragment_pose() -> np.ndarray:
    """What the compact position and angles decode to: exactly the sender's pose."""
    return sender_pose()


@pytest.mark.parametrize("kind, precision", KINDS)
def test_the_encoder_writes_the_documented_fragments(kind, precision):
    mtu = fragment_mtu(kind, precision)
    theirs = wire.fragment(message(kind, FRAGMENT_IDS), precision, mtu_bytes=mtu,
                           message_id=FRAGMENT_IDS["message_id"])
    assert len(theirs) == len(SPLITS)
    for got, (first, n) in zip(theirs, SPLITS):
        ours = compact_fragment(kind, precision, first, n)
        assert got[:FRAGMENT_BODY_AT] == ours[:FRAGMENT_BODY_AT]           # header
        assert got[FRAGMENT_BODY_AT:-2] == ours[FRAGMENT_BODY_AT:-2]       # column blocks
        assert got[-2:] == ours[-2:]                                       # CRC-16
        assert got == ours


@pytest.mark.parametrize("kind, precision", KINDS)
def test_the_decoder_reads_every_field_of_hand_packed_fragments(kind, precision):
    pieces = [compact_fragment(kind, precision, first, n) for first, n in SPLITS]
    wrapped = {"agent_id": FRAGMENT_IDS["agent_id"], "frame": FRAGMENT_IDS["frame"] % 65536}
    for piece, (first, n) in zip(pieces, SPLITS):
        header = wire.read_header(piece)
        assert (header.message_id, header.agent_id, header.frame, header.k, header.first,
                header.n, header.width, header.precision, header.timestamp_s) == (
            FRAGMENT_IDS["message_id"] % 65536, FRAGMENT_IDS["agent_id"],
            FRAGMENT_IDS["frame"] % 65536, K, first, n, 7 if kind == "box" else WIDTH,
            precision, TIME_MS / 1000)
        assert header.box_dim == (3 if kind == "query_centre" else 7)
        assert (header.body_start, header.body_stop) == (29, len(piece) - 2)
        np.testing.assert_allclose(header.pose, fragment_pose(), atol=1e-12, rtol=0)
        (alone,), rejected = wire.reassemble([piece], sender=9)
        assert rejected == 0 and list(alone.indices) == list(range(first, first + n))
        assert_carries(alone.packet, kind, precision, wrapped, slice(first, first + n),
                       pose=header.pose)
    # all three, in any order: the whole message, in rank order
    (got,), rejected = wire.reassemble(pieces[::-1], sender=9)
    assert rejected == 0 and got.complete and got.layout == "per_fragment"
    assert (got.sender, got.message_id, got.k, got.fragments) == (
        9, FRAGMENT_IDS["message_id"] % 65536, K, 3)
    np.testing.assert_allclose(got.packet.pose, fragment_pose(), atol=1e-12, rtol=0)
    assert_carries(got.packet, kind, precision, wrapped, pose=got.packet.pose)


def test_the_compact_pose_fields_are_position_then_yaw_pitch_roll():
    # one field at a time: each moves the decoded pose as the table says and no other way
    base = {"tag": 0xE0, "message_id": 1, "agent_id": 2, "frame": 3, "timestamp_ms": 4,
            "kfn": 0, "x_mm": 0, "y_mm": 0, "z_mm": 0, "yaw": 0, "pitch": 0, "roll": 0}
    unit = 4096 * ANGLE_UNIT_RAD                # 22.5 degrees
    for name, value, translation, angles in (
            ("x_mm", -8_388_607, (-8388.607, 0, 0), (0, 0, 0)),
            ("y_mm", 1_234, (0, 1.234, 0), (0, 0, 0)),
            ("z_mm", -5, (0, 0, -0.005), (0, 0, 0)),
            ("yaw", 4096, (0, 0, 0), (unit, 0, 0)),
            ("pitch", 4096, (0, 0, 0), (0, unit, 0)),
            ("roll", 4096, (0, 0, 0), (0, 0, unit))):
        piece = signed_fragment(pack(FRAGMENT_HEADER, {**base, name: value}), b"")
        pose = wire.read_header(piece).pose
        np.testing.assert_allclose(pose[:3, 3], translation, atol=1e-9, rtol=0, err_msg=name)
        np.testing.assert_allclose(pose[:3, :3], rotation(*angles), atol=1e-12, rtol=0,
                                   err_msg=name)


def test_an_empty_message_is_one_fragment_of_no_items():
    msg = QueryPacket(FRAGMENT_IDS["agent_id"], FRAGMENT_IDS["frame"], TIME_S, sender_pose(),
                      np.zeros((0, WIDTH), np.float32), np.zeros((0, 7), np.float32),
                      np.zeros(0, np.float32))
    header = pack(FRAGMENT_HEADER, {
        "tag": 0xE0, "message_id": FRAGMENT_IDS["message_id"] % 65536,
        "agent_id": FRAGMENT_IDS["agent_id"], "frame": FRAGMENT_IDS["frame"] % 65536,
        "timestamp_ms": TIME_MS, "kfn": 0, "x_mm": POSITION_MM[0], "y_mm": POSITION_MM[1],
        "z_mm": POSITION_MM[2], "yaw": ANGLE_UNITS[0], "pitch": ANGLE_UNITS[1],
        "roll": ANGLE_UNITS[2]})
    assert wire.fragment(msg, message_id=FRAGMENT_IDS["message_id"]) == [
        signed_fragment(header, b"")]


# ---------------------------------------------------------------- whole-message chunks


@pytest.mark.parametrize("kind, precision", KINDS)
def test_the_encoder_writes_the_documented_chunks(kind, precision):
    record = full_record(kind, precision)
    mtu = 10 + len(record) // 3 + 1         # three chunks, the last one shorter
    ours = chunks(record, mtu)
    theirs = wire.fragment(message(kind, FULL_IDS), precision, mtu_bytes=mtu,
                           layout="whole_message", message_id=FULL_IDS["message_id"])
    assert len(ours) == 3 and [len(c) for c in theirs] == [len(c) for c in ours]
    for got, want in zip(theirs, ours):
        assert got[:CHUNK_BODY_AT] == want[:CHUNK_BODY_AT]
        assert got == want


@pytest.mark.parametrize("kind, precision", KINDS)
def test_the_reassembler_reads_hand_packed_chunks(kind, precision):
    record = full_record(kind, precision)
    mtu = 10 + len(record) // 3 + 1
    ours = chunks(record, mtu)
    for index, chunk in enumerate(ours):
        mid, at, count, part = read_chunk(chunk)
        assert (mid, at, count) == (FULL_IDS["message_id"], index, 3)
        assert part == record[index * (mtu - 10):(index + 1) * (mtu - 10)]
    (got,), rejected = wire.reassemble([ours[2], ours[0], ours[1]], sender=4, mtu_bytes=mtu)
    assert rejected == 0 and got.complete and got.layout == "whole_message"
    assert (got.sender, got.message_id, got.fragments, got.expected) == (
        4, FULL_IDS["message_id"], 3, 3)
    assert_carries(got.packet, kind, precision, FULL_IDS, pose=full_pose())


@pytest.mark.parametrize("version", [v for v in range(16) if v != VERSION_4])
def test_chunks_of_every_other_version_are_refused(version):
    record = full_record("query", "fp32")
    old = chunks(record, 400, version)
    for chunk in old:
        with pytest.raises(PacketError, match="version"):
            Reassembler(mtu_bytes=400).add(chunk)
        with pytest.raises(PacketError):
            read_chunk(chunk)
    # a version 4 chunk carrying a version 1 to 3 record is refused when reassembled
    if version in (1, 2, 3):
        carried = chunks(full_record("query", "fp32", version), 400)
        (got,), rejected = wire.reassemble(carried, mtu_bytes=400)
        assert rejected == 0 and got.packet is None and "version" in got.error


# ---------------------------------------------------------------- coded chunks

def gf_mul(a: int, b: int) -> int:
    """GF(2^8) product modulo x^8 + x^4 + x^3 + x^2 + 1 (0x11D), shift and add: no tables."""
    out = 0
    while b:
        if b & 1:
            out ^= a
        a <<= 1
        if a & 0x100:
            a ^= 0x11D
        b >>= 1
    return out


def gf_inv(a: int) -> int:
    return next(b for b in range(1, 256) if gf_mul(a, b) == 1)


def coded_chunks(record: bytes, mtu: int, parity: int) -> list[bytes]:
    """The documented coded layout, from the table: data pieces of L = ceil(length /
    data) bytes, then parity chunk j = sum over i of 1 / (x_j + y_i) x piece i, with
    x_j = data + j, y_i = i, over the zero-padded pieces."""
    data = -(-len(record) // (mtu - 16))
    length = -(-len(record) // data)
    pieces = [record[i * length:(i + 1) * length] for i in range(data)]
    padded = [p + bytes(length - len(p)) for p in pieces]
    for j in range(parity):
        row = bytearray(length)
        for i, piece in enumerate(padded):
            c = gf_inv((data + j) ^ i)
            for b in range(length):
                row[b] ^= gf_mul(c, piece[b])
        pieces.append(bytes(row))
    return [bytes(pack(CODED_HEADER, {"magic": MAGIC_BYTE,
                                      "version_type": VERSION_4 << 4 | TYPE_CODED,
                                      "message_id": FULL_IDS["message_id"], "index": i,
                                      "data": data, "count": data + parity,
                                      "length": len(record)}))
            + piece for i, piece in enumerate(pieces)]


@pytest.mark.parametrize("kind, precision", [("query", "fp16"), ("box", "fp32")])
def test_the_encoder_writes_the_documented_coded_chunks(kind, precision):
    record = full_record(kind, precision)
    mtu = 16 + len(record) // 3 + 1         # three data chunks, the last one shorter
    ours = coded_chunks(record, mtu, parity=2)       # parity 2/3: ceil(0.667 x 3) = 2
    theirs = wire.fragment(message(kind, FULL_IDS), precision, mtu_bytes=mtu,
                           layout="whole_message", message_id=FULL_IDS["message_id"],
                           parity=2 / 3)
    assert len(ours) == 5 and len(ours[2]) < len(ours[0]) == len(ours[4])
    assert theirs == ours
    assert wire.encoded_bits(K, kind=kind, precision=precision, width=WIDTH,
                             layout="whole_message", mtu_bytes=mtu, parity=2 / 3) == \
        8 * sum(map(len, ours))


@pytest.mark.parametrize("lost", [(0,), (1, 2), (0, 2), (3, 4), ()])
def test_the_reassembler_rebuilds_hand_packed_coded_chunks_from_any_three(lost):
    record = full_record("query", "int8")
    mtu = 16 + len(record) // 3 + 1
    ours = coded_chunks(record, mtu, parity=2)
    arrived = [c for i, c in enumerate(ours) if i not in lost][::-1]     # any order
    (got,), rejected = wire.reassemble(arrived, sender=4, mtu_bytes=mtu)
    assert rejected == 0 and got.complete and got.layout == "whole_message"
    assert (got.fragments, got.expected) == (5 - len(lost), 5)
    assert_carries(got.packet, "query", "int8", FULL_IDS, pose=full_pose())


def test_a_coded_message_with_fewer_than_data_chunks_is_lost_not_an_error():
    record = full_record("query", "fp32")
    mtu = 16 + len(record) // 3 + 1
    ours = coded_chunks(record, mtu, parity=2)
    (got,), rejected = wire.reassemble([ours[0], ours[4]], mtu_bytes=mtu)
    assert rejected == 0 and got.packet is None and got.error is None
    assert (got.fragments, got.expected) == (2, 5)


def test_a_corrupted_parity_chunk_fails_the_record_check_and_is_counted():
    record = full_record("query", "fp32")
    mtu = 16 + len(record) // 3 + 1
    ours = coded_chunks(record, mtu, parity=2)
    bad = bytearray(ours[3])
    bad[40] ^= 0x10
    (got,), rejected = wire.reassemble([ours[0], ours[2], bytes(bad)], mtu_bytes=mtu)
    assert rejected == 0 and got.packet is None and got.rejected == 3
    assert "check" in got.error


@pytest.mark.parametrize("field, value, match", [
    ("data", 0, "not a valid code"), ("count", 256, "not a valid code"),
    ("index", 5, "not a valid code"), ("length", 2, "cannot fill"),
    ("length", 10_000, "does not make|holds")])
def test_coded_chunks_whose_header_lies_are_refused(field, value, match):
    record = full_record("query", "fp32")
    mtu = 16 + len(record) // 3 + 1
    chunk = coded_chunks(record, mtu, parity=2)[1]
    fields = dict(zip([name for _, _, name in CODED_HEADER],
                      struct.unpack_from("<BBIHHHI", chunk)))
    fields[field] = value
    forged = bytes(pack(CODED_HEADER, fields)) + chunk[CODED_BODY_AT:]
    with pytest.raises(PacketError, match=match):
        Reassembler(mtu_bytes=mtu).add(forged)


def test_coded_chunks_of_one_message_must_agree_on_the_code():
    record = full_record("query", "fp32")
    mtu = 16 + len(record) // 3 + 1
    ours = coded_chunks(record, mtu, parity=2)
    other = coded_chunks(record, mtu, parity=1)[3]        # count 4, not 5
    r = Reassembler(mtu_bytes=mtu)
    r.add(ours[0])
    with pytest.raises(PacketError, match="contradicts"):
        r.add(other)
    with pytest.raises(PacketError, match="contradicts"):
        r.add(chunks(record, mtu)[1])                      # a plain chunk of the same id
