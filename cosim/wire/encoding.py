"""Encoding: a packet as one full record (``encode``) or as the packets of a layout
(``fragment``). The encoder refuses what the decoder would (values beyond the bounds
of :mod:`cosim.wire.format` included), so whatever it sends decodes.
"""

from __future__ import annotations

import math

import numpy as np

from cosim.core.errors import PacketError
from cosim.wire.checks import (CRC_TABLES, check_features, check_items, crc16_rows_kernel,
                               xxh3_64)
from cosim.wire.erasure import parity_chunks
from cosim.wire.format import (BOX_DIM, CHECK, CHUNK, CHUNK_HEADER_BYTES, CODED,
                               DEFAULT_MTU_BYTES, F4,
                               FEATURE_DTYPE, FRAG, FRAGMENT_CHECK_BYTES, FRAGMENT_HEADER_BYTES,
                               FRAGMENT_OVERHEAD_BYTES, FRAGMENT_TAG, HEADER, MAGIC,
                               MAX_COMPACT_POSITION_M, MAX_FRAGMENT_AGENT, MAX_FRAGMENTED_K,
                               MAX_TIMESTAMP_S, PRECISIONS, T_BOX, T_CHUNK, T_CODED, T_QUERY, U16,
                               U32,
                               VERSION, BoxPacket, Kind, Layout, Packet, Precision)
from cosim.wire.pose import pose_bytes
from cosim.wire.sizes import coded_chunks, fragment_count, item_bytes, items_per_fragment


def _context(msg: Packet) -> tuple[int, int, float, tuple[bytes, bytes | None]]:
    """Validated (agent, frame, timestamp, pose bytes) of a message about to be encoded."""
    if not (0 <= int(msg.agent_id) <= U32 and 0 <= int(msg.frame) <= U32):
        raise PacketError("agent_id and frame must fit an unsigned 32-bit integer")
    ts = float(msg.timestamp_s)
    if not (math.isfinite(ts) and 0.0 <= ts <= MAX_TIMESTAMP_S):
        raise PacketError(f"timestamp_s must be finite in [0, {MAX_TIMESTAMP_S:g}], got {ts!r}")
    try:
        pose = np.ascontiguousarray(msg.pose, dtype=np.float64)
    except (TypeError, ValueError):
        raise PacketError("pose must be a finite rigid 4x4 transform") from None
    if pose.shape != (4, 4):
        raise PacketError("pose must be a finite rigid 4x4 transform")
    return int(msg.agent_id), int(msg.frame), ts, pose_bytes(pose.tobytes())


def _blocks(msg: Packet, precision: Precision) -> tuple[int, int, list[np.ndarray]]:
    """(type, width, column blocks with k rows each) of a validated message."""
    if isinstance(msg, BoxPacket):
        if precision != "fp32":
            raise ValueError("box messages travel at fp32 only")
        boxes = np.ascontiguousarray(msg.boxes, dtype=F4)
        scores = np.ascontiguousarray(msg.scores, dtype=F4)
        if boxes.ndim != 2 or boxes.shape[1] != BOX_DIM or scores.shape != (len(boxes),):
            raise PacketError(f"boxes must be (n, 7) with scores (n,), got {boxes.shape}, "
                              f"{scores.shape}")
        check_items(boxes, scores)
        return T_BOX, BOX_DIM, [boxes, scores]
    if precision not in FEATURE_DTYPE:
        raise ValueError(f"unknown precision {precision!r} (accepted: {', '.join(PRECISIONS)})")
    queries = np.ascontiguousarray(msg.queries, dtype=F4)
    boxes = np.ascontiguousarray(msg.boxes, dtype=F4)
    scores = np.ascontiguousarray(msg.scores, dtype=F4)
    if (queries.ndim != 2 or boxes.ndim != 2 or len(boxes) != len(queries)
            or boxes.shape[1] not in (3, BOX_DIM) or scores.shape != (len(queries),)):
        raise PacketError(f"queries (k, D), boxes (k, 7) or centres (k, 3), scores (k,) "
                          f"expected, got {queries.shape}, {boxes.shape}, {scores.shape}")
    check_items(boxes, scores)
    check_features(queries)
    if precision == "fp32":
        return T_QUERY, queries.shape[1], [boxes, scores, queries]
    if precision == "fp16":     # the features' bound lies well inside fp16's 65,504
        return T_QUERY, queries.shape[1], [boxes, scores, queries.astype("<f2")]
    scales, ints = quantised_int8(queries)
    return T_QUERY, queries.shape[1], [scales, boxes, scores, ints]


def quantised_int8(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, D) float32 -> per-row scales (n,) f32 and (n, D) int8, value = int8 x scale: the
    scale maps the row's largest magnitude to 127 (a row of zeros keeps scale 0)."""
    peak = np.abs(rows).max(axis=1) if rows.shape[1] else np.zeros(len(rows), F4)
    scales = (peak / 127.0).astype(F4)
    safe = np.where(scales > 0, scales, 1.0).astype(F4)
    ints = np.clip(np.rint(rows / safe[:, None]), -127, 127).astype("i1")
    return scales, ints



def _bytes_of(block: np.ndarray) -> memoryview:
    return memoryview(block.reshape(-1).view(np.uint8))   # C-contiguous blocks: no copy


