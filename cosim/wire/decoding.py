"""Decoding: headers first (limits, lengths, check value, pose), then the values of a
body (finite and within the bounds of :mod:`cosim.wire.format`). Raises only
PacketError, whatever the bytes.
"""

from __future__ import annotations

import math
import struct

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from cosim.core.errors import PacketError
from cosim.wire.checks import (FINITE_LIMIT, check_features, check_items, check_value, crc16,
                               words_below)
from cosim.wire.format import (BOX_DIM, CHECK, CHECK_BYTES, CHUNK, CHUNK_HEADER_BYTES, CODED,
                               CODED_HEADER_BYTES, F4, FEATURE_DTYPE, FRAG,
                               FRAGMENT_CHECK_BYTES, FRAGMENT_HEADER_BYTES,
                               FRAGMENT_OVERHEAD_BYTES, FRAGMENT_TAG, HEADER, HEADER_BYTES, MAGIC,
                               MAX_CODED_CHUNKS, MAX_TIMESTAMP_S, PRECISIONS,
                               RECORD_OVERHEAD_BYTES, T_BOX, T_BOX_FRAG, T_CHUNK, T_CODED, T_CPM,
                               T_MAP, T_QUERY, T_QUERY_FRAG, U4, VERSION, BoxPacket, Expected, Packet,
                               Precision, QueryPacket, box_dim, record_kind)
from cosim.wire.pose import pose_of_compact, pose_of_full
from cosim.wire.sizes import item_bytes


def as_view(data: object) -> memoryview:
    if type(data) is memoryview and data.format == "B" and data.ndim == 1:
        return data
    try:
        return memoryview(data).cast("B")            # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise PacketError("a packet must be a contiguous bytes-like object") from None


class Header(NamedTuple):
    """The checked header of a record. ``context`` is the bytes every record of one
    message repeats (all but first and n), compared to match fragments; the body
    lies in bytes [body_start, body_stop) of the record."""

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
    box_dim: int = BOX_DIM       # floats of a query's box block: 7, or 3 for centres only

    @property
    def is_box(self) -> bool:
        return self.rtype in (T_BOX, T_BOX_FRAG)

    @property
    def is_message(self) -> bool:
        return self.rtype in (T_QUERY, T_BOX)


def read_header(data: bytes | bytearray | memoryview, *, max_items: int = 1024,
                max_width: int = 1024, expect: Expected | None = None) -> Header:
    """Every check of a record but its body's values: limits, lengths, check value, pose,
    and, given ``expect``, its frame and timestamp."""
    view = as_view(data)
    if len(view) and view[0] >> 4 == FRAGMENT_TAG >> 4:
        header = _read_fragment_header(view, max_items, max_width)
    else:
        header = _read_full_header(view, max_items, max_width)
    if expect is not None:
        problem = expect.problem(header.frame, header.timestamp_s, not header.is_message)
        if problem:
            raise PacketError(problem)
    return header


def _read_full_header(view: memoryview, max_items: int, max_width: int) -> Header:
    size = len(view)
    if size < RECORD_OVERHEAD_BYTES:
        raise PacketError(f"truncated: {size} B is shorter than the {RECORD_OVERHEAD_BYTES} B "
                          f"header and check value")
    magic, vt, pcode, flags, mid, agent, frame, k, first, n, width, ts = \
        HEADER.unpack_from(view, 0)
    if magic != MAGIC:
        raise PacketError(f"bad magic 0x{magic:02X}")
    if vt >> 4 != VERSION:
        raise PacketError(f"version {vt >> 4} is not the supported {VERSION}")
    rtype = vt & 0x0F
    if rtype not in (T_QUERY, T_BOX):
        raise PacketError(f"packet type {rtype} is not a record")
    is_box = rtype == T_BOX
    if pcode >= len(PRECISIONS) or flags > (0 if is_box else 1):
        raise PacketError(f"bad precision {pcode} or flags {flags}")
    precision = PRECISIONS[pcode]
    kind = record_kind(is_box, bool(flags))
    if is_box and (precision != "fp32" or width != BOX_DIM):
        raise PacketError("a box record must be fp32 with width 7")
    if k > max_items or width > max_width:
        raise PacketError(f"k = {k} or D = {width} exceeds the limits {max_items} / {max_width}")
    if first != 0 or n != k:
        raise PacketError(f"items [{first}, {first + n}) are not the message's {k}")
    per_item = item_bytes(kind, precision, width)
    if size != RECORD_OVERHEAD_BYTES + n * per_item:
        raise PacketError(f"length {size} B does not match {n} items of {per_item} B")
    if check_value(view[:size - CHECK_BYTES]) != CHECK.unpack_from(view, size - CHECK_BYTES)[0]:
        raise PacketError("checksum mismatch")
    if not (math.isfinite(ts) and 0.0 <= ts <= MAX_TIMESTAMP_S):
        raise PacketError(f"timestamp {ts!r} is not a sim time")
    pose = pose_of_full(bytes(view[32:HEADER_BYTES]))
    context = bytes(view[1:18]) + bytes(view[22:HEADER_BYTES])
    return Header(rtype, precision, mid, agent, frame, k, first, n, width, ts, context, pose,
                  HEADER_BYTES, size - CHECK_BYTES, box_dim(kind))


