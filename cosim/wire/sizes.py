"""Exact sizes of messages on the wire, and the largest message within a budget.

Pure arithmetic over the layout of :mod:`cosim.wire.format`; no numba, so sizing a
message or checking a scenario's MTU costs no kernel compilation.
"""

from __future__ import annotations

import math

from typing import TYPE_CHECKING

import numpy as np

from cosim.core.errors import ConfigError
from cosim.wire.format import (BOX_DIM, CHUNK_HEADER_BYTES, CODED_HEADER_BYTES, FEATURE_DTYPE,
                               FRAGMENT_OVERHEAD_BYTES, MAX_CODED_CHUNKS, MAX_FRAGMENT_ITEMS,
                               MAX_FRAGMENTED_K, MAX_PARITY,
                               PRECISIONS, RECORD_OVERHEAD_BYTES, DEFAULT_MTU_BYTES, Kind,
                               Layout, Precision, box_dim)

if TYPE_CHECKING:
    from cosim.core.config import CodecConfig


def item_bytes(kind: Kind = "query", precision: Precision = "fp32", width: int = 256) -> int:
    """Bytes one query (or box) adds to a record body."""
    if kind == "box":
        return 4 * (BOX_DIM + 1)
    if precision not in FEATURE_DTYPE:
        raise ValueError(f"unknown precision {precision!r} (accepted: {', '.join(PRECISIONS)})")
    if kind not in ("query", "query_centre"):
        raise ValueError(f"unknown kind {kind!r} (accepted: query, query_centre, box)")
    scale = 4 if precision == "int8" else 0
    return scale + 4 * (box_dim(kind) + 1) + width * FEATURE_DTYPE[precision].itemsize


def items_per_fragment(kind: Kind = "query", precision: Precision = "fp32", width: int = 256,
                       mtu_bytes: int = DEFAULT_MTU_BYTES) -> int:
    """Whole items that fit one compact fragment (at most 255); 0 when not even one does."""
    fit = (mtu_bytes - FRAGMENT_OVERHEAD_BYTES) // item_bytes(kind, precision, width)
    return max(0, min(MAX_FRAGMENT_ITEMS, fit))


