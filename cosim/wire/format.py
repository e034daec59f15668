"""The V2V wire format: CoCMT query messages and late-fusion box messages as bytes.

This module holds the layout (below), its constants, the packet dataclasses and the
bounds a decoded value must keep; it imports neither numba nor the codec, so the
scenario loader and anything that only sizes messages stay light.

A CAV's message for one frame is a set of *records*, each a header, a body of whole
items (queries or boxes) in column blocks, and a check value. It travels in one of
three layouts:

* ``per_fragment`` (the default): the items are split over compact records, each no
  larger than the MTU and each carrying what it needs to be fused alone (sender,
  frame, time, pose, its items' positions), so every fragment that arrives decodes on
  its own and the ego fuses the queries it holds.
* ``whole_message``: one full record cut into byte chunks behind a 10-byte chunk
  header; one lost chunk loses the message (what the peers do; kept for comparison).
  With parity (``channel.codec.parity``) the chunks are erasure-coded instead (type 4
  below): any ``data`` of them rebuild the record, so the message survives the loss
  of its parity chunks' worth of any chunks.
* ``message``: one full record, unfragmented (``encode``/``decode``).

Byte layout (version 4, little-endian)
--------------------------------------
Full record (types 1 = query message, 2 = box message), 88 bytes of overhead::

    off size type     field
      0    1 u8       magic 0xC7
      1    1 u8       version << 4 | type
      2    1 u8       precision: 0 fp32, 1 fp16, 2 int8 (boxes: always 0)
      3    1 u8       flags: bit 0 set = queries with their centres only (the paper's
                      message, below); the other bits reserved, 0; boxes: 0
      4    4 u32      message id (chosen by the sender; see "Message ids" below)
      8    4 u32      agent id
     12    4 u32      frame
     16    2 u16      k: items in the message
     18    2 u16      first: 0
     20    2 u16      n: k
     22    2 u16      width D of a query feature (boxes: 7)
     24    8 f64      timestamp_s, sim time of capture
     32   48 f32[3,4] pose rows 0..2, sender sensor frame -> world (row 3 is 0 0 0 1)
     80    .          body, n items
    -8     8 u64      XXH3-64 (seed 0) of every preceding byte

Compact fragment (the ``per_fragment`` layout), 31 bytes of overhead; unchanged since
version 3, whose fragments version 4 reads::

    off size type     field
      0    1 u8       tag: 0xE0 | centres << 3 | box << 2 | precision (box 1 for
                      boxes, which are fp32; centres 1 for queries with their centres
                      only)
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
a box 32 B. Full records and chunks of versions 1 to 3 are refused.

Whole-message chunk (type 3), 10 bytes of header, no check value of its own (the
XXH3-64 of the record it carries checks the reassembled bytes)::

      0    1 u8   magic 0xC7
      1    1 u8   version << 4 | 3
      2    4 u32  message id
      6    2 u16  index
      8    2 u16  count
     10    .      bytes [index * (mtu - 10), ...) of the encoded full record

Coded chunk (type 4, the ``whole_message`` layout with parity), 16 bytes of header, no
check value of its own either (the record's XXH3-64 checks what the code rebuilt)::

      0    1 u8   magic 0xC7
      1    1 u8   version << 4 | 4
      2    4 u32  message id
      6    2 u16  index: below ``data`` a piece of the record, from ``data`` on a parity chunk
      8    2 u16  data: chunks the record is cut into, ceil(length / (mtu - 16))
     10    2 u16  count: data + parity, at most 255
     12    4 u32  length: bytes of the encoded full record
     16    .      data chunk i: bytes [i * L, (i + 1) * L) of the record, L =
                  ceil(length / data) (the last one shorter); parity chunk: L bytes,
                  a Reed-Solomon combination of the data chunks zero-padded to L
                  (:mod:`cosim.wire.erasure`)

CPM segment (type 5, the ``cpm`` method), 24 bytes around an ETSI Collective
Perception Message (:mod:`cosim.wire.cpm`), one segment per packet, each read alone::

      0    1 u8   magic 0xC7
      1    1 u8   version << 4 | 5
      2    4 u32  message id (every segment of one CPM shares it)
      6    4 u32  agent id
     10    4 u32  frame
     14    2 u16  length L of the CPM
     16    L      the CPM, UPER (its own header says which segment of how many it is)
    -8     8 u64  XXH3-64 (seed 0) of every preceding byte

Map fragment (type 8, the feature-map methods): whole BEV cells with their indices,
each fragment read alone; its layout is in :mod:`cosim.wire.maps`.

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

Check values
------------
The full record's XXH3-64 (the ``xxhash`` package, the reference C implementation)
misses any accidental change, random or structured, with p ~ 2^-64 (it is no MAC:
a hostile sender signs what it likes, and the value checks behind it see that). It
replaced version 3's Fletcher-64, which could not tell a 32-bit word 0x00000000 from
0xFFFFFFFF (the two are one value modulo 2^32 - 1), so an agent id, frame or message
id of 0 turned into 4,294,967,295 passed. benchmarks/bench_codec.py times it at
17-28 GB/s on a 52 KB record, 3x Fletcher-64 and over 10x zlib's CRC-32; hardware
CRC-32C (the crc32c package) ran at 13-16 GB/s but checks 32 bits, not 64. The value
scans (finite, within the bounds below, scores probabilities) are numba kernels
beside it, one pass each.

The compact fragment's CRC-16 stays: it detects every burst of up to 16 bits, every
odd number of flipped bits, every 1- to 3-bit error in a fragment of up to 4,093 B
(Hamming distance 4 to 32,751 data bits) and every 32-bit word turned from 0x00000000 to
0xFFFFFFFF or back (the all-ones burst is not a multiple of its polynomial), and
misses other random corruption with p ~ 1.5e-5. A 32-bit check would cost 2 of the
31 bytes that keep per-fragment overhead under 3 %, and every packet already passed
the 802.11p frame's CRC-32, so this one guards the end-to-end path (transport,
reassembly, splices).

Sizes for 50 fp32 queries (422,400 bit of payload: 416,000 of features, centres and
scores and 6,400 of sizes and yaws; MTU 1,398 B): whole-message 426,224 bit in 39
packets (+0.90 %); per-fragment 434,800 bit in 50 packets (+2.94 %). With centres only
(the paper's 416,000 bit): 419,744 bit in 38 packets and 428,400 bit in 50.
:func:`cosim.wire.sizes.encoded_bits` gives the exact figure for any k, precision,
layout and MTU, and :func:`cosim.wire.sizes.fit_k` the largest k within a budget.

What the decoder accepts
------------------------
:func:`decode` and :class:`Reassembler` raise only PacketError. Lengths are compared
with the header before anything is allocated; k, D and the chunk count are bounded;
a packet longer than the reassembler's MTU is refused; the check value is verified
before any value is read; then the values themselves: finite, and within the bounds
below (the ``MAX_*`` constants), which honest stage-1 output never nears. A value
beyond them is malformed: its record is dropped and counted, never fused, so one
sender's absurd number cannot reach the ego's fusion. What lies within them is
trusted as the sender's perception: a plausible but false object (a ghost, a shifted
box, a pose that lies by a few metres) is misbehaviour detection, which this format
does not attempt. The frame and timestamp are checked against what the receiver
expects when it says so (:class:`Expected`).

Message ids
-----------
The format does not make a message id unique: the sender chooses it. The reassembler
tells messages apart by (sender, message id) and matches the fragments of one message
by the context they repeat (frame, timestamp, pose, k, precision, width); the
fragments of two messages of one sender that share all of these would mix into one.
The simulator keeps them apart by construction: a sender numbers its messages by
transport frame (``cosim.sim.exchange.message_id`` of
``cosim.link.transport.transport_frame``: frame x methods + method index, unique per
run below 2^32, and modulo 65,536 in a compact fragment) and the ego builds one
reassembler per transport frame, so a reassembler holds at most one message per
sender (tests/cosim/sim/test_message_ids.py).
"""

