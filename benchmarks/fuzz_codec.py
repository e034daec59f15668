"""Fuzz the decoder and the reassembler with random and mutated packets.

Run: .venv/bin/python benchmarks/fuzz_codec.py [--inputs 100000] [--seed 0]
Every input goes to ``wire.decode`` and into a ``Reassembler`` (with valid fragments
mixed in, ``finish`` every batch). Anything but a decoded packet or a PacketError is
a crash; an input that takes longer than a second is a hang. Mutations: bit flips,
byte overwrites, truncation, extension, splices, random bytes, header fields set to
edge values, a 32-bit word of 0x00000000 turned into 0xFFFFFFFF or back (Fletcher-64,
version 3's check, could not tell them apart), float values set out of bounds, and the
same with the check value re-signed (XXH3-64 of a full record, CRC-16 of a compact
fragment) so that the checks behind it are reached. The word swaps that are not
re-signed must all fail the check value: one whose header passes is counted as
"swaps accepted", a failure like a crash. Prints the counts; exits 1 on any crash,
hang or accepted swap.
"""

from __future__ import annotations

import argparse
import re
import resource
import signal
import struct
import sys
import time
import traceback
import warnings

import numpy as np

from cosim import wire
from cosim.core.errors import PacketError
from cosim.scene.world import pose_matrix
from cosim.wire import BoxPacket, QueryPacket, Reassembler, checks
from cosim.wire.format import HEADER_BYTES

HANG_S = 1.0
EDGE = (0, 1, 2, 0x7F, 0x80, 0xFF, 0xFFFF, 0xFFFFFFFF)


class Hang(Exception):
    pass


def corpus(rng: np.random.Generator) -> tuple[list[bytes], list[bytes]]:
    """Valid (records, chunks) of every type, precision and layout; one id per message."""
    records: list[bytes] = []
    chunks: list[bytes] = []
    ids = iter(range(10**6))
    for k, width in ((0, 256), (1, 256), (5, 256), (50, 256), (7, 3)):
        msg = QueryPacket(int(rng.integers(0, 9)), int(rng.integers(0, 1000)), 4.2,
                          pose_matrix(10.0, -3.0, 1.9, 0.3),
                          rng.standard_normal((k, width)).astype(np.float32),
                          np.c_[rng.standard_normal((k, 3)), rng.uniform(1, 5, (k, 3)),
                                rng.uniform(-3, 3, k)].astype(np.float32),
                          rng.random(k).astype(np.float32))
        for precision in ("fp32", "fp16", "int8"):
            records.append(wire.encode(msg, precision, message_id=next(ids)))
            mtu = 1398 if width > 100 else 300
            records += wire.fragment(msg, precision, layout="per_fragment",
                                      message_id=next(ids), mtu_bytes=mtu)
            chunks += wire.fragment(msg, precision, layout="whole_message",
                                     message_id=next(ids), mtu_bytes=int(rng.choice([400, 1398])))
    boxes = np.abs(rng.standard_normal((12, 7))).astype(np.float32)
    box_msg = BoxPacket(1, 2, 0.5, np.eye(4), boxes, rng.random(12).astype(np.float32))
    records.append(wire.encode(box_msg, message_id=next(ids)))
    records += wire.fragment(box_msg, mtu_bytes=300, message_id=next(ids))
    chunks += wire.fragment(box_msg, layout="whole_message", mtu_bytes=200,
                             message_id=next(ids))
    return records, chunks


def is_fragment(data: bytes | bytearray) -> bool:
    return bool(data) and data[0] >> 4 == wire.FRAGMENT_TAG >> 4


def resign(data: bytearray) -> bytes:
    if is_fragment(data) and len(data) >= 2:
        struct.pack_into("<H", data, len(data) - 2, checks.crc16(bytes(data[:-2])))
    elif len(data) >= 8:
        struct.pack_into("<Q", data, len(data) - 8, checks.check_value(bytes(data[:-8])))
    return bytes(data)


def word_swap(rng: np.random.Generator, base: bytearray) -> bytes | None:
    """``base`` with one 32-bit word of 0x00000000 turned into 0xFFFFFFFF or back (any
    byte offset: fragment fields are not word-aligned); None when it has no such word."""
    spots = [i for i in range(len(base) - 3) if base[i:i + 4] in (b"\0" * 4, b"\xff" * 4)]
    if not spots:
        return None
    at = spots[int(rng.integers(len(spots)))]
    base[at:at + 4] = bytes(0xFF - b for b in base[at:at + 4])
    return bytes(base)


# (offset, format) of the header fields of a full record / chunk and of a compact fragment
FULL_FIELDS = [(1, "<B"), (2, "<B"), (3, "<B"), (4, "<I"), (6, "<H"), (8, "<H"), (16, "<H"),
               (18, "<H"), (20, "<H"), (22, "<H")]
FRAGMENT_FIELDS = [(0, "<B"), (1, "<H"), (3, "<B"), (4, "<H"), (6, "<I"), (10, "<I"),
                   (10, "<H"), (12, "<B"), (13, "<B"), (23, "<h"), (25, "<h")]


