"""Cost of one frame through Zenoh in one process: send (fragments + marker) + collect.

    .venv/bin/python benchmarks/bench_transport.py [--frames 300] [--fragments 40] [--size 1398]
    .venv/bin/python benchmarks/bench_transport.py --waits [--repeats 5]

Each row opens a fresh Bus (hub + agent session, loopback only), warms up, then times
``send`` for every sender followed by ``collect`` of that frame, per frame.

``--waits`` times how long each of the transport's waits lasts against what it was
told to wait (the figures tests/cosim/link/test_transport.py only orders): a frame
closed by markers or by a goodbye under a long timeout, a silent sender's timeout and
the grace after it, a client's connect timeout, a peer's wait for a receiver.
"""

from __future__ import annotations

import argparse
import logging
import socket
import time
from collections.abc import Callable

import numpy as np

from cosim.core.errors import TransportError
from cosim.link.transport import AgentLink, Bus, Keys, LinkSpec, unique_socket_endpoint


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


LONG_S = 30.0    # a timeout the waits that end on what was sent never reach


def _closed_by_markers() -> float:
    with Bus(sender_timeout_s=LONG_S) as bus:
        a, b = bus.publisher(1), bus.publisher(2)
        a.send(0, [])
        b.send(0, [b"a", b"b"])
        start = time.monotonic()
        bus.receiver.collect(0, {1, 2})
        return time.monotonic() - start


def _closed_by_goodbye() -> float:
    with Bus(sender_timeout_s=LONG_S) as bus:
        leaving, staying = bus.publisher(1), bus.publisher(2)
        bus.receiver.wait_alive({1, 2}, 5.0)
        leaving.send(0, [b"x"])
        staying.send(0, [b"x"])
        leaving.close()
        staying.send(1, [b"y"])
        bus.receiver.collect(0, {1, 2})
        start = time.monotonic()
        bus.receiver.collect(1, {1, 2})
        return time.monotonic() - start


def _timeout_then_grace(timeout_s: float, grace_s: float) -> tuple[float, float]:
    with Bus(sender_timeout_s=LONG_S, gone_grace_s=grace_s) as bus:
        bus.publisher(1)                      # alive, never sends
        fast = bus.publisher(2)
        fast.send(0, [b"f"])
        start = time.monotonic()
        bus.receiver.collect(0, {1, 2}, timeout_s=timeout_s)
        timed_out = time.monotonic() - start
        fast.send(1, [b"f"])
        start = time.monotonic()
        bus.receiver.collect(1, {1, 2})
        return timed_out, time.monotonic() - start


def _failing(open_: Callable[[], object]) -> float:
    start = time.monotonic()
    try:
        open_()
    except TransportError:
        return time.monotonic() - start
    raise RuntimeError("expected a TransportError")


def _connect_refused(timeout_s: float) -> float:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as held:   # bound, not listening
        held.bind(("127.0.0.1", 0))
        port = held.getsockname()[1]
        return _failing(lambda: Bus(connect=[f"tcp/127.0.0.1:{port}"], connect_timeout_s=timeout_s))


def _no_receiver(timeout_s: float) -> float:
    spec = LinkSpec((unique_socket_endpoint("nobody"),), "peer", Keys("cosim", "bench"),
                    connect_timeout_s=timeout_s, receiver_timeout_s=timeout_s)
    with AgentLink(spec) as link:
        sender = link.publisher(1)
        return _failing(lambda: sender.send(0, [b"x"]))


def waits(repeats: int) -> None:
    timeout_s, grace_s, connect_s = 0.2, 0.05, 0.3
    logging.getLogger("cosim.link.transport").setLevel(logging.ERROR)   # timeouts are the point
    rows = {"closed by markers": ([], LONG_S), "closed by goodbye": ([], LONG_S),
            "silent sender timeout": ([], timeout_s), "grace after a timeout": ([], grace_s),
            "client connect refused": ([], connect_s), "peer, no receiver": ([], connect_s)}
    for _ in range(repeats):
        rows["closed by markers"][0].append(_closed_by_markers())
        rows["closed by goodbye"][0].append(_closed_by_goodbye())
        timed_out, grace = _timeout_then_grace(timeout_s, grace_s)
        rows["silent sender timeout"][0].append(timed_out)
        rows["grace after a timeout"][0].append(grace)
        rows["client connect refused"][0].append(_connect_refused(connect_s))
        rows["peer, no receiver"][0].append(_no_receiver(connect_s))
    print(f"{repeats} repeats")
    print(f"{'wait':<24} {'told ms':>8} {'median ms':>10} {'max ms':>8}")
    for name, (seconds, told) in rows.items():
        ms = np.asarray(seconds) * 1e3
        print(f"{name:<24} {told * 1e3:>8g} {np.median(ms):>10.2f} {np.max(ms):>8.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--fragments", type=int, default=40)
    parser.add_argument("--size", type=int, default=1398)
    parser.add_argument("--waits", action="store_true", help="time the waits instead")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    if args.waits:
        waits(args.repeats)
        return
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
            listen = ("tcp/127.0.0.1:0",)   # the hub binds a free port and reports it
        ms = measure(mode, listen, senders, args.frames, args.fragments, args.size)
        per_frag_us = np.mean(ms) * 1e3 / (senders * args.fragments)
        mbps = senders * args.fragments * args.size / (np.mean(ms) * 1e-3) / 1e6
        print(f"{mode_name:<14} {link:<14} {senders:>7} {np.median(ms):>8.3f} "
              f"{np.mean(ms):>8.3f} {np.percentile(ms, 95):>8.3f} {per_frag_us:>8.1f} "
              f"{mbps:>7.1f}")


if __name__ == "__main__":
    main()
