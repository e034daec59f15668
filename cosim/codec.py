"""The V2V wire format: CoCMT query messages and late-fusion box messages as bytes.

A CAV's message for one frame is a *record*: a fixed header, a body of whole items
(queries or boxes) in column blocks, and a CRC-32. It travels in one of two layouts:

* ``per_fragment`` (the default): the items are split over several records, each no
  larger than the MTU and each carrying the full header, so every fragment that
  arrives decodes on its own and the ego fuses the queries it holds.
* ``whole_message``: one record cut into byte chunks behind a 10-byte chunk header;
  one lost chunk loses the message (what the peers do; kept for comparison).

An unfragmented record (``encode``/``decode``) is the ``message`` layout.

Byte layout (version 1, little-endian)
--------------------------------------
Record (types 1 = query message, 2 = box message, 4 = query fragment, 5 = box
fragment), 84 bytes of overhead::

    off size type     field
      0    1 u8       magic 0xC7
      1    1 u8       version << 4 | type
      2    1 u8       precision: 0 fp32, 1 fp16, 2 int8 (boxes: always 0)
      3    1 u8       flags, reserved, must be 0
      4    4 u32      message id (chosen by the sender, unique per sender and message)
      8    4 u32      agent id
     12    4 u32      frame
     16    2 u16      k: items in the whole message
     18    2 u16      first: index of this record's first item (0 for a message)
     20    2 u16      n: items in this record (n = k for a message)
     22    2 u16      width D of a query feature (boxes: 7)
     24    8 f64      timestamp_s, sim time of capture
     32   48 f32[3,4] pose rows 0..2, sender sensor frame -> world (row 3 is 0 0 0 1)
     80    .          body, n items
    -4     4 u32      zlib.crc32 of every preceding byte

Query body, column blocks (float32 blocks first, so every float32 block starts on a
4-byte boundary whatever n and D are)::

    int8 only: scales  n   x f32   per-query scale, feature = int8 x scale
               centres n x 3 f32   metres, sender sensor frame
               scores  n   x f32   foreground probability in [0, 1]
               features n x D      f32 (fp32), f16 (fp16) or i8 (int8)

Centres and scores stay float32 at every precision: fp16 would round a centre 60 m
away to 3 cm, and together they are 16 of a query's 1,040 bytes. A fp32 query is
1,040 B, fp16 528 B, int8 276 B. Box body: boxes n x 7 f32 (x, y, z, l, w, h, yaw,
sender frame), then scores n x f32; 32 B per box.

Whole-message chunk (type 3), 10 bytes of header, no checksum of its own (the CRC of
the record it carries checks the reassembled bytes)::

      0    1 u8   magic 0xC7
      1    1 u8   version << 4 | 3
      2    4 u32  message id
      6    2 u16  index
      8    2 u16  count
     10    .      bytes [index * (mtu - 10), ...) of the encoded record

The pose travels as float32 (0.5 mm at 8 km from the origin, 1e-7 in rotation) so
that a per-fragment header stays small; the decoder returns it as float64.

Sizes for 50 fp32 queries (416,000 bit of payload, MTU 1,398 B): whole-message
419,712 bit in 38 packets (+0.89 %); per-fragment 449,600 bit in 50 packets (+8.08 %,
of which 2.69 % is framing and 5.38 % the timestamp and pose that let every fragment
decode alone). :func:`encoded_bits` gives the exact figure for any k, precision,
layout and MTU, and :func:`fit_k` the largest k within a budget.

Checks: :func:`decode` and :class:`Reassembler` raise only PacketError. Lengths are
compared with the header before anything is allocated; k, D and the chunk count are
bounded; the CRC is checked before any value is read; then the values themselves
(finite, scores in [0, 1], a rigid pose, non-negative scales and box sizes). The
reassembler checks headers and CRCs as packets arrive and the values of a message's
fragments together in ``finish`` (one pass per message, not per fragment), dropping
only the fragments whose values fail.
"""

