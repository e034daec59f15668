"""Erasure coding of a message's chunks: any ``data`` of its ``count`` chunks rebuild it.

A systematic Reed-Solomon code over GF(2^8) (the field of the AES and QR codes: the
polynomial x^8 + x^4 + x^3 + x^2 + 1, 0x11D). The first ``data`` chunks are the
message's bytes as they are; each parity chunk is a GF(2^8) combination of all of them
with the coefficients of a Cauchy matrix, C[j, i] = 1 / (x_j + y_i) with
x_j = data + j and y_i = i. Every square submatrix of a Cauchy matrix is invertible,
so every ``data`` rows of the generator [I; C] are too: the code is MDS, and a message
survives the loss of any ``count - data`` of its chunks, at most 255 chunks in all
(the x's and y's are distinct elements of the field).

Encoding costs ``data`` x ``parity`` table look-ups per byte of chunk; decoding
inverts the ``data`` x ``data`` submatrix of the chunks that came (Gauss-Jordan over
the field) and rebuilds only the data chunks that did not. Pure arithmetic on bytes:
this module knows no layout.
"""

from __future__ import annotations

import numpy as np

from numba import njit

from cosim.core.errors import PacketError
from cosim.wire.format import MAX_CODED_CHUNKS as MAX_CHUNKS

_POLY = 0x11D


def _tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """exp (510,), log (256,) and the full product table (256, 256) of GF(2^8)."""
    exp = np.zeros(510, np.uint8)
    log = np.zeros(256, np.int64)
    x = 1
    for i in range(255):
        exp[i] = x
        log[x] = i
        x <<= 1
        if x & 0x100:
            x ^= _POLY
    exp[255:] = exp[:255]
    a = np.arange(256)
    product = exp[(log[a][:, None] + log[a][None, :])]
    product[0, :] = 0
    product[:, 0] = 0
    return exp, log, np.ascontiguousarray(product)


EXP, LOG, PRODUCT = _tables()


def inverse(a: np.ndarray) -> np.ndarray:
    """Elementwise multiplicative inverse of non-zero field elements."""
    return EXP[255 - LOG[np.asarray(a, np.int64)]]


def cauchy(data: int, parity: int) -> np.ndarray:
    """(parity, data) the coefficients of the parity chunks."""
    x = data + np.arange(parity)
    y = np.arange(data)
    return inverse(x[:, None] ^ y[None, :])


@njit(cache=True, nogil=True)
def combine(coefficients, rows, product):        # pragma: no cover - compiled
    """(r, L) the GF(2^8) products ``coefficients`` (r, k) x ``rows`` (k, L)."""
    r, k = coefficients.shape
    out = np.zeros((r, rows.shape[1]), np.uint8)
    for j in range(r):
        for i in range(k):
            c = coefficients[j, i]
            if c == 0:
                continue
            table = product[c]
            for b in range(rows.shape[1]):
                out[j, b] ^= table[rows[i, b]]
    return out


def parity_chunks(chunks: np.ndarray, parity: int) -> np.ndarray:
    """(parity, L) the parity chunks of ``chunks`` (data, L) uint8."""
    data = len(chunks)
    if data + parity > MAX_CHUNKS:
        raise ValueError(f"{data} + {parity} chunks exceed the {MAX_CHUNKS} the code allows")
    if not parity:
        return np.zeros((0, chunks.shape[1]), np.uint8)
    return combine(cauchy(data, parity), np.ascontiguousarray(chunks, np.uint8), PRODUCT)


def _invert(matrix: np.ndarray) -> np.ndarray:
    """The inverse of a square matrix over GF(2^8) (Gauss-Jordan)."""
    n = len(matrix)
    work = np.concatenate([matrix.astype(np.uint8), np.eye(n, dtype=np.uint8)], axis=1)
    for col in range(n):
        pivots = np.flatnonzero(work[col:, col])
        if not len(pivots):
            raise PacketError("the chunks that came do not determine the message")
        p = col + pivots[0]
        if p != col:
            work[[col, p]] = work[[p, col]]
        work[col] = PRODUCT[inverse(work[col, col])][work[col]]
        others = np.flatnonzero(work[:, col])
        others = others[others != col]
        if len(others):
            factors = work[others, col]
            work[others] ^= PRODUCT[factors[:, None], work[col][None, :]]
    return work[:, n:]


def recover(chunks: dict[int, np.ndarray], data: int, count: int) -> np.ndarray:
    """(data, L) the data chunks, from any ``data`` of the ``count`` chunks (index ->
    (L,) uint8, every one of one length); PacketError when fewer came."""
    if len(chunks) < data:
        raise PacketError(f"{len(chunks)} of {count} chunks cannot rebuild {data}")
    if not data:
        return np.zeros((0, 0), np.uint8)
    length = len(next(iter(chunks.values())))
    out = np.zeros((data, length), np.uint8)
    missing = [i for i in range(data) if i not in chunks]
    for i in range(data):
        if i in chunks:
            out[i] = chunks[i]
    if not missing:
        return out
    used = sorted(chunks)[:data]              # data chunks sort first: fewest unknowns
    generator = np.zeros((data, data), np.uint8)
    coded = cauchy(data, count - data)
    for row, index in enumerate(used):
        if index < data:
            generator[row, index] = 1
        else:
            generator[row] = coded[index - data]
    rows = np.stack([chunks[i] for i in used])
    solve = _invert(generator)[missing]
    out[missing] = combine(np.ascontiguousarray(solve), rows, PRODUCT)
    return out
