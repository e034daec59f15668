"""The V2V wire format: CoCMT query messages and late-fusion box messages as bytes.

A CAV's message for one frame is a set of *records*, each a header, a body of whole
items (queries or boxes) in column blocks, and a check value. It travels in one of
three layouts:

* ``per_fragment`` (the default): the items are split over compact records, each no
  larger than the MTU and each carrying what it needs to be fused alone (sender,
  frame, time, pose, its items' positions), so every fragment that arrives decodes on
  its own and the ego fuses the queries it holds.
* ``whole_message``: one full record cut into byte chunks behind a 10-byte chunk
  header; one lost chunk loses the message (what the peers do; kept for comparison).
* ``message``: one full record, unfragmented (``encode``/``decode``).

Byte layout (version 3, little-endian)
--------------------------------------
Full record (types 1 = query message, 2 = box message), 88 bytes of overhead::

    off size type     field
      0    1 u8       magic 0xC7
      1    1 u8       version << 4 | type
      2    1 u8       precision: 0 fp32, 1 fp16, 2 int8 (boxes: always 0)
      3    1 u8       flags: bit 0 set = queries with their centres only (the paper's
                      message, below); the other bits reserved, 0; boxes: 0
      4    4 u32      message id (chosen by the sender, unique per sender and message)
      8    4 u32      agent id
     12    4 u32      frame
     16    2 u16      k: items in the message
     18    2 u16      first: 0
     20    2 u16      n: k
     22    2 u16      width D of a query feature (boxes: 7)
     24    8 f64      timestamp_s, sim time of capture
     32   48 f32[3,4] pose rows 0..2, sender sensor frame -> world (row 3 is 0 0 0 1)
     80    .          body, n items
    -8     8 u32[2]   Fletcher-64 of every preceding byte: sum1, then sum2

Compact fragment (the ``per_fragment`` layout), 31 bytes of overhead::

    off size type     field
      0    1 u8       tag: 0xE0 | centres << 3 | box << 2 | precision (0xE: a version 3
                      fragment; box 1 for boxes, which are fp32; centres 1 for
                      queries with their centres only)
      1    2 u16      message id mod 65,536
      3    1 u8       agent id (0..255)
      4    2 u16      frame mod 65,536 (the message id tells wrapped frames apart)
      6    4 u32      timestamp, whole milliseconds of sim time (49 days)
     10    4 u32      k (bits 0-11) | first (bits 12-23) | n (bits 24-31): items in
                      the message (<= 4,095), index of this fragment's first item,
                      items in this fragment (<= 255; 0 only when k is 0)
     14    9 i24[3]   sensor position x, y, z, millimetres (|x| <= 8,388.607 m)
     23    6 i16[3]   yaw, pitch, roll (Z-Y'-X''), units of 2 pi / 65,536 rad
     29    .          body, n items; the width D follows from its length and n
    -2     2 u16      CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, = binascii.crc_hqx)
                      of every preceding byte

Bodies, column blocks (float32 blocks first, so every float32 block starts on a
4-byte boundary whatever n and D are)::

    queries, int8 only: scales  n   x f32   per-query scale, feature = int8 x scale
                        boxes   n x 7 f32   the query's box as its sender refined it:
                                            x, y, z, l, w, h, yaw, sender sensor frame
                        scores  n   x f32   foreground probability in [0, 1]
                        features n x D      f32 (fp32), f16 (fp16) or i8 (int8)
    boxes:              boxes   n x 7 f32   x, y, z, l, w, h, yaw, sender frame
                        scores  n   x f32

    queries with their centres only (flag bit 0, kind ``query_centre``): as above with
                        centres n x 3 f32   in place of the boxes

A query travels with its box and score, so the ego starts from what the sender
concluded (its centre places the query; its size and yaw are the co-heads' prior)
and refines it from what the fused queries add. The paper's message sends the centre
alone (``query_centre``, 16 B less per query; the ego's fusion then reads size and yaw
from the query). Boxes, centres and scores stay float32 at every precision: fp16 would
round a centre 60 m away to 3 cm, and together they are 32 of a query's 1,056 bytes. A
fp32 query is 1,056 B (centres only: 1,040 B), fp16 544 B (528 B), int8 292 B (276 B);
a box 32 B. Version 2 records (the centres-only body alone) are refused.

Whole-message chunk (type 3), 10 bytes of header, no check value of its own (the
Fletcher-64 of the record it carries checks the reassembled bytes)::

      0    1 u8   magic 0xC7
      1    1 u8   version << 4 | 3
      2    4 u32  message id
      6    2 u16  index
      8    2 u16  count
     10    .      bytes [index * (mtu - 10), ...) of the encoded full record

What the compact fragment rounds, and why it may
------------------------------------------------
Position to the millimetre (error <= 0.5 mm per axis; float32 itself steps by 1 mm at
8 km). Each angle to 2 pi / 65,536 = 9.6e-5 rad (error <= 4.8e-5 rad); the rotation
rebuilt from the three is exactly orthonormal and within 1.5e-4 rad of the sent one,
so a point 60 m away moves at most 60 x 1.44e-4 + 0.9e-3 = 9.5 mm (2.9 mm + 0.9 mm for
the yaw-only poses of a flat road network). The timestamp to the millisecond (SUMO
steps are whole milliseconds, so no error there). The frame and message id wrap at
65,536; the decoder returns them modulo 65,536. Messages that do not fit (a sender
beyond +-8.39 km, an agent id above 255, k above 4,095) raise PacketError and must
travel ``whole_message``. The full record keeps float32 poses (0.5 mm at 8 km, 1e-7
in rotation) and a float64 timestamp.

Check values. The compact fragment's CRC-16 detects every burst of up to 16 bits and
every odd number of flipped bits, and misses random corruption with p ~ 1.5e-5; a
32-bit check would cost 2 of the 31 bytes that keep per-fragment overhead under 3 %,
and every packet already passed the 802.11p frame's CRC-32, so this one guards the
end-to-end path (transport, reassembly, splices). The full record's Fletcher-64 (two
sums of the little-endian 32-bit words modulo 2^32 - 1, the last word zero-padded)
misses random corruption with p ~ 2^-64 and detects every change within two adjacent
words, except a word turning from 0x00000000 into 0xFFFFFFFF or back (an all-ones
float32 word is a NaN, which the value checks catch). It is used instead of CRC-32
because zlib's CRC-32 runs at 2-4 GB/s here and sat twice on a 52 KB message's
encode + decode path (capping it near 1 GB/s); the Fletcher sums vectorise (a numba
kernel, 3-4x faster than zlib.crc32 here), and the same pass checks that the record's
float32 values are finite and its scores probabilities. Both kernels compile once and
are cached on disk by numba.

Sizes for 50 fp32 queries (422,400 bit of payload: 416,000 of features, centres and
scores and 6,400 of sizes and yaws; MTU 1,398 B): whole-message 426,224 bit in 39
packets (+0.90 %); per-fragment 434,800 bit in 50 packets (+2.94 %). With centres only
(the paper's 416,000 bit): 419,744 bit in 38 packets and 428,400 bit in 50.
:func:`encoded_bits` gives the exact figure for any k, precision, layout and MTU, and
:func:`fit_k` the largest k within a budget.

Checks: :func:`decode` and :class:`Reassembler` raise only PacketError. Lengths are
compared with the header before anything is allocated; k, D and the chunk count are
bounded; the check value is verified before any value is read; then the values
themselves (finite, scores in [0, 1], a rigid pose, non-negative scales and box
sizes). The reassembler (cosim/wire/reassembly.py) checks headers and check values as
packets arrive and the values of a message's fragments together in ``finish``.
"""

