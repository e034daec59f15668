"""BEV feature maps on the air: cells with their indices, every fragment read alone.

The feature-map methods (``attfuse``, ``where2comm``: :mod:`cosim.sim.methods`) send
a sender's BEV map, or the cells of it they chose, as map fragments (record type 8 of
:mod:`cosim.wire.format`). Each fragment carries whole cells, each with its index
in the sender's grid, and all it needs to be placed alone (sender, frame, time, pose,
grid), so a lost fragment is missing cells, never a lost map. Byte layout (version 4,
little-endian), 44 bytes of overhead::

    off size type     field
      0    1 u8       magic 0xC7
      1    1 u8       version << 4 | 8
      2    1 u8       precision: 0 fp32, 1 fp16, 2 int8
      3    1 u8       agent id (0..255)
      4    2 u16      message id mod 65,536
      6    2 u16      frame mod 65,536
      8    4 u32      timestamp, whole milliseconds of sim time
     12    9 i24[3]   sensor position x, y, z, millimetres (as a compact fragment's)
     21    6 i16[3]   yaw, pitch, roll, units of 2 pi / 65,536 rad
     27    1 u8       S: cells per side of the sender's grid (the map is S x S)
     28    2 u16      C: channels of a cell as sent (the map's, or its compressed code's)
     30    2 u16      cell size, millimetres (the grid spans +-S x cell / 2)
     32    2 u16      k: cells in the whole message
     34    2 u16      n: cells in this fragment (>= 1)
     36    .          body: int8 only: scales n x f32 (feature = int8 x scale); then
                      features n x C (f32, f16 or i8); then indices n x u16 (row-major
                      cell index y x S + x, distinct, below S x S)
     -8    8 u64      XXH3-64 (seed 0) of every preceding byte

A fp32 cell of 256 channels is 1,026 bytes, so one travels per 1,398-byte packet
(1,070 B); fp16 two (1,072 B), int8 five (1,354 B). :func:`map_bits` gives the exact
bits of n cells, :func:`fit_cells` the most cells within a budget.

The decoder refuses what the query decoder refuses (length against header, check value
first, values finite and below ``MAX_FEATURE_ABS``), and indices outside the grid or
repeated; the reassembler (:mod:`cosim.wire.reassembly`) keeps every fragment that
passed and refuses one whose cells overlap cells already held.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import struct
from dataclasses import dataclass

import numpy as np

from cosim.core.errors import PacketError
from cosim.wire.checks import check_features, check_value
from cosim.wire.encoding import quantised_int8
from cosim.wire.format import (CHECK, CHECK_BYTES, F4, FEATURE_DTYPE, MAGIC, MAX_FRAGMENT_AGENT,
                               PRECISIONS, T_MAP, VERSION, Expected, Precision)
from cosim.wire.pose import pose_bytes, pose_of_compact

MAP_HEADER = struct.Struct("<BBBBHHI15sBHHHH")     # up to and including n (36 B)
MAP_HEADER_BYTES = MAP_HEADER.size
MAP_OVERHEAD_BYTES = MAP_HEADER_BYTES + CHECK_BYTES
MAX_MAP_SIDE = 0xFF
MAX_MAP_CHANNELS = 4096
U2 = np.dtype("<u2")
assert MAP_HEADER_BYTES == 36


@dataclass(frozen=True, eq=False)
class MapPacket:
    """Cells of one sender's BEV map: ``features`` (n, C) float32 at ``indices`` (n,)
    (row-major in the sender's S x S grid of ``cell_m`` cells, centred on its sensor),
    ``pose`` (4, 4) sender sensor -> world; ``k`` is the cells held here, ``sent`` the
    cells of the whole message."""

    agent_id: int
    frame: int
    timestamp_s: float
    pose: np.ndarray
    side: int
    cell_m: float
    indices: np.ndarray
    features: np.ndarray
    precision: Precision = "fp32"
    sent: int | None = None

    @property
    def k(self) -> int:
        return len(self.indices)

    @property
    def channels(self) -> int:
        return self.features.shape[1]


def cell_bytes(channels: int, precision: Precision) -> int:
    """Bytes of one cell in a fragment: its features, its int8 scale, its index."""
    return channels * FEATURE_DTYPE[precision].itemsize + (4 if precision == "int8" else 0) + 2


def cells_per_fragment(channels: int, precision: Precision, mtu_bytes: int) -> int:
    return max(0, (mtu_bytes - MAP_OVERHEAD_BYTES) // cell_bytes(channels, precision))


@functools.cache
def map_bits(cells: int, channels: int, precision: Precision, mtu_bytes: int) -> int:
    """Bits of the fragments of ``cells`` cells (0 for none)."""
    per = cells_per_fragment(channels, precision, mtu_bytes)
    if cells and not per:
        raise ValueError(f"a cell of {channels} {precision} channels "
                         f"({cell_bytes(channels, precision)} B) does not fit a {mtu_bytes}-byte packet")
    return 8 * (cells * cell_bytes(channels, precision) + math.ceil(cells / per) * MAP_OVERHEAD_BYTES
                ) if cells else 0


def fit_cells(budget_bits: float, n_max: int, channels: int, precision: Precision,
              mtu_bytes: int) -> tuple[int, int]:
    """The most cells (<= ``n_max``) whose fragments fit ``budget_bits``, and their bits."""
    lo, hi = 0, n_max
    while lo < hi:
        mid = (lo + hi + 1) // 2
        lo, hi = (mid, hi) if map_bits(mid, channels, precision, mtu_bytes) <= budget_bits else (lo, mid - 1)
    return lo, map_bits(lo, channels, precision, mtu_bytes)


def map_packets(agent_id: int, frame: int, time_s: float, pose: np.ndarray, features: np.ndarray,
                indices: np.ndarray, *, side: int, cell_m: float, precision: Precision,
                message_id: int, mtu_bytes: int) -> list[bytes]:
    """``features`` (n, C) of the cells ``indices`` (n,) as map fragments of at most
    ``mtu_bytes``, in the given order (best cells first, so a budget cut keeps them)."""
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r} (accepted: {', '.join(PRECISIONS)})")
    features = np.ascontiguousarray(features, dtype=F4)
    indices = np.asarray(indices)
    n, channels = features.shape
    if indices.shape != (n,) or not 1 <= side <= MAX_MAP_SIDE or not 0 < channels <= MAX_MAP_CHANNELS:
        raise PacketError(f"cells (n, C) with n indices on a grid of 1..{MAX_MAP_SIDE} a side "
                          f"expected, got {features.shape}, {indices.shape}, side {side}")
    if n and (indices.min() < 0 or indices.max() >= side * side or len(np.unique(indices)) != n):
        raise PacketError("cell indices must be distinct and on the grid")
    if not 0 <= agent_id <= MAX_FRAGMENT_AGENT or n > 0xFFFF:
        raise PacketError(f"agent id {agent_id} or {n} cells beyond what a map fragment holds")
    check_features(features)
    _, compact = pose_bytes(np.ascontiguousarray(pose, dtype=np.float64).tobytes())
    if compact is None:
        raise PacketError("the sender's position is beyond what a map fragment carries")
    per = cells_per_fragment(channels, precision, mtu_bytes)
    if not per:
        raise PacketError(f"a cell of {channels} {precision} channels does not fit a "
                          f"{mtu_bytes}-byte packet")
    cell_mm = round(cell_m * 1000)
    if not 0 < cell_mm <= 0xFFFF:
        raise PacketError(f"cell size {cell_m} m is not within (0, 65.535] m")
    out = []
    for start in range(0, n, per):
        block = features[start:start + per]
        head = MAP_HEADER.pack(MAGIC, VERSION << 4 | T_MAP, PRECISIONS.index(precision), agent_id,
                               message_id & 0xFFFF, frame & 0xFFFF, round(time_s * 1000) & 0xFFFFFFFF,
                               compact, side, channels, cell_mm, n, len(block))
        if precision == "int8":
            scales, ints = quantised_int8(block)
            body = [scales.tobytes(), ints.tobytes()]
        else:
            body = [block.astype(FEATURE_DTYPE[precision]).tobytes()]
        data = head + b"".join(body) + indices[start:start + per].astype(U2).tobytes()
        out.append(data + CHECK.pack(check_value(data)))
    return out


@dataclass(frozen=True)
class MapFragment:
    """One map fragment as read: its message id, its context (the header bytes every
    fragment of its message repeats) and its cells."""

    message_id: int
    context: bytes
    cells: MapPacket


def read_map_packet(data: bytes, expect: Expected | None = None) -> MapFragment:
    """A map fragment's header, check value and cells; PacketError where any is wrong."""
    view = memoryview(data)
    size = len(view)
    if size < MAP_OVERHEAD_BYTES:
        raise PacketError(f"truncated: {size} B is shorter than a map fragment's "
                          f"{MAP_OVERHEAD_BYTES} B of framing")
    (magic, vt, precision, agent, mid, frame, ms, compact, side, channels, cell_mm, sent,
     n) = MAP_HEADER.unpack_from(view, 0)
    if magic != MAGIC or vt != (VERSION << 4 | T_MAP):
        raise PacketError(f"not a map fragment (magic 0x{magic:02X}, version/type 0x{vt:02X})")
    if precision >= len(PRECISIONS):
        raise PacketError(f"unknown precision code {precision}")
    name = PRECISIONS[precision]
    if not (side and channels and cell_mm and 1 <= n <= sent and channels <= MAX_MAP_CHANNELS
            and sent <= side * side):
        raise PacketError(f"map fragment of {n} of {sent} cells, {channels} channels on a "
                          f"{side} x {side} grid of {cell_mm} mm cells")
    if size != MAP_OVERHEAD_BYTES + n * cell_bytes(channels, name):
        raise PacketError(f"length {size} B does not match {n} cells of {channels} {name} channels")
    if check_value(view[:size - CHECK_BYTES]) != CHECK.unpack_from(view, size - CHECK_BYTES)[0]:
        raise PacketError("checksum mismatch")
    timestamp_s = ms / 1000.0
    if expect is not None:
        problem = expect.problem(frame, timestamp_s, True)
        if problem:
            raise PacketError(problem)
    offset = MAP_HEADER_BYTES
    if name == "int8":
        scales = np.frombuffer(view, F4, n, offset)
        offset += 4 * n
        ints = np.frombuffer(view, FEATURE_DTYPE[name], n * channels, offset).reshape(n, channels)
        offset += n * channels
        if not (np.isfinite(scales).all() and (scales >= 0).all()):
            raise PacketError("int8 scales must be finite and non-negative")
        features = ints.astype(F4) * scales[:, None]
    else:
        dtype = FEATURE_DTYPE[name]
        features = np.frombuffer(view, dtype, n * channels, offset).reshape(n, channels).astype(F4)
        offset += n * channels * dtype.itemsize
    check_features(features)
    indices = np.frombuffer(view, U2, n, offset).astype(np.int64)
    if indices.max() >= side * side or len(np.unique(indices)) != n:
        raise PacketError("cell indices must be distinct and on the grid")
    context = bytes(view[2:34])         # precision .. k: what every fragment of a message repeats
    return MapFragment(mid, context, MapPacket(agent, frame, timestamp_s, pose_of_compact(compact),
                                               side, cell_mm / 1000.0, indices, features, name, sent))


def joined(fragments: list[MapFragment]) -> MapPacket:
    """The cells of one message's arrived fragments, as one packet (context from the first)."""
    first = fragments[0].cells
    return dataclasses.replace(first, indices=np.concatenate([f.cells.indices for f in fragments]),
                               features=np.concatenate([f.cells.features for f in fragments]))
