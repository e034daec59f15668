"""Wire format and channel: speed, and the exact bits a CoCMT message costs.

Run: .venv/bin/python benchmarks/bench_codec.py
Prints three tables:
1. bits per message for 50 queries (D = 256) at each precision and layout, with the
   fragment count and the overhead over the payload (50 x 1,056 B = 422,400 bit at
   fp32: the paper's 416,000 and each query's box size and yaw; targets: <= 1 %
   whole-message, <= 3 % per-fragment), then what fit_k picks
   for a few budgets;
2. codec throughput (best of several runs of many calls) for the 52 KB message
   (goal: encode + decode >= 1 GB/s, fp32, unfragmented), beside the check values
   alone: zlib.crc32 (version 1's check, computed on encode and on decode), hardware
   CRC-32C where the ``crc32c`` package is installed, and XXH3-64 (version 4's),
   timed in the same run since the machine is shared;
3. channel decisions (fragment fates) per second for ego + 4 CAVs x 50 fragments.

To compare with an earlier version, run this script in a worktree of that commit
(``git worktree add /tmp/old REV``; ``PYTHONPATH=/tmp/old .venv/bin/python
/tmp/old/benchmarks/bench_codec.py``) right before or after this one: on a shared
machine only figures of one session compare.
"""

from __future__ import annotations

import argparse
import time
import zlib
from collections.abc import Callable

import numpy as np

from cosim import wire
from cosim.link.channel import (Bernoulli, Channel, GilbertElliott, Medium, NoLoss, Offer,
                                Physical, Scene)
from cosim.scene.world import pose_matrix
from cosim.wire import QueryPacket, checks

K, WIDTH = 50, 256


def message(k: int = K) -> QueryPacket:
    rng = np.random.default_rng(0)
    return QueryPacket(3, 7, 12.3, pose_matrix(105.0, -42.5, 1.9, 0.7),
                       rng.standard_normal((k, WIDTH)).astype(np.float32),
                       np.c_[rng.standard_normal((k, 3)) * 30, rng.uniform(1, 12, (k, 3)),
                             rng.uniform(-3, 3, k)].astype(np.float32),
                       np.sort(rng.random(k).astype(np.float32))[::-1].copy())


def best_s(fn: Callable[[], object], calls: int, rounds: int = 7,
           clock: Callable[[], float] = time.perf_counter) -> float:
    """Best mean seconds per call over ``rounds`` rounds (the machine is shared).
    ``clock=time.thread_time`` counts only the CPU time this thread got, which a
    machine loaded by other work inflates less than wall time."""
    fn()
    best = float("inf")
    for _ in range(rounds):
        start = clock()
        for _ in range(calls):
            fn()
        best = min(best, (clock() - start) / calls)
    return best


def sizes_table() -> None:
    payload = K * wire.item_bytes("query", "fp32", WIDTH) * 8
    print(f"bits per message, k = {K}, D = {WIDTH}, MTU {wire.DEFAULT_MTU_BYTES} B; "
          f"payload {payload:,} bit")
    print(f"{'precision':>9} {'layout':>14} {'fragments':>9} {'bits':>9} {'payload':>9} "
          f"{'overhead':>9} {'B/packet':>8} {'max B':>6}")
    for precision in ("fp32", "fp16", "int8"):
        body = K * wire.item_bytes("query", precision, WIDTH) * 8
        for layout in ("message", "whole_message", "per_fragment"):
            packets = wire.fragment(message(), precision, layout=layout)
            bits = 8 * sum(map(len, packets))
            assert bits == wire.encoded_bits(K, precision=precision, layout=layout)
            print(f"{precision:>9} {layout:>14} {len(packets):>9} {bits:>9,} {body:>9,} "
                  f"{100 * (bits - body) / body:>8.2f}% {(bits - body) / 8 / len(packets):>8.1f}"
                  f" {max(map(len, packets)):>6}")
    for budget in (0.1e6, 0.2e6, 0.416e6, 0.5e6, 1e6):
        for layout in ("per_fragment", "whole_message"):
            k, precision, bits = wire.fit_k(budget, 120, precisions=("fp32", "fp16", "int8"),
                                             layout=layout)
            k32 = wire.fit_k(budget, 120, layout=layout)[0]
            print(f"  budget {budget / 1e6:.3g} Mb {layout:>13}: fp32 only k = {k32:3d}; "
                  f"fp32/fp16/int8 -> k = {k:3d} at {precision} ({bits:,} bit)")