from __future__ import annotations

import functools
import math
import struct

from dataclasses import dataclass
from typing import Literal, NamedTuple, Union

import numpy as np

from cosim.wire.checks import (CRC_TABLES, crc16, crc16_rows_kernel, finite_words,
                             fletcher_tail, probability_words, scan_words)
from cosim.core.errors import PacketError

Precision = Literal["fp32", "fp16", "int8"]
Layout = Literal["per_fragment", "whole_message", "message"]
Kind = Literal["query", "query_centre", "box"]

VERSION = 3
MAGIC = 0xC7
FRAGMENT_TAG = 0xE0            # high nibble of a compact fragment's first byte
DEFAULT_MTU_BYTES = 1398       # GeoNetworking payload limit
HEADER_BYTES = 80
CHECK_BYTES = 8
RECORD_OVERHEAD_BYTES = HEADER_BYTES + CHECK_BYTES
FRAGMENT_HEADER_BYTES = 29
FRAGMENT_CHECK_BYTES = 2
FRAGMENT_OVERHEAD_BYTES = FRAGMENT_HEADER_BYTES + FRAGMENT_CHECK_BYTES
CHUNK_HEADER_BYTES = 10
MAX_FRAGMENT_ITEMS = 0xFF      # n is 8 bits
MAX_FRAGMENTED_K = 0xFFF       # k and first are 12 bits
MAX_FRAGMENT_AGENT = 0xFF
POSITION_STEP_M = 1e-3
ANGLE_STEP_RAD = 2 * math.pi / 65536
MAX_POSITION_M = (2**23 - 1) * POSITION_STEP_M
BOX_DIM = 7

_T_QUERY, _T_BOX, _T_CHUNK = 1, 2, 3
_T_QUERY_FRAG, _T_BOX_FRAG = 6, 7        # Header.rtype of compact fragments (not on the wire)
_PRECISIONS: tuple[Precision, ...] = ("fp32", "fp16", "int8")
_FEATURE_DTYPE = {"fp32": np.dtype("<f4"), "fp16": np.dtype("<f2"), "int8": np.dtype("i1")}
_HEADER = struct.Struct("<BBBBIIIHHHHd")    # up to and including timestamp_s (32 B)
_FRAG = struct.Struct("<BHBHII")             # up to and including k | first | n (14 B)
_CHUNK = struct.Struct("<BBIHH")
_CHECK = struct.Struct("<II")
_CRC16 = struct.Struct("<H")
_F4 = np.dtype("<f4")
_U4 = np.dtype("<u4")
_ORTHO_TOL = 1e-4
_U16 = 0xFFFF
_U32 = 0xFFFFFFFF


@dataclass(frozen=True, eq=False)
class QueryPacket:
    """One CAV's CoCMT queries for one frame: top-k features, their boxes and scores.

    ``queries`` (k, D) float32, ``boxes`` (k, 7) float32 x, y, z, l, w, h, yaw (metres,
    radians) in the sender's sensor frame, the box each query's sender refined (its
    centre places the query), or (k, 3) the centres alone (the paper's message);
    ``scores`` (k,) float32 probabilities, ``pose`` (4, 4) float64 sender sensor ->
    world. ``precision`` records how the features travelled.
    """

    agent_id: int
    frame: int
    timestamp_s: float
    pose: np.ndarray
    queries: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray
    precision: Precision = "fp32"

    @property
    def k(self) -> int:
        return len(self.scores)

    @property
    def centres(self) -> np.ndarray:
        """(k, 3) the boxes' centres, where the queries sit."""
        return self.boxes[:, :3]

    @property
    def kind(self) -> Kind:
        return "query" if np.shape(self.boxes)[-1] == BOX_DIM else "query_centre"