def coded_chunks(record_bytes: int, parity: float,
                 mtu_bytes: int = DEFAULT_MTU_BYTES) -> tuple[int, int, int]:
    """(data, parity chunks, L) of an erasure-coded whole message of ``record_bytes``:
    the record in ``data`` chunks of L bytes (the last shorter), and ceil(parity x data)
    parity chunks of L bytes each."""
    room = mtu_bytes - CODED_HEADER_BYTES
    if room <= 0:
        raise ValueError(f"an MTU of {mtu_bytes} B cannot carry a chunk")
    data = -(-record_bytes // room)
    extra = math.ceil(parity * data - 1e-9)
    if data + extra > MAX_CODED_CHUNKS:
        raise ValueError(f"{data} data and {extra} parity chunks exceed the {MAX_CODED_CHUNKS} a "
                         f"coded message may have")
    return data, extra, -(-record_bytes // data)


def _check_parity(parity: float, layout: Layout) -> None:
    if not (0.0 <= parity <= MAX_PARITY):
        raise ValueError(f"parity must lie in [0, {MAX_PARITY:g}], got {parity!r}")
    if parity and layout != "whole_message":
        raise ValueError(f"parity codes whole messages only, not the {layout} layout")


def fragment_count(k: int, *, kind: Kind = "query", precision: Precision = "fp32",
                   width: int = 256, layout: Layout = "per_fragment",
                   mtu_bytes: int = DEFAULT_MTU_BYTES, parity: float = 0.0) -> int:
    """Packets a message of k items becomes (1 for the unfragmented ``message`` layout);
    ``parity``: parity chunks per data chunk of an erasure-coded whole message."""
    _check_parity(parity, layout)
    if layout == "message":
        return 1
    if layout == "per_fragment":
        per = items_per_fragment(kind, precision, width, mtu_bytes)
        if per == 0:
            raise ValueError(f"an MTU of {mtu_bytes} B cannot carry one {precision} {kind}")
        return max(1, -(-k // per))
    if layout == "whole_message":
        record = RECORD_OVERHEAD_BYTES + k * item_bytes(kind, precision, width)
        if parity:
            data, extra, _ = coded_chunks(record, parity, mtu_bytes)
            return data + extra
        room = mtu_bytes - CHUNK_HEADER_BYTES
        if room <= 0:
            raise ValueError(f"an MTU of {mtu_bytes} B cannot carry a chunk")
        return -(-record // room)
    raise ValueError(f"unknown layout {layout!r}")


def encoded_bits(k: int, *, kind: Kind = "query", precision: Precision = "fp32",
                 width: int = 256, layout: Layout = "per_fragment",
                 mtu_bytes: int = DEFAULT_MTU_BYTES, parity: float = 0.0) -> int:
    """Exact bits on the wire for a message of k items: every header, chunk and check
    (and parity chunk)."""
    body = k * item_bytes(kind, precision, width)
    count = fragment_count(k, kind=kind, precision=precision, width=width, layout=layout,
                           mtu_bytes=mtu_bytes, parity=parity)
    if layout == "per_fragment":
        return 8 * (count * FRAGMENT_OVERHEAD_BYTES + body)
    if layout == "whole_message" and parity:
        record = RECORD_OVERHEAD_BYTES + body
        _, extra, length = coded_chunks(record, parity, mtu_bytes)
        return 8 * (record + count * CODED_HEADER_BYTES + extra * length)
    if layout == "whole_message":
        return 8 * (RECORD_OVERHEAD_BYTES + body + count * CHUNK_HEADER_BYTES)
    return 8 * (RECORD_OVERHEAD_BYTES + body)


def _bits_or_inf(k: int, **shape) -> float:
    """:func:`encoded_bits`, or infinity where the MTU cannot carry the message or a coded
    one would need more chunks than the code allows: a size no budget admits."""
    try:
        return encoded_bits(k, **shape)
    except ValueError:
        return math.inf


def fit_k(budget_bits: float, k_max: int, *, precisions: tuple[Precision, ...] = ("fp32",),
          kind: Kind = "query", width: int = 256, layout: Layout = "per_fragment",
          mtu_bytes: int = DEFAULT_MTU_BYTES, parity: float = 0.0) -> tuple[int, Precision, int]:
    """The largest k <= k_max (and a precision) whose encoded size fits ``budget_bits``.

    ``precisions`` is in order of preference: the first that carries all k_max items
    wins, so spare bandwidth buys fidelity; otherwise the one carrying the most items
    (the earlier on a tie), since a missing query costs more AP than a coarse one.
    Returns (k, precision, bits). When not even an empty message fits, returns
    (0, precisions[0], 0): send nothing. In the ``per_fragment`` layout k is at most
    4,095, what a compact fragment can number; with parity, k is at most what 255
    coded chunks carry.
    """
    if not precisions:
        raise ValueError("precisions must name at least one precision")
    _check_parity(parity, layout)
    if layout == "per_fragment":
        k_max = min(k_max, MAX_FRAGMENTED_K)
    best: tuple[int, Precision, int] | None = None
    for precision in precisions:
        def bits(k: int) -> float:
            return _bits_or_inf(k, kind=kind, precision=precision, width=width,
                                layout=layout, mtu_bytes=mtu_bytes, parity=parity)
        if bits(0) > budget_bits:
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


def fit_mixed(budget_bits: float, k_max: int, cover_rank, *,
              precisions: tuple[Precision, ...] = ("fp32",), kind: Kind = "query",
              width: int = 256, layout: Layout = "per_fragment",
              mtu_bytes: int = DEFAULT_MTU_BYTES,
              parity: float = 0.0) -> tuple[int, Precision, int, int]:
    """The mixed message within ``budget_bits``: the top k queries and, as a box message
    beside them, the detections those k queries leave to boxes.

    ``cover_rank`` (n,) holds, for each of the sender's detections, the rank of the
    first query that covers it (k_max or more where none does, or where every
    detection travels as a box): a message of k queries sends as boxes the detections
    with ``cover_rank >= k``. Each precision gets the largest k whose queries and boxes
    together fit; the precision is chosen as :func:`fit_k` chooses. When no k leaves room for every box, the message is boxes alone, the
    best-scored that fit. Returns (k, precision, boxes, bits).
    """
    rank = np.sort(np.asarray(cover_rank, dtype=np.int64))
    _check_parity(parity, layout)
    if layout == "per_fragment":
        k_max = min(k_max, MAX_FRAGMENTED_K)

    def box_bits(n: int) -> float:
        return _bits_or_inf(n, kind="box", layout=layout, mtu_bytes=mtu_bytes,
                            parity=parity) if n else 0

    best: tuple[int, Precision, int, int] | None = None
    for precision in precisions:
        def query_bits(k: int) -> float:
            return _bits_or_inf(k, kind=kind, precision=precision, width=width,
                                layout=layout, mtu_bytes=mtu_bytes, parity=parity)
        if math.isinf(query_bits(0)):         # the MTU cannot carry this precision at all
            continue
        found = None
        for k in range(k_max, -1, -1):        # the largest k first; <= 64 steps in practice
            bits = query_bits(k) if k else 0
            boxes = int(len(rank) - np.searchsorted(rank, k, side="left"))
            total = bits + box_bits(boxes)
            if total <= budget_bits and (k or boxes):
                found = (k, precision, boxes, int(total))
                break
        if found is None:
            continue
        if found[0] == k_max:
            return found
        if best is None or found[0] > best[0]:
            best = found
    if best is not None:
        return best
    # not every box fits: as many of the best-scored detections as do, boxes alone
    n, _, bits = fit_k(budget_bits, len(rank), kind="box", layout=layout, mtu_bytes=mtu_bytes,
                       parity=parity)
    return 0, precisions[0], n, bits


def check_codec(codec: CodecConfig, *, width: int = 256, path: str = "channel.codec") -> None:
    """Raise ConfigError (naming ``path``.mtu_bytes) when the per-fragment layout's MTU
    cannot carry one ``width``-wide query at some allowed precision.

    The scenario loader cannot ask this itself (the configuration layer knows no byte
    layout); ``cosim validate`` calls it with the default width, and the methods of a
    run with their model's.
    """
    if codec.layout != "per_fragment":
        return
    for precision in codec.precisions:
        if items_per_fragment(codec.query_kind, precision, width, codec.mtu_bytes) == 0:
            raise ConfigError(f"{codec.mtu_bytes} B cannot carry one {width}-wide {precision} "
                              f"query", path=f"{path}.mtu_bytes")
