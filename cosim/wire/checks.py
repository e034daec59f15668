"""Check values of the wire format and the scans of its values.

XXH3-64 (the ``xxhash`` package) protects a full record, CRC-16/CCITT-FALSE a compact
fragment (why these two: :mod:`cosim.wire.format`). Both are defined over bytes and
know nothing of the record layout. The value scans are numba kernels, compiled once
and cached on disk: one tells whether float32 words are within a power-of-two bound
from their exponent bits alone, the other whether boxes and scores are plausible.
"""

from __future__ import annotations

import math

import numpy as np
import xxhash

from numba import njit

from cosim.core.errors import PacketError
from cosim.wire.format import F4, MAX_BOX_SIZE_M, MAX_CENTRE_M, MAX_FEATURE_ABS, MAX_YAW_RAD, U4


def check_value(data: bytes | bytearray | memoryview) -> int:
    """XXH3-64, seed 0, of ``data``: the full record's check value."""
    return xxhash.xxh3_64_intdigest(data)


xxh3_64 = xxhash.xxh3_64     # the same, fed in parts: ``update(part)``, then ``intdigest()``


def _exponent_limit(bound: float) -> int:
    """What :func:`words_below` adds to a word's exponent bits so that it carries into
    bit 31 exactly when |x| >= ``bound`` (a power of two) or x is not finite."""
    exponent = math.frexp(bound)[1] - 1
    if bound != 2.0 ** exponent or not 0 < exponent + 127 < 255:
        raise ValueError(f"a word bound must be a power of two in float32's range, got {bound}")
    return 0x80000000 - ((exponent + 127) << 23)


FEATURE_LIMIT = _exponent_limit(MAX_FEATURE_ABS)
FINITE_LIMIT = 0x00800000        # carries for the all-ones exponent alone: NaN and infinities


@njit(cache=True, nogil=True)
def words_below(words, limit):            # pragma: no cover - compiled
    """True when every float32 bit pattern among ``words`` is a number whose exponent
    bits plus ``limit`` stay below bit 31: |x| < bound for ``_exponent_limit(bound)``,
    finite for FINITE_LIMIT. Two words at a time in a 64-bit lane, which the compiler
    vectorises; neither lane can carry into the other (the sum is below 2^32)."""
    pairs = len(words) // 2
    wide = words[:2 * pairs].view(np.uint64)
    add = np.uint64(limit) | (np.uint64(limit) << np.uint64(32))
    mask = np.uint64(0x7F8000007F800000)
    flags = np.uint64(0)
    for j in range(pairs):
        flags |= (wide[j] & mask) + add
    if len(words) % 2:
        flags |= np.uint64((words[-1] & np.uint32(0x7F800000)) + np.uint32(limit))
    return (flags & np.uint64(0x8000000080000000)) == 0


@njit(cache=True, nogil=True)
def items_problem(boxes, scores, max_centre, max_size, max_yaw):   # pragma: no cover
    """0 when every row of ``boxes`` (n, 7), or of centres (n, 3), lies within the bounds
    (|centre| <= max_centre per axis, 0 <= size <= max_size, |yaw| <= max_yaw) and every
    score is in [0, 1]; 1 for a bad box, 2 for a bad score. NaN fails every comparison."""
    n, dim = boxes.shape
    for i in range(n):
        for j in range(3):
            if not abs(boxes[i, j]) <= max_centre:
                return 1
        if dim == 7:
            for j in range(3, 6):
                if not 0.0 <= boxes[i, j] <= max_size:
                    return 1
            if not abs(boxes[i, 6]) <= max_yaw:
                return 1
    for i in range(len(scores)):
        if not 0.0 <= scores[i] <= 1.0:
            return 2
    return 0


def check_features(features: np.ndarray) -> None:
    """PacketError unless every value of a float32 array is finite with |x| < MAX_FEATURE_ABS."""
    flat = features.reshape(-1)
    if not (flat.dtype == F4 and flat.flags.c_contiguous):
        flat = np.ascontiguousarray(flat, F4)
    if not words_below(flat.view(U4), FEATURE_LIMIT):
        raise PacketError(f"a query feature is not finite or not below {MAX_FEATURE_ABS:g}")


def check_items(boxes: np.ndarray, scores: np.ndarray) -> None:
    """PacketError unless (n, 7) boxes or (n, 3) centres and (n,) scores are plausible."""
    problem = items_problem(boxes, scores, MAX_CENTRE_M, MAX_BOX_SIZE_M, MAX_YAW_RAD)
    if problem == 1:
        raise PacketError(f"a box is not finite, or its centre beyond +-{MAX_CENTRE_M:g} m, a "
                          f"size outside [0, {MAX_BOX_SIZE_M:g}] m or its yaw beyond "
                          f"+-{MAX_YAW_RAD:.3f} rad")
    if problem == 2:
        raise PacketError("scores are not probabilities in [0, 1]")


def _crc16_tables() -> np.ndarray:
    """(8, 256) CRC-16/CCITT tables: row j is the CRC (init 0) of a byte followed by j
    zero bytes, so eight bytes fold into the CRC at once (slicing-by-8)."""
    tables = np.zeros((8, 256), np.uint16)
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = (crc << 1) ^ 0x1021 if crc & 0x8000 else crc << 1
        tables[0, byte] = crc & 0xFFFF
    for j in range(1, 8):
        prev = tables[j - 1].astype(np.uint32)
        tables[j] = ((prev << 8) & 0xFFFF) ^ tables[0][prev >> 8]
    return tables


CRC_TABLES = _crc16_tables()


@njit(cache=True, nogil=True)
def crc16_kernel(data, crc, t):            # pragma: no cover - compiled
    """Continue CRC-16/CCITT (poly 0x1021, MSB first) over uint8 ``data``."""
    u = np.uint32
    c = u(crc)
    n = len(data)
    i = 0
    while i + 8 <= n:
        c = (u(t[7, (c >> 8) ^ data[i]]) ^ u(t[6, (c & 0xFF) ^ data[i + 1]])
             ^ u(t[5, data[i + 2]]) ^ u(t[4, data[i + 3]]) ^ u(t[3, data[i + 4]])
             ^ u(t[2, data[i + 5]]) ^ u(t[1, data[i + 6]]) ^ u(t[0, data[i + 7]]))
        i += 8
    while i < n:
        c = ((c << 8) & u(0xFFFF)) ^ u(t[0, ((c >> 8) ^ data[i]) & 0xFF])
        i += 1
    return c


@njit(cache=True, nogil=True)
def crc16_rows_kernel(rows, length, t):    # pragma: no cover - compiled
    """CRC-16/CCITT-FALSE of bytes [0, length) of every row of a (M, size) uint8 array."""
    out = np.empty(rows.shape[0], np.uint16)
    for r in range(rows.shape[0]):
        out[r] = crc16_kernel(rows[r, :length], 0xFFFF, t)
    return out


def crc16(*parts) -> int:
    """CRC-16/CCITT-FALSE (init 0xFFFF) of the concatenated bytes-like ``parts``."""
    crc = 0xFFFF
    for part in parts:
        crc = int(crc16_kernel(np.frombuffer(part, np.uint8), crc, CRC_TABLES))
    return crc