@dataclass(frozen=True, eq=False)
class BoxPacket:
    """Late fusion: one CAV's detections, ``boxes`` (n, 7) and ``scores`` (n,), sender frame."""

    agent_id: int
    frame: int
    timestamp_s: float
    pose: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray

    @property
    def k(self) -> int:
        return len(self.scores)


Packet = Union[QueryPacket, BoxPacket]


# ---------------------------------------------------------------- sizes


def item_bytes(kind: Kind = "query", precision: Precision = "fp32", width: int = 256) -> int:
    """Bytes one query (or box) adds to a record body."""
    if kind == "box":
        return 4 * (BOX_DIM + 1)
    if precision not in _FEATURE_DTYPE:
        raise ValueError(f"unknown precision {precision!r} (accepted: {', '.join(_PRECISIONS)})")
    if kind not in ("query", "query_centre"):
        raise ValueError(f"unknown kind {kind!r} (accepted: query, query_centre, box)")
    scale = 4 if precision == "int8" else 0
    return scale + 4 * (_box_dim(kind) + 1) + width * _FEATURE_DTYPE[precision].itemsize


def _record_kind(is_box: bool, centres_only: bool) -> Kind:
    return "box" if is_box else ("query_centre" if centres_only else "query")


def _box_dim(kind: Kind) -> int:
    """Floats of a query's box block: the whole box, or its centre alone."""
    return 3 if kind == "query_centre" else BOX_DIM


def items_per_fragment(kind: Kind = "query", precision: Precision = "fp32", width: int = 256,
                       mtu_bytes: int = DEFAULT_MTU_BYTES) -> int:
    """Whole items that fit one compact fragment (at most 255); 0 when not even one does."""
    fit = (mtu_bytes - FRAGMENT_OVERHEAD_BYTES) // item_bytes(kind, precision, width)
    return max(0, min(MAX_FRAGMENT_ITEMS, fit))


def fragment_count(k: int, *, kind: Kind = "query", precision: Precision = "fp32",
                   width: int = 256, layout: Layout = "per_fragment",
                   mtu_bytes: int = DEFAULT_MTU_BYTES) -> int:
    """Packets a message of k items becomes (1 for the unfragmented ``message`` layout)."""
    if layout == "message":
        return 1
    if layout == "per_fragment":
        per = items_per_fragment(kind, precision, width, mtu_bytes)
        if per == 0:
            raise ValueError(f"an MTU of {mtu_bytes} B cannot carry one {precision} {kind}")
        return max(1, -(-k // per))
    if layout == "whole_message":
        room = mtu_bytes - CHUNK_HEADER_BYTES
        if room <= 0:
            raise ValueError(f"an MTU of {mtu_bytes} B cannot carry a chunk")
        return -(-(RECORD_OVERHEAD_BYTES + k * item_bytes(kind, precision, width)) // room)
    raise ValueError(f"unknown layout {layout!r}")


def encoded_bits(k: int, *, kind: Kind = "query", precision: Precision = "fp32",
                 width: int = 256, layout: Layout = "per_fragment",
                 mtu_bytes: int = DEFAULT_MTU_BYTES) -> int:
    """Exact bits on the wire for a message of k items: every header, chunk and check."""
    body = k * item_bytes(kind, precision, width)
    count = fragment_count(k, kind=kind, precision=precision, width=width, layout=layout,
                           mtu_bytes=mtu_bytes)
    if layout == "per_fragment":
        return 8 * (count * FRAGMENT_OVERHEAD_BYTES + body)
    if layout == "whole_message":
        return 8 * (RECORD_OVERHEAD_BYTES + body + count * CHUNK_HEADER_BYTES)
    return 8 * (RECORD_OVERHEAD_BYTES + body)


def fit_k(budget_bits: float, k_max: int, *, precisions: tuple[Precision, ...] = ("fp32",),
          kind: Kind = "query", width: int = 256, layout: Layout = "per_fragment",
          mtu_bytes: int = DEFAULT_MTU_BYTES) -> tuple[int, Precision, int]:
    """The largest k <= k_max (and a precision) whose encoded size fits ``budget_bits``.

    ``precisions`` is in order of preference: the first that carries all k_max items
    wins, so spare bandwidth buys fidelity; otherwise the one carrying the most items
    (the earlier on a tie), since a missing query costs more AP than a coarse one.
    Returns (k, precision, bits). When not even an empty message fits, returns
    (0, precisions[0], 0): send nothing. In the ``per_fragment`` layout k is at most
    4,095, what a compact fragment can number.
    """
    if not precisions:
        raise ValueError("precisions must name at least one precision")
    if layout == "per_fragment":
        k_max = min(k_max, MAX_FRAGMENTED_K)
    best: tuple[int, Precision, int] | None = None
    for precision in precisions:
        def bits(k: int) -> int:
            return encoded_bits(k, kind=kind, precision=precision, width=width, layout=layout,
                                mtu_bytes=mtu_bytes)
        try:
            if bits(0) > budget_bits:
                continue
        except ValueError:          # the MTU cannot carry this precision at all
            continue
        lo, hi = 0, k_max           # bits(lo) fits; find the largest k that does
        while lo < hi:
            mid = (lo + hi + 1) // 2
            if bits(mid) <= budget_bits:
                lo = mid
            else:
                hi = mid - 1
        if lo == k_max:
            return lo, precision, bits(lo)
        if best is None or lo > best[0]:
            best = (lo, precision, bits(lo))
    return best if best is not None else (0, precisions[0], 0)


# ---------------------------------------------------------------- check values


def _scan(view: memoryview, floats: tuple[int, int], scores: tuple[int, int]
          ) -> tuple[tuple[int, int], str]:
    """(Fletcher sums, "" or what is wrong with the values) of a full record's bytes
    before its check value; ``floats`` and ``scores`` are word ranges."""
    s1, s2, finite, probabilities = scan_words(np.frombuffer(view, _U4, len(view) // 4),
                                                 *floats, *scores)
    problem = ("" if finite else "a float value is not finite") or \
        ("" if probabilities else "scores are not probabilities in [0, 1]")
    return fletcher_tail((s1, s2), view), problem


def _value_words(rtype: int, precision: Precision, n: int, width: int, box_dim: int = BOX_DIM
                 ) -> tuple[tuple[int, int], tuple[int, int]]:
    """Word ranges of a full record's float32 values that travel verbatim (all of a
    fp32 body; scales, boxes and scores otherwise) and of its scores."""
    at = HEADER_BYTES // 4
    if rtype == _T_BOX:
        return (at, at + 8 * n), (at + 7 * n, at + 8 * n)
    lead = n if precision == "int8" else 0
    floats = (box_dim + 1) * n + (n * width if precision == "fp32" else lead)
    return (at, at + floats), (at + lead + box_dim * n, at + lead + (box_dim + 1) * n)


def _finite(array: np.ndarray) -> bool:
    """Exact: every element of a float array is finite."""
    if array.dtype == _F4 and array.flags.c_contiguous:
        return bool(finite_words(array.reshape(-1).view(_U4)))
    return bool(np.isfinite(array).all())


# ---------------------------------------------------------------- poses


def _check_pose(pose: np.ndarray) -> bool:
    """A finite rigid transform: orthonormal rotation, last row 0 0 0 1 (plain floats: fast)."""
    if pose.shape != (4, 4):
        return False
    r = pose.tolist()
    if not math.isfinite(sum(r[0]) + sum(r[1]) + sum(r[2]) + sum(r[3])):
        return False                 # a NaN or an infinity anywhere makes the sum non-finite
    if max(abs(r[3][0]), abs(r[3][1]), abs(r[3][2]), abs(r[3][3] - 1.0)) > _ORTHO_TOL:
        return False
    for i in range(3):
        for j in range(i, 3):
            dot = r[0][i] * r[0][j] + r[1][i] * r[1][j] + r[2][i] * r[2][j]
            if abs(dot - (1.0 if i == j else 0.0)) > _ORTHO_TOL:
                return False
    return True


def _compact_pose(pose: np.ndarray) -> bytes:
    """15 bytes of a checked rigid pose: position in mm (i24), Z-Y'-X'' angles (i16)."""
    r = pose.tolist()
    if max(abs(r[0][3]), abs(r[1][3]), abs(r[2][3])) > MAX_POSITION_M:
        raise PacketError(f"a sender position beyond +-{MAX_POSITION_M:.3f} m cannot travel "
                          f"per fragment: use the whole_message layout")
    pitch = math.asin(max(-1.0, min(1.0, -r[2][0])))
    if math.hypot(r[0][0], r[1][0]) > 1e-9:
        yaw, roll = math.atan2(r[1][0], r[0][0]), math.atan2(r[2][1], r[2][2])
    else:                            # pitch +-90 deg: only yaw -+ roll is defined; roll = 0
        yaw, roll = math.atan2(-r[0][1], r[1][1]), 0.0
    out = b"".join(round(r[i][3] / POSITION_STEP_M).to_bytes(3, "little", signed=True)
                   for i in range(3))
    angles = [(round(a / ANGLE_STEP_RAD) + 32768) % 65536 - 32768 for a in (yaw, pitch, roll)]
    return out + struct.pack("<hhh", *angles)


@functools.lru_cache(maxsize=256)
def _pose_of_compact(raw: bytes) -> np.ndarray:
    """The float64 pose of 15 compact bytes; every value decodes to a rigid transform."""
    x, y, z = (int.from_bytes(raw[3 * i:3 * i + 3], "little", signed=True) * POSITION_STEP_M
               for i in range(3))
    yaw, pitch, roll = (a * ANGLE_STEP_RAD for a in struct.unpack_from("<hhh", raw, 9))
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    pose = np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr, x],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr, y],
                     [-sp, cp * sr, cp * cr, z],
                     [0.0, 0.0, 0.0, 1.0]])
    pose.flags.writeable = False
    return pose