from __future__ import annotations

import math
import struct

from dataclasses import dataclass
from typing import Literal, Union

import numpy as np

Precision = Literal["fp32", "fp16", "int8"]
Layout = Literal["per_fragment", "whole_message", "message"]
Kind = Literal["query", "query_centre", "box"]

VERSION = 4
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
CODED_HEADER_BYTES = 16
CPM_HEADER_BYTES = 16
CPM_OVERHEAD_BYTES = CPM_HEADER_BYTES + CHECK_BYTES
MAX_CODED_CHUNKS = 255         # data + parity: distinct elements of GF(2^8) (erasure.py)
MAX_PARITY = 4.0               # parity chunks per data chunk
MAX_FRAGMENT_ITEMS = 0xFF      # n is 8 bits
MAX_FRAGMENTED_K = 0xFFF       # k and first are 12 bits
MAX_FRAGMENT_AGENT = 0xFF
POSITION_STEP_M = 1e-3
ANGLE_STEP_RAD = 2 * math.pi / 65536
MAX_COMPACT_POSITION_M = (2**23 - 1) * POSITION_STEP_M
BOX_DIM = 7

# ---------------------------------------------------------------- value bounds
# What a decoded value may be; beyond, its record is malformed. Each bound lies far
# outside what the shipped model and scenarios produce (the figures in brackets are
# the largest seen in 40 frames of scenarios/intersection.yaml, 35,250 queries).