def _read_fragment_header(view: memoryview, max_items: int, max_width: int) -> Header:
    size = len(view)
    if size < FRAGMENT_OVERHEAD_BYTES:
        raise PacketError(f"truncated: {size} B is shorter than the {FRAGMENT_OVERHEAD_BYTES} B "
                          f"fragment header and check value")
    tag, mid, agent, frame, ts_ms, kfn = FRAG.unpack_from(view, 0)
    is_box, centres_only, pcode = bool(tag & 4), bool(tag & 8), tag & 3
    if pcode >= len(PRECISIONS) or (is_box and (pcode or centres_only)):
        raise PacketError(f"bad fragment tag 0x{tag:02X}")
    precision = PRECISIONS[pcode]
    kind = record_kind(is_box, centres_only)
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
        fixed, step = item_bytes(kind, precision, 0), FEATURE_DTYPE[precision].itemsize
        per_item = body // n
        width = (per_item - fixed) // step
        if body % n or per_item < fixed or (per_item - fixed) % step or width > max_width:
            raise PacketError(f"length {size} B is not {n} queries of a width <= {max_width}")
    (crc,) = struct.unpack_from("<H", view, size - FRAGMENT_CHECK_BYTES)
    if crc16(view[:size - FRAGMENT_CHECK_BYTES]) != crc:
        raise PacketError("checksum mismatch")
    compact = bytes(view[14:FRAGMENT_HEADER_BYTES])
    context = bytes(view[:10]) + struct.pack("<HH", k, width) + compact
    return Header(T_BOX_FRAG if is_box else T_QUERY_FRAG, precision, mid, agent, frame, k,
                  first, n, width, ts_ms / 1000.0, context, pose_of_compact(compact),
                  FRAGMENT_HEADER_BYTES, size - FRAGMENT_CHECK_BYTES, box_dim(kind))


def body_arrays(header: Header, bodies: list[memoryview]) -> list[np.ndarray]:
    """Checked, writable item arrays of records that each hold ``header.n`` items, joined
    in order: [boxes, scores] or [boxes (or centres), scores, queries].

    The bodies are copied once into one buffer (M, bytes) and every array is a view
    of it (one record) or one copy of a column of it (several records), so a message
    of many fragments costs a handful of numpy calls, not a handful per fragment.
    """
    n, width, precision, b = header.n, header.width, header.precision, header.box_dim
    rows = len(bodies)
    buffer = bytearray(bodies[0]) if rows == 1 else bytearray(b"".join(bodies))
    raw = np.frombuffer(buffer, np.uint8).reshape(rows, -1)          # (M, body bytes)

    def block(start: int, stop: int, dtype: np.dtype) -> np.ndarray:
        """Bytes [start, stop) of every body as (M, values): a view for one record."""
        part = raw[:, start:stop]
        return (part if rows == 1 else np.ascontiguousarray(part)).view(dtype)

    if header.is_box:
        cut = 4 * BOX_DIM * n
        boxes = block(0, cut, F4).reshape(rows * n, BOX_DIM)
        scores = block(cut, cut + 4 * n, F4).reshape(rows * n)
        check_items(boxes, scores)
        return [boxes, scores]
    lead = n if precision == "int8" else 0          # the int8 scales come first
    at = 4 * (lead + (b + 1) * n)
    if lead:
        scales = block(0, 4 * n, F4).reshape(rows * n)
        if not (words_below(scales.view(U4), FINITE_LIMIT) and (not n or scales.min() >= 0)):
            raise PacketError("int8 scales must be finite and non-negative")
    boxes = block(4 * lead, 4 * (lead + b * n), F4).reshape(rows * n, b)
    scores = block(4 * (lead + b * n), at, F4).reshape(rows * n)
    check_items(boxes, scores)
    if precision == "fp32":
        queries = block(at, raw.shape[1], F4).reshape(rows * n, width)
    else:                                           # the conversion to float32 makes the copy
        queries = block(at, raw.shape[1], FEATURE_DTYPE[precision]).reshape(
            rows * n, width).astype(F4)
        if lead:
            with np.errstate(over="ignore"):        # a huge scale: caught by the bound below
                queries *= scales.reshape(rows * n, 1)
    check_features(queries)
    return [boxes, scores, queries]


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
                  max_width: int = 1024, expect: Expected | None = None
                  ) -> tuple[Header, Packet]:
    """Check and read one record (full or compact fragment); raises only PacketError."""
    view = as_view(data)
    header = read_header(view, max_items=max_items, max_width=max_width, expect=expect)
    return header, packet_of(header, body_arrays(header, [body_of(header, view)]))