from __future__ import annotations

import functools
import math
import struct
import zlib

from dataclasses import dataclass
from typing import Literal, NamedTuple, Union

import numpy as np

from cosim.errors import PacketError

Precision = Literal["fp32", "fp16", "int8"]
Layout = Literal["per_fragment", "whole_message", "message"]
Kind = Literal["query", "box"]

VERSION = 1
MAGIC = 0xC7
DEFAULT_MTU_BYTES = 1398       # GeoNetworking payload limit
HEADER_BYTES = 80
CRC_BYTES = 4
RECORD_OVERHEAD_BYTES = HEADER_BYTES + CRC_BYTES
CHUNK_HEADER_BYTES = 10
CONTEXT_BYTES = 8 + 48         # timestamp + pose: the sender context every record repeats
BOX_DIM = 7

_T_QUERY, _T_BOX, _T_CHUNK, _T_QUERY_FRAG, _T_BOX_FRAG = 1, 2, 3, 4, 5
_PRECISIONS: tuple[Precision, ...] = ("fp32", "fp16", "int8")
_FEATURE_DTYPE = {"fp32": np.dtype("<f4"), "fp16": np.dtype("<f2"), "int8": np.dtype("i1")}
_HEADER = struct.Struct("<BBBBIIIHHHHd")    # up to and including timestamp_s (32 B)
_CHUNK = struct.Struct("<BBIHH")
_CRC = struct.Struct("<I")
_F4 = np.dtype("<f4")
_ORTHO_TOL = 1e-4
_U16 = 0xFFFF
_U32 = 0xFFFFFFFF


@dataclass(frozen=True, eq=False)
class QueryPacket:
    """One CAV's CoCMT queries for one frame: top-k features, centres and scores.

    ``queries`` (k, D) float32, ``centres`` (k, 3) float32 metres in the sender's
    sensor frame, ``scores`` (k,) float32 probabilities, ``pose`` (4, 4) float64
    sender sensor -> world. ``precision`` records how the features travelled.
    """

    agent_id: int
    frame: int
    timestamp_s: float
    pose: np.ndarray
    queries: np.ndarray
    centres: np.ndarray
    scores: np.ndarray
    precision: Precision = "fp32"

    @property
    def k(self) -> int:
        return len(self.scores)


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
    scale = 4 if precision == "int8" else 0
    return scale + 16 + width * _FEATURE_DTYPE[precision].itemsize