# Query features are the stage-1 decoder's LayerNorm output, so |x| <= sqrt(D - 1) x
# max|gain| + max|bias| (16 for D = 256 at unit gain, 32 at D = 1,024) [4.9]. A power
# of two, so the scan compares exponent bits (no extra pass over the features).
MAX_FEATURE_ABS = 2.0 ** 8
# Box and query centres, each axis, in the sender's frame: twice the longest LiDAR
# range a scenario may set (lidar.range_m <= 500 m) [52 m].
MAX_CENTRE_M = 1000.0
# Box length, width and height: longer than any road vehicle (a 25.25 m road train) [14.2 m].
MAX_BOX_SIZE_M = 40.0
# Yaw: decoded headings are atan2's [-pi, pi]; a turn either way more still passes.
MAX_YAW_RAD = 2 * math.pi
# The sender's position in the world, each axis: float32 rounds it by 7.8 mm there, and
# the relative poses of the fusion would lose more beyond [110 m].
MAX_POSITION_M = 100_000.0
# Sim time: what a compact fragment's 32-bit milliseconds reach (49.7 days).
MAX_TIMESTAMP_S = 0xFFFFFFFF / 1000.0


@dataclass(frozen=True)
class Expected:
    """What a receiver knows of the frame it collects: a record of another frame, or
    captured more than ``tolerance_s`` after ``time_s`` or before ``time_s - max_age_s``,
    is malformed. The decoder
    compares the frame modulo 65,536 for a compact fragment, which carries no more."""

    frame: int
    time_s: float
    tolerance_s: float = 1e-3     # a compact fragment rounds time to the millisecond
    max_age_s: float = 0.0        # a record may describe the scene this much earlier

    def problem(self, frame: int, timestamp_s: float, compact: bool) -> str | None:
        """What contradicts this expectation, or None."""
        want = self.frame & 0xFFFF if compact else self.frame
        if frame != want:
            return f"frame {frame} is not the expected {want}"
        early = self.time_s - self.max_age_s - self.tolerance_s
        if not early <= timestamp_s <= self.time_s + self.tolerance_s:
            return (f"timestamp {timestamp_s:.3f} s is not within [{early:.3f}, "
                    f"{self.time_s + self.tolerance_s:.3f}] s, what is expected from the "
                    f"frame at {self.time_s:.3f} s")
        return None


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

# record types: 1 to 5 and 8 travel in a full record's, chunk's, CPM segment's or map
# fragment's header; compact fragments carry theirs in the tag, and 6, 7 name them in a
# decoded Header only
T_QUERY, T_BOX, T_CHUNK, T_CODED, T_CPM = 1, 2, 3, 4, 5
T_QUERY_FRAG, T_BOX_FRAG = 6, 7
T_MAP = 8
PRECISIONS: tuple[Precision, ...] = ("fp32", "fp16", "int8")
HEADER = struct.Struct("<BBBBIIIHHHHd")    # a full record up to and including timestamp_s (32 B)
FRAG = struct.Struct("<BHBHII")             # a fragment up to and including k | first | n (14 B)
CHUNK = struct.Struct("<BBIHH")
CODED = struct.Struct("<BBIHHHI")
CPM_HEADER = struct.Struct("<BBIIIH")
CHECK = struct.Struct("<Q")
FEATURE_DTYPE = {"fp32": np.dtype("<f4"), "fp16": np.dtype("<f2"), "int8": np.dtype("i1")}
F4 = np.dtype("<f4")
U4 = np.dtype("<u4")
U16 = 0xFFFF
U32 = 0xFFFFFFFF


def record_kind(is_box: bool, centres_only: bool) -> Kind:
    return "box" if is_box else ("query_centre" if centres_only else "query")


def box_dim(kind: Kind) -> int:
    """Floats of a query's box block: the whole box, or its centre alone."""
    return 3 if kind == "query_centre" else BOX_DIM