def decode(data: bytes | bytearray | memoryview, *, max_items: int = 1024,
           max_width: int = 1024, expect: Expected | None = None) -> Packet:
    """Read an unfragmented message from :func:`encode`; raises only PacketError."""
    view = as_view(data)
    header = read_header(view, max_items=max_items, max_width=max_width, expect=expect)
    if not header.is_message:
        raise PacketError("a per-fragment record, not a whole message: use a Reassembler")
    return packet_of(header, body_arrays(header, [body_of(header, view)]))


def read_chunk(data: bytes | bytearray | memoryview) -> tuple[int, int, int, bytes]:
    """(message id, index, count, chunk bytes) of a whole-message chunk."""
    view = as_view(data)
    if len(view) <= CHUNK_HEADER_BYTES:
        raise PacketError(f"truncated chunk of {len(view)} B")
    magic, vt, mid, index, count = CHUNK.unpack_from(view, 0)
    if magic != MAGIC or vt != (VERSION << 4 | T_CHUNK):
        raise PacketError(f"not a version {VERSION} chunk (magic 0x{magic:02X}, 0x{vt:02X})")
    if not index < count:
        raise PacketError(f"chunk index {index} is not below its count {count}")
    return mid, index, count, bytes(view[CHUNK_HEADER_BYTES:])


@dataclass(frozen=True)
class CodedChunk:
    """One erasure-coded chunk as its header describes it (layout: :mod:`cosim.wire.format`)."""

    message_id: int
    index: int
    data: int
    count: int
    length: int            # of the full record
    part: bytes

    @property
    def piece_bytes(self) -> int:
        """L: the bytes of every chunk but the record's last piece."""
        return -(-self.length // self.data)

    def expected_bytes(self) -> int:
        """The bytes this chunk must hold after its header."""
        if self.index >= self.data:
            return self.piece_bytes
        return min(self.piece_bytes, self.length - self.index * self.piece_bytes)


def read_coded(data: bytes | bytearray | memoryview) -> CodedChunk:
    """A coded chunk's header and bytes, checked against each other; PacketError if not."""
    view = as_view(data)
    if len(view) <= CODED_HEADER_BYTES:
        raise PacketError(f"truncated coded chunk of {len(view)} B")
    magic, vt, mid, index, data_chunks, count, length = CODED.unpack_from(view, 0)
    if magic != MAGIC or vt != (VERSION << 4 | T_CODED):
        raise PacketError(f"not a version {VERSION} coded chunk (magic 0x{magic:02X}, "
                          f"0x{vt:02X})")
    if not (1 <= data_chunks <= count <= MAX_CODED_CHUNKS and index < count):
        raise PacketError(f"coded chunk {index} of {data_chunks} data / {count} chunks is "
                          f"not a valid code (at most {MAX_CODED_CHUNKS} chunks)")
    if not data_chunks <= length:
        raise PacketError(f"a record of {length} B cannot fill {data_chunks} chunks")
    chunk = CodedChunk(mid, index, data_chunks, count, length, bytes(view[CODED_HEADER_BYTES:]))
    if not (data_chunks - 1) * chunk.piece_bytes < length:
        raise PacketError(f"a record of {length} B does not make {data_chunks} chunks")
    if len(chunk.part) != chunk.expected_bytes():
        raise PacketError(f"coded chunk {index} holds {len(chunk.part)} B, its header says "
                          f"{chunk.expected_bytes()}")
    return chunk


def packet_type(data: bytes | bytearray | memoryview) -> str:
    """``"chunk"``, ``"coded"``, ``"cpm"``, ``"map"`` or ``"record"`` from the first bytes;
    PacketError for anything else."""
    view = as_view(data)
    if len(view) < 2:
        raise PacketError("truncated: no header")
    if view[0] >> 4 == FRAGMENT_TAG >> 4:
        return "record"
    magic, vt = view[0], view[1]
    if magic != MAGIC:
        raise PacketError(f"bad magic 0x{magic:02X}")
    if vt >> 4 != VERSION:
        raise PacketError(f"version {vt >> 4} is not the supported {VERSION}")
    return {T_CHUNK: "chunk", T_CODED: "coded", T_CPM: "cpm", T_MAP: "map"}.get(vt & 0x0F, "record")