def items_per_fragment(kind: Kind = "query", precision: Precision = "fp32", width: int = 256,
                       mtu_bytes: int = DEFAULT_MTU_BYTES) -> int:
    """Whole items that fit one per-fragment record; 0 when the MTU cannot hold one."""
    return max(0, (mtu_bytes - RECORD_OVERHEAD_BYTES) // item_bytes(kind, precision, width))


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
    """Exact bits on the wire for a message of k items: every header, chunk and CRC."""
    body = k * item_bytes(kind, precision, width)
    count = fragment_count(k, kind=kind, precision=precision, width=width, layout=layout,
                           mtu_bytes=mtu_bytes)
    if layout == "per_fragment":
        return 8 * (count * RECORD_OVERHEAD_BYTES + body)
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
    (0, precisions[0], 0): send nothing.
    """
    if not precisions:
        raise ValueError("precisions must name at least one precision")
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


# ---------------------------------------------------------------- encoding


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


def _context(msg: Packet) -> tuple[int, int, float, bytes]:
    """Validated (agent, frame, timestamp, pose bytes) of a message about to be encoded."""
    if not (0 <= int(msg.agent_id) <= _U32 and 0 <= int(msg.frame) <= _U32):
        raise PacketError("agent_id and frame must fit an unsigned 32-bit integer")
    ts = float(msg.timestamp_s)
    if not (math.isfinite(ts) and ts >= 0.0):
        raise PacketError(f"timestamp_s must be finite and >= 0, got {ts!r}")
    pose = np.asarray(msg.pose, dtype=np.float64)
    if not _check_pose(pose):
        raise PacketError("pose must be a finite rigid 4x4 transform")
    return int(msg.agent_id), int(msg.frame), ts, pose[:3].astype(_F4).tobytes()


def _blocks(msg: Packet, precision: Precision) -> tuple[int, int, list[np.ndarray]]:
    """(type, width, column blocks with k rows each) of a validated message."""
    if isinstance(msg, BoxPacket):
        if precision != "fp32":
            raise ValueError("box messages travel at fp32 only")
        boxes = np.ascontiguousarray(msg.boxes, dtype=_F4)
        scores = np.ascontiguousarray(msg.scores, dtype=_F4)
        if boxes.ndim != 2 or boxes.shape[1] != BOX_DIM or scores.shape != (len(boxes),):
            raise PacketError(f"boxes must be (n, 7) with scores (n,), got {boxes.shape}, "
                              f"{scores.shape}")
        if not (np.isfinite(boxes).all() and (boxes[:, 3:6] >= 0).all()):
            raise PacketError("boxes must be finite with non-negative sizes")
        _check_scores(scores)
        return _T_BOX, BOX_DIM, [boxes, scores]
    if precision not in _FEATURE_DTYPE:
        raise ValueError(f"unknown precision {precision!r} (accepted: {', '.join(_PRECISIONS)})")
    queries = np.ascontiguousarray(msg.queries, dtype=_F4)
    centres = np.ascontiguousarray(msg.centres, dtype=_F4)
    scores = np.ascontiguousarray(msg.scores, dtype=_F4)
    if queries.ndim != 2 or centres.shape != (len(queries), 3) or scores.shape != (len(queries),):
        raise PacketError(f"queries (k, D), centres (k, 3), scores (k,) expected, got "
                          f"{queries.shape}, {centres.shape}, {scores.shape}")
    if not (_finite(queries) and _finite(centres)):
        raise PacketError("queries and centres must be finite")
    _check_scores(scores)
    if precision == "fp32":
        return _T_QUERY, queries.shape[1], [centres, scores, queries]
    if precision == "fp16":
        if queries.size and np.abs(queries).max() > 65504.0:
            raise PacketError("a query feature exceeds the fp16 range")
        return _T_QUERY, queries.shape[1], [centres, scores, queries.astype("<f2")]
    peak = np.abs(queries).max(axis=1) if queries.shape[1] else np.zeros(len(queries), _F4)
    scales = (peak / 127.0).astype(_F4)
    safe = np.where(scales > 0, scales, 1.0).astype(_F4)
    ints = np.clip(np.rint(queries / safe[:, None]), -127, 127).astype("i1")
    return _T_QUERY, queries.shape[1], [scales, centres, scores, ints]


def _check_scores(scores: np.ndarray) -> None:
    # min/max are NaN when any score is, and NaN fails both comparisons
    if scores.size and not (scores.min() >= 0.0 and scores.max() <= 1.0):
        raise PacketError("scores must be probabilities in [0, 1]")


def _finite(array: np.ndarray) -> bool:
    return bool(np.isfinite(array).all())


def _record(rtype: int, precision: Precision, message_id: int, context: tuple, k: int,
            first: int, width: int, blocks: list[np.ndarray]) -> bytes:
    """One record of the rows ``blocks`` hold (already sliced to this record)."""
    agent, frame, ts, pose_bytes = context
    header = _HEADER.pack(MAGIC, VERSION << 4 | rtype, _PRECISIONS.index(precision), 0,
                          message_id, agent, frame, k, first, len(blocks[0]), width,
                          ts) + pose_bytes
    parts = [header, *(memoryview(np.ascontiguousarray(b)).cast("B") for b in blocks if b.nbytes)]
    crc = 0
    for part in parts:
        crc = zlib.crc32(part, crc)
    parts.append(_CRC.pack(crc))
    return b"".join(parts)              # the one copy of the body


def _prepare(msg: Packet, precision: Precision, message_id: int):
    if not 0 <= message_id <= _U32:
        raise ValueError("message_id must fit an unsigned 32-bit integer")
    context = _context(msg)
    rtype, width, blocks = _blocks(msg, precision)
    k = len(blocks[0])
    if k > _U16 or width > _U16:
        raise PacketError(f"k = {k} and D = {width} must each be at most {_U16}")
    return context, rtype, width, blocks, k


def encode(msg: Packet, precision: Precision = "fp32", *, message_id: int = 0) -> bytes:
    """One unfragmented record (the ``message`` layout), read back by :func:`decode`."""
    context, rtype, width, blocks, k = _prepare(msg, precision, message_id)
    return _record(rtype, precision, message_id, context, k, 0, width, blocks)


def fragment(msg: Packet, precision: Precision = "fp32", *, mtu_bytes: int = DEFAULT_MTU_BYTES,
             layout: Layout = "per_fragment", message_id: int = 0) -> list[bytes]:
    """The packets of one message, each at most ``mtu_bytes`` long, in send order.

    Per-fragment records hold whole items, the best-scored first when the message is
    sorted by score, so a sender whose last fragments miss the deadline loses its
    weakest queries.
    """
    if layout == "message":
        return [encode(msg, precision, message_id=message_id)]
    context, rtype, width, blocks, k = _prepare(msg, precision, message_id)
    kind: Kind = "box" if rtype == _T_BOX else "query"
    count = fragment_count(k, kind=kind, precision=precision, width=width, layout=layout,
                           mtu_bytes=mtu_bytes)
    if count > _U16:
        raise ValueError(f"{count} fragments exceed the {_U16} a message may have")
    if layout == "whole_message":
        record = _record(rtype, precision, message_id, context, k, 0, width, blocks)
        room = mtu_bytes - CHUNK_HEADER_BYTES
        return [_CHUNK.pack(MAGIC, VERSION << 4 | _T_CHUNK, message_id, i, count)
                + record[i * room:(i + 1) * room] for i in range(count)]
    if layout != "per_fragment":
        raise ValueError(f"unknown layout {layout!r}")
    per = items_per_fragment(kind, precision, width, mtu_bytes)
    ftype = _T_BOX_FRAG if rtype == _T_BOX else _T_QUERY_FRAG
    return [_record(ftype, precision, message_id, context, k, first, width,
                    [b[first:first + per] for b in blocks])
            for first in range(0, max(k, 1), per)]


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
    message repeats (all but first and n), compared to match fragments."""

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

    @property
    def is_box(self) -> bool:
        return self.rtype in (_T_BOX, _T_BOX_FRAG)

    @property
    def is_message(self) -> bool:
        return self.rtype in (_T_QUERY, _T_BOX)


def read_header(data: bytes | bytearray | memoryview, *, max_items: int = 1024,
                max_width: int = 1024) -> Header:
    """Every check of a record but its body's values: limits, lengths, CRC, time, pose."""
    view = _as_view(data)
    size = len(view)
    if size < RECORD_OVERHEAD_BYTES:
        raise PacketError(f"truncated: {size} B is shorter than the {RECORD_OVERHEAD_BYTES} B "
                          f"header and checksum")
    magic, vt, pcode, flags, mid, agent, frame, k, first, n, width, ts = \
        _HEADER.unpack_from(view, 0)
    if magic != MAGIC:
        raise PacketError(f"bad magic 0x{magic:02X}")
    if vt >> 4 != VERSION:
        raise PacketError(f"version {vt >> 4} is not the supported {VERSION}")
    rtype = vt & 0x0F
    if rtype not in (_T_QUERY, _T_BOX, _T_QUERY_FRAG, _T_BOX_FRAG):
        raise PacketError(f"packet type {rtype} is not a record")
    if pcode >= len(_PRECISIONS) or flags != 0:
        raise PacketError(f"bad precision {pcode} or flags {flags}")
    precision = _PRECISIONS[pcode]
    is_box = rtype in (_T_BOX, _T_BOX_FRAG)
    if is_box and (precision != "fp32" or width != BOX_DIM):
        raise PacketError("a box record must be fp32 with width 7")
    if k > max_items or width > max_width:
        raise PacketError(f"k = {k} or D = {width} exceeds the limits {max_items} / {max_width}")
    if first + n > k or (rtype in (_T_QUERY, _T_BOX) and (first != 0 or n != k)):
        raise PacketError(f"items [{first}, {first + n}) do not lie in a message of {k}")
    per_item = item_bytes("box" if is_box else "query", precision, width)
    if size != RECORD_OVERHEAD_BYTES + n * per_item:
        raise PacketError(f"length {size} B does not match {n} items of {per_item} B")
    (crc,) = _CRC.unpack_from(view, size - CRC_BYTES)
    if zlib.crc32(view[:size - CRC_BYTES]) != crc:
        raise PacketError("checksum mismatch")
    if not (math.isfinite(ts) and ts >= 0.0):
        raise PacketError(f"timestamp {ts!r} is not a sim time")
    context = bytes(view[1:18]) + bytes(view[22:HEADER_BYTES])
    _pose(context[-48:])
    return Header(rtype, precision, mid, agent, frame, k, first, n, width, ts, context)


@functools.lru_cache(maxsize=256)
def _pose(raw: bytes) -> np.ndarray:
    """The checked float64 pose of 48 header bytes; cached, as every fragment repeats it."""
    pose = np.zeros((4, 4))
    pose[:3] = np.frombuffer(raw, _F4, 12).reshape(3, 4)           # (3, 4) rows of the pose
    pose[3, 3] = 1.0
    if not _check_pose(pose):
        raise PacketError("pose is not a finite rigid transform")
    return pose


def _body_arrays(header: Header, bodies: list[memoryview]) -> list[np.ndarray]:
    """Checked item arrays of records that each hold ``header.n`` items, joined in order.

    The bodies stack into one (M, bytes) array, so a message of many fragments costs
    a handful of numpy calls, not a handful per fragment.
    """
    n, width, precision = header.n, header.width, header.precision
    rows = len(bodies)
    joined = bodies[0] if rows == 1 else b"".join(bodies)
    raw = np.frombuffer(joined, np.uint8).reshape(rows, -1)          # (M, body bytes)

    def column(start: int, stop: int, dtype: np.dtype, shape: tuple[int, ...],
               copy: bool = True) -> np.ndarray:
        """Items' bytes [start, stop) of every record as one array; a writable copy
        unless ``copy`` is False (then possibly a read-only view of the input)."""
        block = raw[:, start:stop]
        block = block.copy() if copy else np.ascontiguousarray(block)
        return block.view(dtype).reshape(rows * n, *shape)

    if header.is_box:
        cut = 4 * BOX_DIM * n
        boxes, scores = column(0, cut, _F4, (BOX_DIM,)), column(cut, cut + 4 * n, _F4, ())
        if not (_finite(boxes) and (not boxes.size or boxes[:, 3:6].min() >= 0)):
            raise PacketError("boxes must be finite with non-negative sizes")
        _decoded_scores(scores)
        return [boxes, scores]
    lead = n if precision == "int8" else 0          # the int8 scales come first
    floats = raw[:, :4 * (lead + 4 * n)].copy().view(_F4)           # (M, 4n or 5n)
    if not _finite(floats):
        raise PacketError("a scale, centre or score is not finite")
    scales = floats[:, :n].reshape(-1) if lead else None
    if scales is not None and scales.size and scales.min() < 0:
        raise PacketError("int8 scales must be non-negative")
    centres = floats[:, lead:lead + 3 * n].reshape(rows * n, 3)
    scores = floats[:, lead + 3 * n:].reshape(rows * n)
    at = 4 * (lead + 4 * n)
    if precision == "fp32":
        queries = column(at, raw.shape[1], _F4, (width,))
    else:                                # the conversion to float32 makes the copy
        queries = column(at, raw.shape[1], _FEATURE_DTYPE[precision], (width,),
                         copy=False).astype(_F4)
    if scales is not None:
        with np.errstate(over="ignore"):      # a scale near the maximum: caught as non-finite
            queries *= scales[:, None]
    if not _finite(queries):                  # NaN/inf codes, an int8 scale near the maximum
        raise PacketError("a query feature is not finite")
    _decoded_scores(scores)
    return [centres, scores, queries]


def _decoded_scores(scores: np.ndarray) -> None:
    try:
        _check_scores(scores)
    except PacketError:
        raise PacketError("scores are not probabilities in [0, 1]") from None


def _packet(header: Header, arrays: list[np.ndarray]) -> Packet:
    pose = _pose(header.context[-48:]).copy()
    if header.is_box:
        return BoxPacket(header.agent_id, header.frame, header.timestamp_s, pose, *arrays)
    return QueryPacket(header.agent_id, header.frame, header.timestamp_s, pose, arrays[2],
                       arrays[0], arrays[1], header.precision)


def _body(view: memoryview) -> memoryview:
    return view[HEADER_BYTES:len(view) - CRC_BYTES]


def decode_record(data: bytes | bytearray | memoryview, *, max_items: int = 1024,
                  max_width: int = 1024) -> tuple[Header, Packet]:
    """Check and read one record (message or per-fragment); raises only PacketError."""
    view = _as_view(data)
    header = read_header(view, max_items=max_items, max_width=max_width)
    return header, _packet(header, _body_arrays(header, [_body(view)]))


def decode(data: bytes | bytearray | memoryview, *, max_items: int = 1024,
           max_width: int = 1024) -> Packet:
    """Read an unfragmented message from :func:`encode`; raises only PacketError."""
    header, packet = decode_record(data, max_items=max_items, max_width=max_width)
    if not header.is_message:
        raise PacketError("a per-fragment record, not a whole message: use a Reassembler")
    return packet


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
    """``"chunk"`` or ``"record"`` from the first two bytes; PacketError for anything else."""
    view = _as_view(data)
    if len(view) < 2:
        raise PacketError("truncated: no header")
    magic, vt = view[0], view[1]
    if magic != MAGIC:
        raise PacketError(f"bad magic 0x{magic:02X}")
    if vt >> 4 != VERSION:
        raise PacketError(f"version {vt >> 4} is not the supported {VERSION}")
    return "chunk" if vt & 0x0F == _T_CHUNK else "record"


# ---------------------------------------------------------------- reassembly


@dataclass(frozen=True, eq=False)
class Received:
    """What the ego holds of one message after a frame's fragments arrived.

    ``packet`` is None when nothing of it can be fused (a whole message with a chunk
    missing, or bytes that failed their checks: ``error`` says which). ``indices``
    (n,) gives each held item's position in the sender's message, so the ego knows
    which of the sender's top-k it holds. ``k`` and ``expected`` (fragments the
    sender sent) are None where the arrived bytes do not tell. ``rejected`` counts
    fragments whose header and CRC passed but whose values did not (NaN, a score
    outside [0, 1]): dropped here, not in ``add``.
    """

    sender: int
    message_id: int
    layout: Literal["per_fragment", "whole_message", "message"]
    packet: Packet | None
    indices: np.ndarray
    k: int | None
    fragments: int
    expected: int | None
    duplicates: int
    rejected: int = 0
    error: str | None = None

    @property
    def complete(self) -> bool:
        return self.packet is not None and self.k == len(self.indices)


class _Chunks:
    def __init__(self, count: int):
        self.count = count
        self.parts: dict[int, bytes] = {}
        self.bytes = 0
        self.duplicates = 0


class _Pieces:
    def __init__(self, header: Header):
        self.header = header
        self.held = bytearray(header.k)                  # 1 at item positions received
        self.records: dict[int, tuple[Header, memoryview]] = {}
        self.duplicates = 0


_NO_ITEMS = np.zeros(0, dtype=np.int64)


class Reassembler:
    """Collects the packets of many messages in any order, with duplicates and gaps.

    Messages are told apart by (sender, message id); ``sender`` comes from the
    transport (the key a packet arrived on). ``add`` raises PacketError for a packet
    that is malformed or contradicts what already arrived of its message, and keeps
    what it had; ``finish`` decodes and hands over every open message and starts
    afresh. Memory is bounded by the limits, never by a length field in the input.
    """

    def __init__(self, *, max_items: int = 1024, max_width: int = 1024,
                 max_messages: int = 1024, max_fragments: int = 4096,
                 max_message_bytes: int = 8_000_000):
        self.max_items = max_items
        self.max_width = max_width
        self.max_messages = max_messages
        self.max_fragments = max_fragments
        self.max_message_bytes = max_message_bytes
        self._open: dict[tuple[int, int], _Chunks | _Pieces | tuple[Header, memoryview]] = {}

    def add(self, data: bytes | bytearray | memoryview, sender: int = 0) -> None:
        view = _as_view(data)
        if packet_type(view) == "chunk":
            self._add_chunk(view, sender)
        else:
            view = _as_view(bytes(view)) if not isinstance(data, bytes) else view  # own it
            self._add_record(read_header(view, max_items=self.max_items,
                                         max_width=self.max_width), view, sender)

    def _slot(self, key: tuple[int, int]) -> None:
        if key not in self._open and len(self._open) >= self.max_messages:
            raise PacketError(f"more than {self.max_messages} messages open at once")

    def _add_chunk(self, view: memoryview, sender: int) -> None:
        mid, index, count, part = read_chunk(view)
        if count > self.max_fragments:
            raise PacketError(f"a message of {count} chunks exceeds {self.max_fragments}")
        key = (sender, mid)
        self._slot(key)
        state = self._open.setdefault(key, _Chunks(count))
        if not isinstance(state, _Chunks) or state.count != count:
            raise PacketError(f"chunk {index}/{count} contradicts message {mid} of sender "
                              f"{sender}")
        if index in state.parts:
            if state.parts[index] != part:
                raise PacketError(f"chunk {index} of message {mid} arrived twice, different")
            state.duplicates += 1
            return
        if state.bytes + len(part) > self.max_message_bytes:
            raise PacketError(f"message {mid} grows past {self.max_message_bytes} B")
        state.parts[index] = part
        state.bytes += len(part)

    def _add_record(self, header: Header, view: memoryview, sender: int) -> None:
        key = (sender, header.message_id)
        self._slot(key)
        known = self._open.get(key)
        if header.is_message:
            if known is None:
                self._open[key] = (header, view)
            elif not (isinstance(known, tuple) and known[1] == view):
                raise PacketError(f"message {header.message_id} of sender {sender} arrived "
                                  f"twice, different")
            return
        state = known if known is not None else self._open.setdefault(key, _Pieces(header))
        if not isinstance(state, _Pieces) or state.header.context != header.context:
            raise PacketError(f"fragment of message {header.message_id} contradicts its "
                              f"earlier fragments")
        if header.first in state.records and state.records[header.first][0].n == header.n:
            state.duplicates += 1
            return
        first, stop = header.first, header.first + header.n
        if any(state.held[first:stop]):
            raise PacketError(f"fragment items [{first}, {stop}) overlap items already held")
        state.held[first:stop] = b"\x01" * header.n
        state.records[header.first] = (header, view)

    def finish(self) -> list[Received]:
        """Every open message, ordered by (sender, message id); the reassembler empties."""
        out = [self._result(key, state) for key, state in sorted(self._open.items(),
                                                                  key=lambda kv: kv[0])]
        self._open.clear()
        return out

    def _result(self, key: tuple[int, int], state) -> Received:
        sender, mid = key
        if isinstance(state, tuple):
            try:
                header, packet = decode_record(state[1], max_items=self.max_items,
                                               max_width=self.max_width)
            except PacketError as exc:
                return Received(sender, mid, "message", None, _NO_ITEMS, state[0].k, 1, 1, 0,
                                1, str(exc))
            return Received(sender, mid, "message", packet, np.arange(header.k), header.k, 1, 1, 0)
        if isinstance(state, _Chunks):
            return self._whole(sender, mid, state)
        return self._pieces(sender, mid, state)

    def _whole(self, sender: int, mid: int, state: _Chunks) -> Received:
        got = len(state.parts)
        if got < state.count:
            return Received(sender, mid, "whole_message", None, _NO_ITEMS, None, got,
                            state.count, state.duplicates)
        blob = b"".join(state.parts[i] for i in range(state.count))
        try:
            header, packet = decode_record(blob, max_items=self.max_items,
                                           max_width=self.max_width)
            if not header.is_message or header.message_id != mid:
                raise PacketError("the chunks do not carry their message")
        except PacketError as exc:
            return Received(sender, mid, "whole_message", None, _NO_ITEMS, None, got,
                            state.count, state.duplicates, 0, str(exc))
        return Received(sender, mid, "whole_message", packet, np.arange(header.k), header.k,
                        got, state.count, state.duplicates)

    def _pieces(self, sender: int, mid: int, state: _Pieces) -> Received:
        records = [state.records[first] for first in sorted(state.records)]
        try:
            arrays = _joined(records)
            kept = records
            rejected = 0
        except PacketError:          # some record's values are bad: find and drop it
            kept = []
            for header, view in records:
                try:
                    _body_arrays(header, [_body(view)])
                    kept.append((header, view))
                except PacketError:
                    pass
            rejected = len(records) - len(kept)
            if not kept:
                return Received(sender, mid, "per_fragment", None, _NO_ITEMS, state.header.k,
                                len(records), None, state.duplicates, rejected,
                                "no fragment passed its checks")
            try:
                arrays = _joined(kept)
            except PacketError as exc:     # cannot happen: every check is per item
                return Received(sender, mid, "per_fragment", None, _NO_ITEMS, state.header.k,
                                len(records), None, state.duplicates, rejected, str(exc))
        indices = np.concatenate([np.arange(h.first, h.first + h.n) for h, _ in kept])
        return Received(sender, mid, "per_fragment", _packet(state.header, arrays), indices,
                        state.header.k, len(records), None, state.duplicates, rejected)


def _joined(records: list[tuple[Header, memoryview]]) -> list[np.ndarray]:
    """Item arrays of a message's records in rank order: runs of equal n stack at once."""
    parts: list[list[np.ndarray]] = []
    start = 0
    while start < len(records):
        stop = start
        n = records[start][0].n
        while stop < len(records) and records[stop][0].n == n:
            stop += 1
        header = records[start][0]
        parts.append(_body_arrays(header, [_body(v) for _, v in records[start:stop]]))
        start = stop
    if len(parts) == 1:
        return parts[0]
    return [np.concatenate(column) for column in zip(*parts)]


def reassemble(packets, *, sender: int = 0, **limits) -> tuple[list[Received], int]:
    """Reassemble one sender's packets; returns (messages, packets rejected as malformed)."""
    reassembler = Reassembler(**limits)
    rejected = 0
    for data in packets:
        try:
            reassembler.add(data, sender)
        except PacketError:
            rejected += 1
    return reassembler.finish(), rejected
