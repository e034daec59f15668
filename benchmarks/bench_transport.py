"""Cost of one frame through Zenoh in one process: send (fragments + marker) + collect.

    .venv/bin/python benchmarks/bench_transport.py [--frames 300] [--fragments 40] [--size 1398]

Each row opens a fresh Bus (hub + agent session, loopback only), warms up, then times
``send`` for every sender followed by ``collect`` of that frame, per frame.
"""

from __future__ import annotations

import argparse
import socket
import time

import numpy as np

from cosim.link.transport import Bus


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def measure(mode: str, listen: tuple[str, ...], senders: int, frames: int, fragments: int,
            size: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    payload = [rng.integers(0, 256, size, dtype=np.uint8).tobytes() for _ in range(fragments)]
    expected = set(range(senders))
    times = []
    with Bus(mode=mode, listen=listen, sender_timeout_s=10.0) as bus:
        pubs = [bus.publisher(agent) for agent in range(senders)]
        warmup = 20
        for frame in range(warmup + frames):
            start = time.perf_counter()
            for pub in pubs:
                pub.send(frame, payload)
            got = bus.receiver.collect(frame, expected)
            elapsed = time.perf_counter() - start
            if got.missing or got.total_bytes != senders * fragments * size:
                raise RuntimeError(f"frame {frame}: incomplete delivery")
            if frame >= warmup:
                times.append(elapsed)
    return np.asarray(times) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--fragments", type=int, default=40)
    parser.add_argument("--size", type=int, default=1398)
    args = parser.parse_args()
    rows = [
        ("client/router", "unix socket", (), 1),
        ("client/router", "unix socket", (), 4),
        ("client/router", "tcp 127.0.0.1", None, 1),
        ("peer", "unix socket", (), 1),
    ]
    print(f"{args.fragments} fragments x {args.size} B per sender per frame, "
          f"{args.frames} frames timed")
    print(f"{'mode':<14} {'link':<14} {'senders':>7} {'p50 ms':>8} {'mean ms':>8} "
          f"{'p95 ms':>8} {'us/frag':>8} {'MB/s':>7}")
    for mode_name, link, listen, senders in rows:
        mode = "client" if mode_name.startswith("client") else "peer"
        if listen is None:
            listen = (f"tcp/127.0.0.1:{_free_port()}",)
        ms = measure(mode, listen, senders, args.frames, args.fragments, args.size)
        per_frag_us = np.mean(ms) * 1e3 / (senders * args.fragments)
        mbps = senders * args.fragments * args.size / (np.mean(ms) * 1e-3) / 1e6
        print(f"{mode_name:<14} {link:<14} {senders:>7} {np.median(ms):>8.3f} "
              f"{np.mean(ms):>8.3f} {np.percentile(ms, 95):>8.3f} {per_frag_us:>8.1f} "
              f"{mbps:>7.1f}")


if __name__ == "__main__":
    main()
