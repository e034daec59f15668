"""Reassembly: the packets of many messages, in any order, with duplicates and gaps.

The byte layouts live in :mod:`cosim.wire.format`; this module only keeps what
arrived of each message and, in ``finish``, hands over what the ego can fuse: every
compact fragment that passed its checks (``per_fragment``), or a whole message when
every chunk came (``whole_message``; when coded, when any ``data`` of its chunks came,
rebuilt by :mod:`cosim.wire.erasure`), or an unfragmented record (``message``), the
segments of a CPM (``cpm``), or the cells of a map's fragments (``map``).

Memory is bounded by the limits, never by a length field in the input: no packet
longer than the MTU is kept, and every packet held is charged its length plus
``PACKET_COST_BYTES`` against ``max_held_bytes``, the bound on all open messages
together.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from cosim.core.errors import PacketError
from cosim.wire.decoding import (CodedChunk, Header, as_view, body_arrays, body_of, decode_record,
                               packet_of, packet_type, read_chunk, read_coded, read_header)
from cosim.wire.cpm import CpmRecord, read_cpm_packet
from cosim.wire.erasure import recover
from cosim.wire.format import DEFAULT_MTU_BYTES, BoxPacket, Expected, Packet
from cosim.wire.maps import MapFragment, joined, read_map_packet

# What the objects that keep one packet cost beyond its bytes (its header tuple, the
# context bytes, a memoryview, a dict slot): measured near 450 B in CPython 3.11, so
# that a flood of tiny packets is bounded too.
PACKET_COST_BYTES = 512
# 15 CAVs (agents.max_agents <= 16) each sending 1,024 fp32 queries per fragment hold
# 16.7 MB with the per-packet cost; twice that.
DEFAULT_MAX_HELD_BYTES = 32 * 2**20


@dataclass(frozen=True, eq=False)
class Received:
    """What the ego holds of one message after a frame's fragments arrived.

    ``packet`` is None when nothing of it can be fused (a whole message with a chunk
    missing, or bytes that failed their checks: ``error`` says which). ``indices``
    (n,) gives each held item's position in the sender's message, so the ego knows
    which of the sender's top-k it holds. ``k`` and ``expected`` (fragments the
    sender sent) are None where the arrived bytes do not tell. ``rejected`` counts
    packets whose header and check value passed but whose values did not (NaN, a
    score outside [0, 1], a value beyond the bounds of :mod:`cosim.wire.format`), or,
    for a whole message, the chunks of a record that failed: dropped here, not in
    ``add``, and as malformed as those ``add`` refused. ``message_id`` is the
    sender's id modulo 65,536 for ``per_fragment`` messages (what a compact fragment
    carries), the full id otherwise.
    """

    sender: int
    message_id: int
    layout: Literal["per_fragment", "whole_message", "message", "cpm", "map"]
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
    """What came of one whole message; ``coded`` is the header of its first coded
    chunk (every other must agree with it), None for plain chunks."""

    def __init__(self, count: int, coded: CodedChunk | None = None):
        self.count = count
        self.coded = coded
        self.parts: dict[int, bytes] = {}
        self.duplicates = 0

    @property
    def needed(self) -> int:
        return self.count if self.coded is None else self.coded.data


class _Pieces:
    def __init__(self, header: Header):
        self.header = header
        self.held = bytearray(header.k)                  # 1 at item positions received
        self.records: dict[int, tuple[Header, memoryview]] = {}
        self.duplicates = 0


class _Segments:
    """What came of one CPM: its segments by number."""

    def __init__(self, total: int):
        self.total = total
        self.parts: dict[int, tuple[CpmRecord, bytes]] = {}
        self.duplicates = 0


class _Cells:
    """What came of one map: its fragments, and which of the sender's cells they hold."""

    def __init__(self, first: MapFragment):
        self.context = first.context
        self.held = bytearray(first.cells.side ** 2)
        self.parts: list[tuple[MapFragment, bytes]] = []
        self.duplicates = 0


_NO_ITEMS = np.zeros(0, dtype=np.int64)