@functools.lru_cache(maxsize=256)
def _pose_of_full(raw: bytes) -> np.ndarray:
    """The checked float64 pose of 48 header bytes; cached, as a message's chunks share it."""
    pose = np.zeros((4, 4))
    pose[:3] = np.frombuffer(raw, _F4, 12).reshape(3, 4)           # (3, 4) rows of the pose
    pose[3, 3] = 1.0
    if not _check_pose(pose):
        raise PacketError("pose is not a finite rigid transform")
    pose.flags.writeable = False
    return pose


# ---------------------------------------------------------------- encoding


@functools.lru_cache(maxsize=256)
def _pose_bytes(raw: bytes) -> tuple[bytes, bytes | None]:
    """(48 B float32 rows, 15 B compact form or None when out of its range) of a
    float64 pose given as its 128 bytes; cached, as a sender's pose recurs per method."""
    pose = np.frombuffer(raw, np.float64).reshape(4, 4)
    if not _check_pose(pose):
        raise PacketError("pose must be a finite rigid 4x4 transform")
    try:
        compact = _compact_pose(pose)
    except PacketError:
        compact = None
    return pose[:3].astype(_F4).tobytes(), compact


def _context(msg: Packet) -> tuple[int, int, float, tuple[bytes, bytes | None]]:
    """Validated (agent, frame, timestamp, pose bytes) of a message about to be encoded."""
    if not (0 <= int(msg.agent_id) <= _U32 and 0 <= int(msg.frame) <= _U32):
        raise PacketError("agent_id and frame must fit an unsigned 32-bit integer")
    ts = float(msg.timestamp_s)
    if not (math.isfinite(ts) and ts >= 0.0):
        raise PacketError(f"timestamp_s must be finite and >= 0, got {ts!r}")
    try:
        pose = np.ascontiguousarray(msg.pose, dtype=np.float64)
    except (TypeError, ValueError):
        raise PacketError("pose must be a finite rigid 4x4 transform") from None
    if pose.shape != (4, 4):
        raise PacketError("pose must be a finite rigid 4x4 transform")
    return int(msg.agent_id), int(msg.frame), ts, _pose_bytes(pose.tobytes())


