"""Wire format and channel: speed, and the exact bits a CoCMT message costs.

Run: .venv/bin/python benchmarks/bench_codec.py [--baseline OLD_CODEC.py]
Prints three tables:
1. bits per message for 50 queries (D = 256) at each precision and layout, with the
   fragment count and the overhead over the payload (50 x 1,056 B = 422,400 bit at
   fp32: the paper's 416,000 and each query's box size and yaw; targets: <= 1 %
   whole-message, <= 3 % per-fragment), then what fit_k picks
   for a few budgets;
2. codec throughput (best of several runs of many calls) for the 52 KB message
   (goal: encode + decode >= 1 GB/s, fp32, unfragmented), beside the check values
   alone: zlib.crc32 (version 1's check, computed on encode and on decode) and
   Fletcher-64 (version 2's), timed in the same run since the machine is shared;
3. channel decisions (fragment fates) per second for ego + 4 CAVs x 50 fragments.

``--baseline`` times another codec module (e.g. an earlier version, written out with
``git show REV:cosim/wire/codec.py > /tmp/codec_old.py``) on the same message, interleaved
with this one, and prints the ratio: on a shared machine only same-run ratios compare.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from cosim.wire import checks

from cosim import wire
from cosim.link.channel import (Bernoulli, Channel, GilbertElliott, Medium, NoLoss, Offer, Physical,
                           Scene)
from cosim.wire import QueryPacket
from cosim.scene.world import pose_matrix

K, WIDTH = 50, 256


def message(k: int = K) -> QueryPacket:
    rng = np.random.default_rng(0)
    return QueryPacket(3, 7, 12.3, pose_matrix(105.0, -42.5, 1.9, 0.7),
                       rng.standard_normal((k, WIDTH)).astype(np.float32),
                       np.c_[rng.standard_normal((k, 3)) * 30, rng.uniform(1, 12, (k, 3)),
                             rng.uniform(-3, 3, k)].astype(np.float32),
                       np.sort(rng.random(k).astype(np.float32))[::-1].copy())


def best_s(fn: Callable[[], object], calls: int, rounds: int = 7) -> float:
    """Best mean seconds per call over ``rounds`` rounds (the machine is shared)."""
    fn()
    best = float("inf")
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - start) / calls)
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


def baseline_table(path: Path) -> None:
    """Encode + decode of this codec and of the one at ``path``, alternating rounds."""
    spec = importlib.util.spec_from_file_location("codec_baseline", path)
    old = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = old              # its dataclasses look their module up
    spec.loader.exec_module(old)
    msg = message()
    new_blob, old_blob = wire.encode(msg), old.encode(msg)
    times = {"this": [], "baseline": []}
    for _ in range(5):
        times["this"].append(best_s(lambda: wire.decode(wire.encode(msg)), 200, 5))
        times["baseline"].append(best_s(lambda: old.decode(old.encode(msg)), 200, 5))
    this, base = min(times["this"]), min(times["baseline"])
    print(f"\nencode + decode fp32, this codec vs {path} (alternating rounds, best)")
    print(f"  this:     {this * 1e6:7.1f} us  {len(new_blob) / this / 1e6:6.0f} MB/s")
    print(f"  baseline: {base * 1e6:7.1f} us  {len(old_blob) / base / 1e6:6.0f} MB/s")
    print(f"  speed-up: {base / this:.2f}x")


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
    fletcher = best_s(lambda: checks.fletcher64(blob), 200, 25)
    rows += [("check: zlib.crc32 (version 1)", crc, mb),
             ("check: Fletcher-64 (version 2)", fletcher, mb)]
    for name, seconds, size in rows:
        print(f"{name:>40} {seconds * 1e6:>9.1f} {size / seconds:>8.0f}")
    both = rows[2][1]
    print(f"  encode + decode fp32: {mb / both:,.0f} MB/s (goal >= 1,000); the same machine "
          f"checksums at {mb / crc:,.0f} MB/s with crc32, so version 1's two crc32 passes alone "
          f"capped it at {mb / crc / 2:,.0f} MB/s; Fletcher-64 is {crc / fletcher:.1f}x crc32")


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
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, help="another codec module to time against")
    args = parser.parse_args()
    sizes_table()
    speed_table()
    if args.baseline:
        baseline_table(args.baseline)
    channel_table()