class Reassembler:
    """Collects the packets of many messages in any order, with duplicates and gaps.

    Messages are told apart by (sender, message id); ``sender`` comes from the
    transport (the key a packet arrived on). The sender must not reuse a message id
    within one reassembler's lifetime (see "Message ids" in :mod:`cosim.wire.format`).
    ``add`` raises PacketError for a packet that is malformed (longer than
    ``mtu_bytes`` included) or contradicts what already arrived of its message, or
    that would take the bytes held past ``max_held_bytes``, and keeps what it had;
    ``finish`` decodes and hands over every open message and starts afresh. Given
    ``expect``, a record of another frame or time is malformed too.
    """

    def __init__(self, *, mtu_bytes: int = DEFAULT_MTU_BYTES, max_items: int = 1024,
                 max_width: int = 1024, max_messages: int = 1024, max_fragments: int = 4096,
                 max_held_bytes: int = DEFAULT_MAX_HELD_BYTES, expect: Expected | None = None):
        self.mtu_bytes = mtu_bytes
        self.max_items = max_items
        self.max_width = max_width
        self.max_messages = max_messages
        self.max_fragments = max_fragments
        self.max_held_bytes = max_held_bytes
        self.expect = expect
        self.held_bytes = 0
        self._open: dict[tuple[int, int], _Chunks | _Pieces | tuple[Header, memoryview]] = {}

    def add(self, data: bytes | bytearray | memoryview, sender: int = 0) -> None:
        view = as_view(data)
        if len(view) > self.mtu_bytes:
            raise PacketError(f"a packet of {len(view)} B exceeds the MTU of {self.mtu_bytes} B")
        kind = packet_type(view)
        if kind == "chunk":
            self._add_chunk(view, sender)
        elif kind == "coded":
            self._add_coded(read_coded(view), sender)
        elif kind == "cpm":
            data = bytes(view)                               # kept: its own copy
            self._add_cpm(read_cpm_packet(data), data, sender)
        elif kind == "map":
            data = bytes(view)
            self._add_map(read_map_packet(data, self.expect), data, sender)
        else:
            view = as_view(bytes(view)) if not isinstance(data, bytes) else view  # own it
            self._add_record(read_header(view, max_items=self.max_items,
                                         max_width=self.max_width, expect=self.expect),
                             view, sender)

    def _charge(self, size: int) -> None:
        """Count a packet about to be kept against max_held_bytes."""
        cost = size + PACKET_COST_BYTES
        if self.held_bytes + cost > self.max_held_bytes:
            raise PacketError(f"holding {self.held_bytes + cost} B would exceed "
                              f"{self.max_held_bytes} B")
        self.held_bytes += cost

    def _slot(self, key: tuple[int, int]) -> None:
        if key not in self._open and len(self._open) >= self.max_messages:
            raise PacketError(f"more than {self.max_messages} messages open at once")

    def _add_chunk(self, view: memoryview, sender: int) -> None:
        mid, index, count, part = read_chunk(view)
        if count > self.max_fragments:
            raise PacketError(f"a message of {count} chunks exceeds {self.max_fragments}")
        key = (sender, mid)
        self._slot(key)
        known = self._open.get(key)
        state = _Chunks(count) if known is None else known
        if not isinstance(state, _Chunks) or state.coded is not None or state.count != count:
            raise PacketError(f"chunk {index}/{count} contradicts message {mid} of sender "
                              f"{sender}")
        self._keep(key, state, index, part)

    def _add_coded(self, chunk: CodedChunk, sender: int) -> None:
        key = (sender, chunk.message_id)
        self._slot(key)
        known = self._open.get(key)
        state = _Chunks(chunk.count, chunk) if known is None else known
        if not (isinstance(state, _Chunks) and state.coded is not None
                and (state.coded.data, state.coded.count, state.coded.length)
                == (chunk.data, chunk.count, chunk.length)):
            raise PacketError(f"coded chunk {chunk.index}/{chunk.count} contradicts message "
                              f"{chunk.message_id} of sender {sender}")
        self._keep(key, state, chunk.index, chunk.part)

    def _keep(self, key: tuple[int, int], state: _Chunks, index: int, part: bytes) -> None:
        """Hold chunk ``index`` of a whole message: a duplicate is counted, a different
        chunk under a held index is malformed."""
        if index in state.parts:
            if state.parts[index] != part:
                raise PacketError(f"chunk {index} of message {key[1]} arrived twice, different")
            state.duplicates += 1
            return
        self._charge(len(part))
        state.parts[index] = part
        self._open[key] = state

    def _add_cpm(self, record: CpmRecord, data: bytes, sender: int) -> None:
        cpm = record.cpm
        if self.expect is not None:
            problem = self.expect.problem(record.frame, cpm.time_s, False)
            if problem:
                raise PacketError(problem)
        number, total = cpm.segment or (1, 1)
        if not 1 <= number <= total:
            raise PacketError(f"CPM segment {number} of {total}")
        key = (sender, record.message_id)
        self._slot(key)
        known = self._open.get(key)
        state = _Segments(total) if known is None else known
        if not isinstance(state, _Segments) or state.total != total:
            raise PacketError(f"CPM segment {number}/{total} contradicts message "
                              f"{record.message_id} of sender {sender}")
        if state.parts:
            first = next(iter(state.parts.values()))[0]
            if (first.agent_id, first.frame, first.cpm.time_s) != (record.agent_id, record.frame,
                                                                  cpm.time_s):
                raise PacketError(f"CPM segment {number}/{total} contradicts its other segments")
        if number in state.parts:
            if state.parts[number][1] != data:
                raise PacketError(f"CPM segment {number} of message {record.message_id} arrived "
                                  "twice, different")
            state.duplicates += 1
            return
        self._charge(len(data))
        state.parts[number] = (record, data)
        self._open[key] = state

    def _add_map(self, fragment: MapFragment, data: bytes, sender: int) -> None:
        key = (sender, fragment.message_id)
        self._slot(key)
        known = self._open.get(key)
        state = _Cells(fragment) if known is None else known
        if not isinstance(state, _Cells) or state.context != fragment.context:
            raise PacketError(f"map fragment contradicts message {fragment.message_id} of "
                              f"sender {sender}")
        cells = fragment.cells.indices
        if any(state.held[i] for i in cells.tolist()):
            if any(data == held for _, held in state.parts):
                state.duplicates += 1
                return
            raise PacketError(f"map fragment's cells overlap cells of message "
                              f"{fragment.message_id} already held")
        if len(state.parts) >= self.max_fragments:
            raise PacketError(f"message {fragment.message_id} has more than {self.max_fragments} "
                              f"fragments")
        self._charge(len(data) + (len(state.held) if known is None else 0))
        for i in cells.tolist():
            state.held[i] = 1
        state.parts.append((fragment, data))
        self._open[key] = state

    def _add_record(self, header: Header, view: memoryview, sender: int) -> None:
        key = (sender, header.message_id)
        self._slot(key)
        known = self._open.get(key)
        if header.is_message:
            if known is None:
                self._charge(len(view))
                self._open[key] = (header, view)
            elif not (isinstance(known, tuple) and known[1] == view):
                raise PacketError(f"message {header.message_id} of sender {sender} arrived "
                                  f"twice, different")
            return
        state = _Pieces(header) if known is None else known
        if not isinstance(state, _Pieces) or state.header.context != header.context:
            raise PacketError(f"fragment of message {header.message_id} contradicts its "
                              f"earlier fragments")
        if header.first in state.records and state.records[header.first][0].n == header.n:
            state.duplicates += 1
            return
        first, stop = header.first, header.first + header.n
        if any(state.held[first:stop]):
            raise PacketError(f"fragment items [{first}, {stop}) overlap items already held")
        if len(state.records) >= self.max_fragments:
            raise PacketError(f"message {header.message_id} has more than {self.max_fragments} "
                              f"fragments")
        self._charge(len(view) + (header.k if known is None else 0))  # + the map of items held
        self._open[key] = state
        state.held[first:stop] = b"\x01" * header.n
        state.records[header.first] = (header, view)

    def finish(self) -> list[Received]:
        """Every open message, ordered by (sender, message id); the reassembler empties."""
        out = [self._result(key, state) for key, state in sorted(self._open.items(),
                                                                  key=lambda kv: kv[0])]
        self._open.clear()
        self.held_bytes = 0
        return out

    def _result(self, key: tuple[int, int], state) -> Received:
        sender, mid = key
        if isinstance(state, tuple):
            try:
                header, packet = decode_record(state[1], max_items=self.max_items,
                                               max_width=self.max_width, expect=self.expect)
            except PacketError as exc:
                return Received(sender, mid, "message", None, _NO_ITEMS, state[0].k, 1, 1, 0,
                                1, str(exc))
            return Received(sender, mid, "message", packet, np.arange(header.k), header.k, 1, 1, 0)
        if isinstance(state, _Chunks):
            return self._whole(sender, mid, state)
        if isinstance(state, _Segments):
            return _segments(sender, mid, state)
        if isinstance(state, _Cells):
            packet = joined([f for f, _ in state.parts])
            return Received(sender, mid, "map", packet, packet.indices, packet.sent,
                            len(state.parts), None, state.duplicates)
        return self._pieces(sender, mid, state)

    def _whole(self, sender: int, mid: int, state: _Chunks) -> Received:
        got = len(state.parts)
        if got < state.needed:
            return Received(sender, mid, "whole_message", None, _NO_ITEMS, None, got,
                            state.count, state.duplicates)
        try:
            blob = _record_of(state)
        except PacketError as exc:    # cannot happen for chunks read_coded passed
            return Received(sender, mid, "whole_message", None, _NO_ITEMS, None, got,
                            state.count, state.duplicates, got, str(exc))
        try:
            header, packet = decode_record(blob, max_items=self.max_items,
                                           max_width=self.max_width, expect=self.expect)
            if not header.is_message or header.message_id != mid:
                raise PacketError("the chunks do not carry their message")
        except PacketError as exc:
            return Received(sender, mid, "whole_message", None, _NO_ITEMS, None, got,
                            state.count, state.duplicates, got, str(exc))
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
                    body_arrays(header, [body_of(header, view)])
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
        return Received(sender, mid, "per_fragment", packet_of(state.header, arrays), indices,
                        state.header.k, len(records), None, state.duplicates, rejected)