def _prepare(msg: Packet, precision: Precision, message_id: int):
    if not 0 <= message_id <= U32:
        raise ValueError("message_id must fit an unsigned 32-bit integer")
    context = _context(msg)
    rtype, width, blocks = _blocks(msg, precision)
    k = len(blocks[0])
    if k > U16 or width > U16:
        raise PacketError(f"k = {k} and D = {width} must each be at most {U16}")
    return context, rtype, width, blocks, k


def _kind_of(msg: Packet) -> Kind:
    return "box" if isinstance(msg, BoxPacket) else msg.kind


def _full_record(rtype: int, precision: Precision, message_id: int, context: tuple, k: int,
                 width: int, blocks: list[np.ndarray], kind: Kind) -> bytes:
    agent, frame, ts, (pose_rows, _) = context
    flags = 1 if kind == "query_centre" else 0
    parts = [HEADER.pack(MAGIC, VERSION << 4 | rtype, PRECISIONS.index(precision), flags,
                         message_id, agent, frame, k, 0, k, width, ts), pose_rows,
             *(_bytes_of(block) for block in blocks)]
    check = xxh3_64()               # over the parts, so the record is copied once, by join
    for part in parts:
        check.update(part)
    parts.append(CHECK.pack(check.intdigest()))
    return b"".join(parts)


def encode(msg: Packet, precision: Precision = "fp32", *, message_id: int = 0) -> bytes:
    """One unfragmented full record (the ``message`` layout), read back by :func:`decode`."""
    context, rtype, width, blocks, k = _prepare(msg, precision, message_id)
    return _full_record(rtype, precision, message_id, context, k, width, blocks, _kind_of(msg))


def fragment(msg: Packet, precision: Precision = "fp32", *, mtu_bytes: int = DEFAULT_MTU_BYTES,
             layout: Layout = "per_fragment", message_id: int = 0,
             parity: float = 0.0) -> list[bytes]:
    """The packets of one message, each at most ``mtu_bytes`` long, in send order.

    Per-fragment records hold whole items, the best-scored first when the message is
    sorted by score, so a sender whose last fragments miss the deadline loses its
    weakest queries. A whole message with ``parity`` (parity chunks per data chunk) is
    erasure-coded: its data chunks, then its parity chunks.
    """
    if layout == "message":
        return [encode(msg, precision, message_id=message_id)]
    context, rtype, width, blocks, k = _prepare(msg, precision, message_id)
    kind = _kind_of(msg)
    count = fragment_count(k, kind=kind, precision=precision, width=width, layout=layout,
                           mtu_bytes=mtu_bytes, parity=parity)
    if count > U16:
        raise ValueError(f"{count} fragments exceed the {U16} a message may have")
    if layout == "whole_message" and parity:
        record = _full_record(rtype, precision, message_id, context, k, width, blocks, kind)
        return _coded(record, message_id, parity, mtu_bytes)
    if layout == "whole_message":
        record = _full_record(rtype, precision, message_id, context, k, width, blocks, kind)
        room = mtu_bytes - CHUNK_HEADER_BYTES
        return [CHUNK.pack(MAGIC, VERSION << 4 | T_CHUNK, message_id, i, count)
                + record[i * room:(i + 1) * room] for i in range(count)]
    if layout != "per_fragment":
        raise ValueError(f"unknown layout {layout!r}")
    return _fragments(rtype, precision, message_id, context, k, width, blocks, kind, mtu_bytes)


def _coded(record: bytes, message_id: int, parity: float, mtu_bytes: int) -> list[bytes]:
    """The coded chunks of a full record: data chunks of L bytes (the last shorter),
    then the parity chunks of the record zero-padded to data x L."""
    data, extra, length = coded_chunks(len(record), parity, mtu_bytes)
    padded = np.zeros(data * length, np.uint8)
    padded[:len(record)] = np.frombuffer(record, np.uint8)
    pieces = [record[i * length:(i + 1) * length] for i in range(data)]
    pieces += [row.tobytes() for row in parity_chunks(padded.reshape(data, length), extra)]
    count = data + extra
    return [CODED.pack(MAGIC, VERSION << 4 | T_CODED, message_id, i, data, count, len(record))
            + piece for i, piece in enumerate(pieces)]


def _fragments(rtype: int, precision: Precision, message_id: int, context: tuple, k: int,
               width: int, blocks: list[np.ndarray], kind: Kind, mtu_bytes: int) -> list[bytes]:
    """The compact fragments of a validated message, built a group of equal ones at once."""
    agent, frame, ts, (_, compact) = context
    if compact is None:
        raise PacketError(f"a sender position beyond +-{MAX_COMPACT_POSITION_M:.3f} m cannot "
                          f"travel per fragment: use the whole_message layout")
    if agent > MAX_FRAGMENT_AGENT or k > MAX_FRAGMENTED_K:
        raise PacketError(f"agent id {agent} (<= {MAX_FRAGMENT_AGENT}) or k = {k} "
                          f"(<= {MAX_FRAGMENTED_K}) does not fit a compact fragment: use the "
                          f"whole_message layout")
    ts_ms = round(ts * 1000.0)          # <= U32: MAX_TIMESTAMP_S is what 32-bit ms reach
    tag = (FRAGMENT_TAG | (8 if kind == "query_centre" else 0) | (4 if rtype == T_BOX else 0)
           | PRECISIONS.index(precision))
    header = np.frombuffer(FRAG.pack(tag, message_id & U16, agent, frame & U16, ts_ms, 0)
                           + compact, np.uint8)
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