def _blocks(msg: Packet, precision: Precision, scanned: bool = False
            ) -> tuple[int, int, list[np.ndarray]]:
    """(type, width, column blocks with k rows each) of a validated message. With
    ``scanned``, the float32 blocks that travel verbatim are left for the scan of the
    encoded record to check (one pass instead of one per block)."""
    if isinstance(msg, BoxPacket):
        if precision != "fp32":
            raise ValueError("box messages travel at fp32 only")
        boxes = np.ascontiguousarray(msg.boxes, dtype=_F4)
        scores = np.ascontiguousarray(msg.scores, dtype=_F4)
        if boxes.ndim != 2 or boxes.shape[1] != BOX_DIM or scores.shape != (len(boxes),):
            raise PacketError(f"boxes must be (n, 7) with scores (n,), got {boxes.shape}, "
                              f"{scores.shape}")
        _check_boxes(boxes, scanned)
        if not scanned:
            _check_scores(scores)
        return _T_BOX, BOX_DIM, [boxes, scores]
    if precision not in _FEATURE_DTYPE:
        raise ValueError(f"unknown precision {precision!r} (accepted: {', '.join(_PRECISIONS)})")
    queries = np.ascontiguousarray(msg.queries, dtype=_F4)
    boxes = np.ascontiguousarray(msg.boxes, dtype=_F4)
    scores = np.ascontiguousarray(msg.scores, dtype=_F4)
    if (queries.ndim != 2 or boxes.ndim != 2 or len(boxes) != len(queries)
            or boxes.shape[1] not in (3, BOX_DIM) or scores.shape != (len(queries),)):
        raise PacketError(f"queries (k, D), boxes (k, 7) or centres (k, 3), scores (k,) "
                          f"expected, got {queries.shape}, {boxes.shape}, {scores.shape}")
    _check_boxes(boxes, scanned)
    if not scanned:
        _check_scores(scores)
    if precision == "fp32":
        if not (scanned or _finite(queries)):
            raise PacketError("queries must be finite")
        return _T_QUERY, queries.shape[1], [boxes, scores, queries]
    if not _finite(queries):
        raise PacketError("queries must be finite")
    if precision == "fp16":
        if queries.size and np.abs(queries).max() > 65504.0:
            raise PacketError("a query feature exceeds the fp16 range")
        return _T_QUERY, queries.shape[1], [boxes, scores, queries.astype("<f2")]
    peak = np.abs(queries).max(axis=1) if queries.shape[1] else np.zeros(len(queries), _F4)
    scales = (peak / 127.0).astype(_F4)
    safe = np.where(scales > 0, scales, 1.0).astype(_F4)
    ints = np.clip(np.rint(queries / safe[:, None]), -127, 127).astype("i1")
    return _T_QUERY, queries.shape[1], [scales, boxes, scores, ints]


def _check_boxes(boxes: np.ndarray, scanned: bool) -> None:
    """Finite (unless ``scanned``: the record's scan checks that) with non-negative
    sizes; (n, 3) centres have no sizes to check."""
    if not ((scanned or _finite(boxes)) and (not boxes[:, 3:6].size or boxes[:, 3:6].min() >= 0)):
        raise PacketError("boxes must be finite with non-negative sizes")


def _check_scores(scores: np.ndarray) -> None:
    if scores.dtype == _F4 and scores.flags.c_contiguous:
        ok = probability_words(scores.view(_U4))
    else:          # min/max are NaN when any score is, and NaN fails both comparisons
        ok = not scores.size or (scores.min() >= 0.0 and scores.max() <= 1.0)
    if not ok:
        raise PacketError("scores must be probabilities in [0, 1]")


def _bytes_of(block: np.ndarray) -> memoryview:
    return memoryview(block.reshape(-1).view(np.uint8))   # C-contiguous blocks: no copy


def _prepare(msg: Packet, precision: Precision, message_id: int, scanned: bool = False):
    if not 0 <= message_id <= _U32:
        raise ValueError("message_id must fit an unsigned 32-bit integer")
    context = _context(msg)
    rtype, width, blocks = _blocks(msg, precision, scanned)
    k = len(blocks[0])
    if k > _U16 or width > _U16:
        raise PacketError(f"k = {k} and D = {width} must each be at most {_U16}")
    return context, rtype, width, blocks, k


def _kind_of(msg: Packet) -> Kind:
    return "box" if isinstance(msg, BoxPacket) else msg.kind


def _full_record(rtype: int, precision: Precision, message_id: int, context: tuple, k: int,
                 width: int, blocks: list[np.ndarray], kind: Kind) -> bytes:
    agent, frame, ts, (pose_bytes, _) = context
    at = HEADER_BYTES
    out = bytearray(at + sum(b.nbytes for b in blocks) + CHECK_BYTES)
    flags = 1 if kind == "query_centre" else 0
    _HEADER.pack_into(out, 0, MAGIC, VERSION << 4 | rtype, _PRECISIONS.index(precision), flags,
                      message_id, agent, frame, k, 0, k, width, ts)
    out[32:at] = pose_bytes
    for block in blocks:
        out[at:at + block.nbytes] = _bytes_of(block)
        at += block.nbytes
    words = _value_words(rtype, precision, k, width, _box_dim(kind))
    sums, problem = _scan(memoryview(out)[:at], *words)
    if problem:
        raise PacketError(f"cannot encode: {problem}")
    _CHECK.pack_into(out, at, *sums)
    return bytes(out)