def mutate(rng: np.random.Generator, records: list[bytes], chunks: list[bytes]
           ) -> tuple[bytes, bool]:
    """(a mutated packet, whether it is a word swap of a record that was not re-signed,
    which its check value must catch)."""
    seeds = records if rng.random() < 0.75 else chunks
    base = bytearray(seeds[int(rng.integers(len(seeds)))])
    op = int(rng.integers(11))
    if op == 9 and seeds is records:              # 0x00000000 <-> 0xFFFFFFFF, not re-signed
        swapped = word_swap(rng, base)
        if swapped is not None:
            return swapped, True
    start = wire.FRAGMENT_HEADER_BYTES if is_fragment(base) else HEADER_BYTES
    if op == 10 and len(base) >= start + 12:      # a float beyond the bounds, re-signed
        offset = start + 4 * int(rng.integers(0, (len(base) - start - 8) // 4))
        struct.pack_into("<f", base, offset, float(rng.choice([1e30, -1e30, 1e4, 300.0,
                                                                -50.0, 1e6])))
        return resign(base), False
    return _mutate(rng, seeds, base, op), False


def _mutate(rng: np.random.Generator, seeds: list[bytes], base: bytearray, op: int) -> bytes:
    if op == 0:                                   # random bytes
        return rng.bytes(int(rng.integers(0, 2000)))
    if op == 1 and base:                          # bit flips
        for _ in range(int(rng.integers(1, 8))):
            i = int(rng.integers(len(base)))
            base[i] ^= 1 << int(rng.integers(8))
        return bytes(base)
    if op == 2:                                   # truncation
        return bytes(base[:int(rng.integers(0, len(base) + 1))])
    if op == 3:                                   # extension
        return bytes(base) + rng.bytes(int(rng.integers(1, 64)))
    if op == 4:                                   # splice two packets
        other = seeds[int(rng.integers(len(seeds)))]
        cut = int(rng.integers(0, min(len(base), len(other)) + 1))
        return bytes(base[:cut]) + other[cut:]
    if op in (5, 6) and len(base) >= 32:          # header field at an edge value
        fields = FRAGMENT_FIELDS if is_fragment(base) else FULL_FIELDS
        offset, fmt = fields[int(rng.integers(len(fields)))]
        width = struct.calcsize(fmt)
        lo = -(256 ** width) // 2 if fmt.endswith("h") else 0
        value = int(rng.choice([v for v in EDGE if lo <= v < lo + 256 ** width]))
        struct.pack_into(fmt, base, offset, value)
        return resign(base) if op == 6 else bytes(base)
    start = wire.FRAGMENT_HEADER_BYTES if is_fragment(base) else 24
    if op == 7 and len(base) >= start + 12:       # float field -> NaN / inf / huge, re-signed
        offset = start + 4 * int(rng.integers(0, (len(base) - start - 8) // 4))
        struct.pack_into("<f", base, offset, float(rng.choice([np.nan, np.inf, -np.inf,
                                                                3e38, -1.0, 2.0])))
        return resign(base)
    if base:                                      # random byte overwrite, re-signed or not
        for _ in range(int(rng.integers(1, 4))):
            base[int(rng.integers(len(base)))] = int(rng.integers(256))
        return resign(base) if rng.random() < 0.5 else bytes(base)
    return bytes(base)


def on_alarm(signum, frame):
    raise Hang()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--inputs", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    warnings.simplefilter("error")              # a numpy warning is a crash too, as in the tests
    rng = np.random.default_rng(args.seed)
    records, chunks = corpus(rng)
    seeds = records + chunks
    signal.signal(signal.SIGALRM, on_alarm)
    counts = {"decoded": 0, "rejected": 0, "crashes": 0, "hangs": 0, "word swaps": 0,
              "swaps accepted": 0, "reassembler accepted": 0, "reassembler rejected": 0,
              "messages finished": 0}
    slowest = 0.0
    reasons: dict[str, int] = {}
    start = time.perf_counter()
    mtu = max(map(len, seeds))        # every valid seed fits: the checks behind are reached
    reassembler = Reassembler(max_messages=64, mtu_bytes=mtu)
    for i in range(args.inputs):
        data, swap = mutate(rng, records, chunks)
        counts["word swaps"] += swap
        t0 = time.perf_counter()
        signal.setitimer(signal.ITIMER_REAL, HANG_S)
        try:
            try:
                wire.decode(data)
                counts["decoded"] += 1
            except PacketError as exc:
                counts["rejected"] += 1
                reason = re.sub(r"[-+]?\d[\w.]*", "#", str(exc))[:60]
                reasons[reason] = reasons.get(reason, 0) + 1
            if swap:                      # the header's check alone must catch it
                try:
                    wire.read_header(data)
                    counts["swaps accepted"] += 1
                except PacketError:
                    pass
            for piece in (data, seeds[int(rng.integers(len(seeds)))]):
                try:
                    reassembler.add(piece, sender=int(rng.integers(3)))
                    counts["reassembler accepted"] += 1
                except PacketError:
                    counts["reassembler rejected"] += 1
            if i % 200 == 199:
                counts["messages finished"] += len(reassembler.finish())
        except Hang:
            counts["hangs"] += 1
        except Exception:                         # a crash: anything but PacketError
            counts["crashes"] += 1
            if counts["crashes"] <= 3:
                traceback.print_exc()
                print(f"input {i}: {data[:64].hex()}", file=sys.stderr)
            reassembler = Reassembler(max_messages=64, mtu_bytes=mtu)
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
        slowest = max(slowest, time.perf_counter() - t0)
    counts["messages finished"] += len(reassembler.finish())
    elapsed = time.perf_counter() - start
    print(f"fuzzed {args.inputs:,} inputs (seed {args.seed}, {len(seeds)} valid seeds) "
          f"in {elapsed:.1f} s")
    for name, value in counts.items():
        print(f"  {name:>22}: {value:,}")
    print(f"  {'slowest input':>22}: {slowest * 1e3:.2f} ms")
    print("  decoder rejections by reason (top 15):")
    for reason, n in sorted(reasons.items(), key=lambda kv: -kv[1])[:15]:
        print(f"    {n:>7,}  {reason}")
    print(f"  {'peak RSS':>22}: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    return 1 if counts["crashes"] or counts["hangs"] or counts["swaps accepted"] else 0


if __name__ == "__main__":
    sys.exit(main())