def speed_table() -> None:
    msg = message()
    blob = wire.encode(msg)
    mb = len(blob) / 1e6
    print(f"\ncodec speed, one {len(blob):,} B message (MB/s of encoded bytes, best round)")
    print(f"{'operation':>40} {'us/call':>9} {'MB/s':>8}")
    rows = []
    for precision in ("fp32", "fp16", "int8"):
        enc = best_s(lambda: wire.encode(msg, precision), 200, 25)   # short rounds: the
        data = wire.encode(msg, precision)                           # best dodges others'
        dec = best_s(lambda: wire.decode(data), 200, 25)             # load
        size = len(data) / 1e6
        rows += [(f"encode {precision}", enc, size), (f"decode {precision}", dec, size),
                 (f"encode + decode {precision}", enc + dec, size)]
    for layout in ("whole_message", "per_fragment"):
        packets = wire.fragment(msg, layout=layout)
        frag = best_s(lambda: wire.fragment(msg, layout=layout), 300)
        back = best_s(lambda: wire.reassemble(packets), 300)
        rows += [(f"fragment fp32 {layout}", frag, mb), (f"reassemble fp32 {layout}", back, mb),
                 (f"fragment + reassemble fp32 {layout}", frag + back, mb)]
    crc = best_s(lambda: zlib.crc32(blob), 200, 25)
    xxh3 = best_s(lambda: checks.check_value(blob), 200, 25)
    rows.append(("check: zlib.crc32 (version 1)", crc, mb))
    try:
        import crc32c           # optional: only to compare with hardware CRC-32C
        rows.append(("check: CRC-32C (crc32c package)",
                     best_s(lambda: crc32c.crc32c(blob), 200, 25), mb))
    except ImportError:
        pass
    rows.append(("check: XXH3-64 (version 4)", xxh3, mb))
    for name, seconds, size in rows:
        print(f"{name:>40} {seconds * 1e6:>9.1f} {size / seconds:>8.0f}")
    both = rows[2][1]
    cpu = (best_s(lambda: wire.encode(msg), 200, 25, time.thread_time)
           + best_s(lambda: wire.decode(blob), 200, 25, time.thread_time))
    print(f"  encode + decode fp32: {mb / both:,.0f} MB/s (goal >= 1,000), {mb / cpu:,.0f} MB/s "
          f"of this thread's CPU time; the same machine "
          f"checksums at {mb / crc:,.0f} MB/s with crc32, so version 1's two crc32 passes alone "
          f"capped it at {mb / crc / 2:,.0f} MB/s; XXH3-64 is {crc / xxh3:.1f}x crc32")


def channel_table() -> None:
    rng = np.random.default_rng(1)
    buildings = np.array([[x, y, 7.5, 40, 40, 15, 0.0] for x in (-40, 40) for y in (-40, 40)])
    vehicles = np.column_stack([rng.uniform(-70, 70, (40, 2)), np.full(40, 0.8),
                                np.full(40, 4.5), np.full(40, 1.8), np.full(40, 1.6),
                                rng.uniform(-np.pi, np.pi, 40)])
    scene = Scene(buildings, vehicles)
    bits = np.full(K, wire.encoded_bits(1, layout="per_fragment"))   # one fp32 query each
    offers = [Offer(i + 1, np.array([*rng.uniform(-60, 60, 2), 1.9]), bits, vehicle=i)
              for i in range(4)]
    print(f"\nchannel decisions, one frame: 4 senders x {K} fragments, {len(buildings)} "
          f"buildings, {len(vehicles)} vehicles")
    print(f"{'loss model':>16} {'us/frame':>9} {'fragments/s':>12}")
    for name, loss in (("none", NoLoss()), ("bernoulli", Bernoulli(0.1)),
                       ("gilbert_elliott", GilbertElliott.from_loss(0.1, 4)),
                       ("physical", Physical())):
        chan = Channel(seed=0, medium=Medium(), loss=loss)
        frame = iter(range(10**9))
        seconds = best_s(lambda: chan.transmit(frame=next(frame), capture_s=0.0, receiver=0,
                                               receiver_position_m=np.array([0, 0, 1.9]),
                                               offers=offers, scene=scene), 200)
        print(f"{name:>16} {seconds * 1e6:>9.0f} {4 * K / seconds:>12,.0f}")


if __name__ == "__main__":
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()
    sizes_table()
    speed_table()
    channel_table()