def encode(msg: Packet, precision: Precision = "fp32", *, message_id: int = 0) -> bytes:
    """One unfragmented full record (the ``message`` layout), read back by :func:`decode`."""
    context, rtype, width, blocks, k = _prepare(msg, precision, message_id, scanned=True)
    return _full_record(rtype, precision, message_id, context, k, width, blocks, _kind_of(msg))


def fragment(msg: Packet, precision: Precision = "fp32", *, mtu_bytes: int = DEFAULT_MTU_BYTES,
             layout: Layout = "per_fragment", message_id: int = 0) -> list[bytes]:
    """The packets of one message, each at most ``mtu_bytes`` long, in send order.

    Per-fragment records hold whole items, the best-scored first when the message is
    sorted by score, so a sender whose last fragments miss the deadline loses its
    weakest queries.
    """
    if layout == "message":
        return [encode(msg, precision, message_id=message_id)]
    context, rtype, width, blocks, k = _prepare(msg, precision, message_id,
                                                scanned=layout == "whole_message")
    kind = _kind_of(msg)
    count = fragment_count(k, kind=kind, precision=precision, width=width, layout=layout,
                           mtu_bytes=mtu_bytes)
    if count > _U16:
        raise ValueError(f"{count} fragments exceed the {_U16} a message may have")
    if layout == "whole_message":
        record = _full_record(rtype, precision, message_id, context, k, width, blocks, kind)
        room = mtu_bytes - CHUNK_HEADER_BYTES
        return [_CHUNK.pack(MAGIC, VERSION << 4 | _T_CHUNK, message_id, i, count)
                + record[i * room:(i + 1) * room] for i in range(count)]
    if layout != "per_fragment":
        raise ValueError(f"unknown layout {layout!r}")
    agent, frame, ts, (_, pose_bytes) = context
    if pose_bytes is None:
        raise PacketError(f"a sender position beyond +-{MAX_POSITION_M:.3f} m cannot travel "
                          f"per fragment: use the whole_message layout")
    if agent > MAX_FRAGMENT_AGENT or k > MAX_FRAGMENTED_K:
        raise PacketError(f"agent id {agent} (<= {MAX_FRAGMENT_AGENT}) or k = {k} "
                          f"(<= {MAX_FRAGMENTED_K}) does not fit a compact fragment: use the "
                          f"whole_message layout")
    ts_ms = round(ts * 1000.0)
    if ts_ms > _U32:
        raise PacketError(f"timestamp {ts} s does not fit a compact fragment")
    tag = (FRAGMENT_TAG | (8 if kind == "query_centre" else 0) | (4 if rtype == _T_BOX else 0)
           | _PRECISIONS.index(precision))
    header = np.frombuffer(_FRAG.pack(tag, message_id & _U16, agent, frame & _U16, ts_ms, 0)
                           + pose_bytes, np.uint8)
    per = items_per_fragment(kind, precision, width, mtu_bytes)
    full, last = divmod(k, per)
    groups = [(0, full, per)] if full else []           # (first item, fragments, n each)
    if last or not k:
        groups.append((full * per, 1, last))
    packets: list[bytes] = []
    for start, rows, n in groups:       # every fragment of a group at once, as (rows, size)
        size = FRAGMENT_OVERHEAD_BYTES + n * item_bytes(kind, precision, width)
        out = np.empty((rows, size), np.uint8)
        out[:, :FRAGMENT_HEADER_BYTES] = header
        firsts = start + n * np.arange(rows, dtype=np.uint32)
        kfn = (k | firsts << 12 | n << 24).astype("<u4")
        out[:, 10:14] = kfn.view(np.uint8).reshape(rows, 4)
        at = FRAGMENT_HEADER_BYTES
        for block in blocks:
            if not block.nbytes:
                continue
            part = n * (block.nbytes // k)              # this block's bytes per fragment
            out[:, at:at + part] = block[start:start + rows * n].reshape(-1).view(
                np.uint8).reshape(rows, part)
            at += part
        crcs = crc16_rows_kernel(out, size - FRAGMENT_CHECK_BYTES, CRC_TABLES)
        out[:, -FRAGMENT_CHECK_BYTES:] = crcs.astype("<u2").view(np.uint8).reshape(rows, 2)
        data = out.tobytes()
        packets += [data[i * size:(i + 1) * size] for i in range(rows)]
    return packets


# ---------------------------------------------------------------- decoding


def _as_view(data: object) -> memoryview:
    if type(data) is memoryview and data.format == "B" and data.ndim == 1:
        return data
    try:
        return memoryview(data).cast("B")            # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise PacketError("a packet must be a contiguous bytes-like object") from None


class Header(NamedTuple):
    """The checked header of a record. ``context`` is the bytes every record of one
    message repeats (all but first and n), compared to match fragments; the body
    lies in bytes [body_start, body_stop) of the record. ``value_error`` is None for a
    compact fragment (its values are checked with its message's other fragments);
    for a full record, whose float32 values the check-value pass also read, it is ""
    or what is wrong with them, raised when the body is read."""

    rtype: int
    precision: Precision
    message_id: int
    agent_id: int
    frame: int
    k: int
    first: int
    n: int
    width: int
    timestamp_s: float
    context: bytes
    pose: np.ndarray
    body_start: int
    body_stop: int
    value_error: str | None = None
    box_dim: int = BOX_DIM       # floats of a query's box block: 7, or 3 for centres only

    @property
    def is_box(self) -> bool:
        return self.rtype in (_T_BOX, _T_BOX_FRAG)

    @property
    def is_message(self) -> bool:
        return self.rtype in (_T_QUERY, _T_BOX)


def read_header(data: bytes | bytearray | memoryview, *, max_items: int = 1024,
                max_width: int = 1024) -> Header:
    """Every check of a record but its body's values: limits, lengths, check value, pose."""
    view = _as_view(data)
    if len(view) and view[0] >> 4 == FRAGMENT_TAG >> 4:
        return _read_fragment_header(view, max_items, max_width)
    size = len(view)
    if size < RECORD_OVERHEAD_BYTES:
        raise PacketError(f"truncated: {size} B is shorter than the {RECORD_OVERHEAD_BYTES} B "
                          f"header and check value")
    magic, vt, pcode, flags, mid, agent, frame, k, first, n, width, ts = \
        _HEADER.unpack_from(view, 0)
    if magic != MAGIC:
        raise PacketError(f"bad magic 0x{magic:02X}")
    if vt >> 4 != VERSION:
        raise PacketError(f"version {vt >> 4} is not the supported {VERSION}")
    rtype = vt & 0x0F
    if rtype not in (_T_QUERY, _T_BOX):
        raise PacketError(f"packet type {rtype} is not a record")
    is_box = rtype == _T_BOX
    if pcode >= len(_PRECISIONS) or flags > (0 if is_box else 1):
        raise PacketError(f"bad precision {pcode} or flags {flags}")
    precision = _PRECISIONS[pcode]
    kind = _record_kind(is_box, bool(flags))
    if is_box and (precision != "fp32" or width != BOX_DIM):
        raise PacketError("a box record must be fp32 with width 7")
    if k > max_items or width > max_width:
        raise PacketError(f"k = {k} or D = {width} exceeds the limits {max_items} / {max_width}")
    if first != 0 or n != k:
        raise PacketError(f"items [{first}, {first + n}) are not the message's {k}")
    per_item = item_bytes(kind, precision, width)
    if size != RECORD_OVERHEAD_BYTES + n * per_item:
        raise PacketError(f"length {size} B does not match {n} items of {per_item} B")
    box_dim = _box_dim(kind)
    sums, problem = _scan(view[:size - CHECK_BYTES],
                          *_value_words(rtype, precision, n, width, box_dim))
    if sums != _CHECK.unpack_from(view, size - CHECK_BYTES):
        raise PacketError("checksum mismatch")
    if not (math.isfinite(ts) and ts >= 0.0):
        raise PacketError(f"timestamp {ts!r} is not a sim time")
    pose = _pose_of_full(bytes(view[32:HEADER_BYTES]))
    context = bytes(view[1:18]) + bytes(view[22:HEADER_BYTES])
    return Header(rtype, precision, mid, agent, frame, k, first, n, width, ts, context, pose,
                  HEADER_BYTES, size - CHECK_BYTES, problem, box_dim)


def _read_fragment_header(view: memoryview, max_items: int, max_width: int) -> Header:
    size = len(view)
    if size < FRAGMENT_OVERHEAD_BYTES:
        raise PacketError(f"truncated: {size} B is shorter than the {FRAGMENT_OVERHEAD_BYTES} B "
                          f"fragment header and check value")
    tag, mid, agent, frame, ts_ms, kfn = _FRAG.unpack_from(view, 0)
    is_box, centres_only, pcode = bool(tag & 4), bool(tag & 8), tag & 3
    if pcode >= len(_PRECISIONS) or (is_box and (pcode or centres_only)):
        raise PacketError(f"bad fragment tag 0x{tag:02X}")
    precision = _PRECISIONS[pcode]
    kind = _record_kind(is_box, centres_only)
    k, first, n = kfn & 0xFFF, kfn >> 12 & 0xFFF, kfn >> 24
    if k > max_items:
        raise PacketError(f"k = {k} exceeds the limit {max_items}")
    if first + n > k or (n == 0 and k != 0):
        raise PacketError(f"items [{first}, {first + n}) do not lie in a message of {k}")
    body = size - FRAGMENT_OVERHEAD_BYTES
    if is_box:
        width = BOX_DIM
        if body != n * item_bytes("box"):
            raise PacketError(f"length {size} B does not match {n} boxes")
    elif n == 0:
        width = 0
        if body:
            raise PacketError(f"an empty fragment of {size} B")
    else:
        fixed, step = item_bytes(kind, precision, 0), _FEATURE_DTYPE[precision].itemsize
        per_item = body // n
        width = (per_item - fixed) // step
        if body % n or per_item < fixed or (per_item - fixed) % step or width > max_width:
            raise PacketError(f"length {size} B is not {n} queries of a width <= {max_width}")
    (crc,) = _CRC16.unpack_from(view, size - FRAGMENT_CHECK_BYTES)
    if crc16(view[:size - FRAGMENT_CHECK_BYTES]) != crc:
        raise PacketError("checksum mismatch")
    pose_bytes = bytes(view[14:FRAGMENT_HEADER_BYTES])
    context = bytes(view[:10]) + struct.pack("<HH", k, width) + pose_bytes
    return Header(_T_BOX_FRAG if is_box else _T_QUERY_FRAG, precision, mid, agent, frame, k,
                  first, n, width, ts_ms / 1000.0, context, _pose_of_compact(pose_bytes),
                  FRAGMENT_HEADER_BYTES, size - FRAGMENT_CHECK_BYTES, None, _box_dim(kind))


def body_arrays(header: Header, bodies: list[memoryview]) -> list[np.ndarray]:
    """Checked, writable item arrays of records that each hold ``header.n`` items, joined
    in order: [boxes, scores] or [boxes (or centres), scores, queries].

    The bodies are copied once into one buffer (M, bytes) and every array is a view
    of it (one record) or one copy of a column of it (several records), so a message
    of many fragments costs a handful of numpy calls, not a handful per fragment.
    """
    n, width, precision, b = header.n, header.width, header.precision, header.box_dim
    rows = len(bodies)
    scanned = header.value_error is not None and rows == 1
    if scanned and header.value_error:
        raise PacketError(header.value_error)
    buffer = bytearray(bodies[0]) if rows == 1 else bytearray(b"".join(bodies))
    raw = np.frombuffer(buffer, np.uint8).reshape(rows, -1)          # (M, body bytes)

    def block(start: int, stop: int, dtype: np.dtype) -> np.ndarray:
        """Bytes [start, stop) of every body as (M, values): a view for one record."""
        part = raw[:, start:stop]
        return (part if rows == 1 else np.ascontiguousarray(part)).view(dtype)

    if header.is_box:
        cut = 4 * BOX_DIM * n
        boxes = block(0, cut, _F4).reshape(rows * n, BOX_DIM)
        scores = block(cut, cut + 4 * n, _F4).reshape(rows * n)
        _check_boxes(boxes, scanned)
        if not scanned:
            _decoded_scores(scores)
        return [boxes, scores]
    lead = n if precision == "int8" else 0          # the int8 scales come first
    at = 4 * (lead + (b + 1) * n)
    if precision == "fp32":                         # every word of the body is a float32
        floats = raw.view(_F4)                      # (M, (b + 1) n + nD)
        if not (scanned or _finite(floats)):
            raise PacketError("a box, score or query feature is not finite")
        queries = floats[:, (b + 1) * n:].reshape(rows * n, width)
    else:
        floats = block(0, at, _F4)                  # (M, (b + 1) n, + n scales for int8)
        if not (scanned or _finite(floats)):
            raise PacketError("a scale, box or score is not finite")
        if lead and n and floats[:, :n].min() < 0:
            raise PacketError("int8 scales must be non-negative")
        # the conversion to float32 makes the copy
        queries = block(at, raw.shape[1], _FEATURE_DTYPE[precision]).reshape(
            rows * n, width).astype(_F4)
        if lead:
            with np.errstate(over="ignore"):   # a scale near the maximum: caught as non-finite
                queries *= floats[:, :n].reshape(rows * n, 1)
        if not _finite(queries):            # NaN/inf codes, an int8 scale near the maximum
            raise PacketError("a query feature is not finite")
    boxes = floats[:, lead:lead + b * n].reshape(rows * n, b)
    _check_boxes(boxes, scanned=True)                 # finite: checked with the floats above
    scores = floats[:, lead + b * n:lead + (b + 1) * n].reshape(rows * n)
    if not scanned:
        _decoded_scores(scores)
    return [boxes, scores, queries]


def _decoded_scores(scores: np.ndarray) -> None:
    try:
        _check_scores(scores)
    except PacketError:
        raise PacketError("scores are not probabilities in [0, 1]") from None


def packet_of(header: Header, arrays: list[np.ndarray]) -> Packet:
    """The packet a header and its checked arrays describe (pose copied: caller's to keep)."""
    pose = header.pose.copy()
    if header.is_box:
        return BoxPacket(header.agent_id, header.frame, header.timestamp_s, pose, *arrays)
    return QueryPacket(header.agent_id, header.frame, header.timestamp_s, pose, arrays[2],
                       arrays[0], arrays[1], header.precision)


def body_of(header: Header, view: memoryview) -> memoryview:
    return view[header.body_start:header.body_stop]


def decode_record(data: bytes | bytearray | memoryview, *, max_items: int = 1024,
                  max_width: int = 1024) -> tuple[Header, Packet]:
    """Check and read one record (full or compact fragment); raises only PacketError."""
    view = _as_view(data)
    header = read_header(view, max_items=max_items, max_width=max_width)
    return header, packet_of(header, body_arrays(header, [body_of(header, view)]))


def decode(data: bytes | bytearray | memoryview, *, max_items: int = 1024,
           max_width: int = 1024) -> Packet:
    """Read an unfragmented message from :func:`encode`; raises only PacketError."""
    view = _as_view(data)
    header = read_header(view, max_items=max_items, max_width=max_width)
    if not header.is_message:
        raise PacketError("a per-fragment record, not a whole message: use a Reassembler")
    return packet_of(header, body_arrays(header, [body_of(header, view)]))


def read_chunk(data: bytes | bytearray | memoryview) -> tuple[int, int, int, bytes]:
    """(message id, index, count, chunk bytes) of a whole-message chunk."""
    view = _as_view(data)
    if len(view) <= CHUNK_HEADER_BYTES:
        raise PacketError(f"truncated chunk of {len(view)} B")
    magic, vt, mid, index, count = _CHUNK.unpack_from(view, 0)
    if magic != MAGIC or vt != (VERSION << 4 | _T_CHUNK):
        raise PacketError(f"not a version {VERSION} chunk (magic 0x{magic:02X}, 0x{vt:02X})")
    if not index < count:
        raise PacketError(f"chunk index {index} is not below its count {count}")
    return mid, index, count, bytes(view[CHUNK_HEADER_BYTES:])


def packet_type(data: bytes | bytearray | memoryview) -> str:
    """``"chunk"`` or ``"record"`` from the first bytes; PacketError for anything else."""
    view = _as_view(data)
    if len(view) < 2:
        raise PacketError("truncated: no header")
    if view[0] >> 4 == FRAGMENT_TAG >> 4:
        return "record"
    magic, vt = view[0], view[1]
    if magic != MAGIC:
        raise PacketError(f"bad magic 0x{magic:02X}")
    if vt >> 4 != VERSION:
        raise PacketError(f"version {vt >> 4} is not the supported {VERSION}")
    return "chunk" if vt & 0x0F == _T_CHUNK else "record"


__all__ = ["BoxPacket", "QueryPacket", "PacketError", "decode", "encode", "encoded_bits",
           "fit_k", "fragment", "fragment_count", "item_bytes", "items_per_fragment"]