def _segments(sender: int, mid: int, state: _Segments) -> Received:
    """The boxes of every CPM segment that came, in segment order, as one box packet
    (pose and time from the first: every segment carries the same)."""
    records = [state.parts[n][0] for n in sorted(state.parts)]
    first = records[0]
    cpms = [r.cpm for r in records]
    packet = BoxPacket(first.agent_id, first.frame, first.cpm.time_s, first.cpm.pose,
                       np.concatenate([c.boxes for c in cpms]).astype(np.float32),
                       np.concatenate([c.scores for c in cpms]).astype(np.float32))
    indices = np.concatenate([c.object_ids for c in cpms])
    k = len(indices) if len(records) == state.total else None
    return Received(sender, mid, "cpm", packet, indices, k, len(records), state.total,
                    state.duplicates)


def _record_of(state: _Chunks) -> bytes:
    """The full record a whole message's chunks carry (rebuilt, when coded, from any
    ``data`` of them)."""
    coded = state.coded
    if coded is None:
        return b"".join(state.parts[i] for i in range(state.count))
    if all(i in state.parts for i in range(coded.data)):
        return b"".join(state.parts[i] for i in range(coded.data))
    length = coded.piece_bytes
    rows = {}
    for index, part in state.parts.items():
        row = np.zeros(length, np.uint8)
        row[:len(part)] = np.frombuffer(part, np.uint8)
        rows[index] = row
    return recover(rows, coded.data, coded.count).tobytes()[:coded.length]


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
        parts.append(body_arrays(header, [body_of(h, v) for h, v in records[start:stop]]))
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
