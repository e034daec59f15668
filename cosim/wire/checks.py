"""Check values of the wire format: Fletcher-64, CRC-16/CCITT-FALSE and value scans.

Numba kernels, compiled once and cached on disk. Fletcher-64 protects a full record
(the same pass tells whether its float32 words are finite and its scores
probabilities); CRC-16 protects a compact fragment. Both are defined over bytes and
know nothing of the record layout, which lives in :mod:`cosim.wire.codec`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_U4 = np.dtype("<u4")

_M32 = np.uint64(0xFFFFFFFF)
_BLOCK_WORDS = 1 << 15       # per block the u64 sums stay below 2^63


@njit(cache=True, nogil=True)
def fletcher_words(words):                # pragma: no cover - compiled
    """Fletcher-64 sums (mod 2^32 - 1) of uint32 words, blockwise.

    Over a block of L words, sum2 gains L x sum1 (before the block) plus
    sum_j (L - j) w_j = L x sum_j w_j - sum_j j w_j: two plain reductions, which the
    compiler vectorises, rather than the serial running sum of the definition.
    """
    u = np.uint64
    sum1, sum2 = u(0), u(0)
    for i in range(0, len(words), _BLOCK_WORDS):
        block = words[i:i + _BLOCK_WORDS]
        size = u(len(block))
        total, weighted = u(0), u(0)
        for j in range(len(block)):
            w = u(block[j])
            total += w
            weighted += u(np.uint32(j)) * w      # j < 2^15: a 32 x 32-bit multiply
        sum2 = (sum2 + size * sum1 + size * total - weighted) % _M32
        sum1 = (sum1 + total) % _M32
    return sum1, sum2


@njit(cache=True, nogil=True)
def finite_words(words):                  # pragma: no cover - compiled
    """True when no float32 bit pattern among ``words`` is NaN or infinite: adding
    2^23 to the exponent bits carries into bit 31 exactly when they are all set."""
    flags = np.uint32(0)
    for j in range(len(words)):
        flags |= (words[j] & np.uint32(0x7F800000)) + np.uint32(0x00800000)
    return (flags & np.uint32(0x80000000)) == 0


@njit(cache=True, nogil=True)
def probability_words(words):             # pragma: no cover - compiled
    """True when every float32 bit pattern is a number in [0, 1] (-0.0 included)."""
    ok = True
    for j in range(len(words)):
        ok &= (words[j] <= np.uint32(0x3F800000)) | (words[j] == np.uint32(0x80000000))
    return ok


@njit(cache=True, nogil=True)
def scan_words(words, float_lo, float_hi, score_lo, score_hi):   # pragma: no cover
    """One call per full record: Fletcher-64 of every word, whether the float32 words
    [float_lo, float_hi) are finite and the scores [score_lo, score_hi) probabilities."""
    sum1, sum2 = fletcher_words(words)
    return (sum1, sum2, finite_words(words[float_lo:float_hi]),
            probability_words(words[score_lo:score_hi]))


def fletcher_tail(sums: tuple[int, int], view: memoryview) -> tuple[int, int]:
    """Fold the zero-padded last partial word of ``view`` into Fletcher sums."""
    sum1, sum2 = int(sums[0]), int(sums[1])
    if len(view) % 4:
        sum1 = (sum1 + int.from_bytes(view[len(view) // 4 * 4:], "little")) % 0xFFFFFFFF
        sum2 = (sum2 + sum1) % 0xFFFFFFFF
    return sum1, sum2


def fletcher64(data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """(sum1, sum2) of Fletcher-64 over ``data`` as little-endian 32-bit words, the last
    partial word zero-padded."""
    view = memoryview(data).cast("B")
    return fletcher_tail(fletcher_words(np.frombuffer(view, _U4, len(view) // 4)), view)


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
