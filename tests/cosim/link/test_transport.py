"""Real Zenoh sessions on unix sockets / 127.0.0.1 only; every test bounded in time.

No test bounds a wait by a wall-clock figure of its own (how long waits take is
benchmarks/bench_transport.py's): a wait that must end early runs under a timeout it
never reaches (LONG_S) and is checked to end before half of it, a wait that must last
is checked to last at least its timeout, and what ended a wait shows in the delivery
(closed, gone or timed out). Ports are bound by the code under test (port 0).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import runpy
import signal
import socket
import time
from collections.abc import Iterator

import numpy as np
import pytest

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cosim.core.config import Scenario, TransportConfig, build, load_scenario
from cosim.core.errors import ConfigError, TransportError
from cosim.link.transport import (AgentLink, Bus, Keys, LinkSpec, build_bus, make_config,
                                  transport_frame, unique_socket_endpoint)

def _fragments(rng: np.random.Generator, count: int, size: int = 1398) -> list[bytes]:
    return [rng.integers(0, 256, size, dtype=np.uint8).tobytes() for _ in range(count)]


# A sender timeout no test waits out: a wait under it that ends before LONG_S / 2 ended
# on what the test sent (markers, a goodbye, a grace), ~1000 times what that takes.
LONG_S = 30.0


def _ended_early(start: float) -> bool:
    return time.monotonic() - start < LONG_S / 2


@contextlib.contextmanager
def _refusing_port() -> Iterator[int]:
    """A loopback TCP port that refuses connections: bound (so no one else can listen
    there) but never listening, for as long as the block runs."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        yield s.getsockname()[1]


# ---------------------------------------------------------------- configs


def test_every_config_scouts_nothing_and_uses_only_given_endpoints():
    endpoint = unique_socket_endpoint("cfgtest")
    for mode in ("router", "peer", "client"):
        cfg = make_config(mode, connect=[endpoint])
        assert cfg.get_json("scouting/multicast/enabled") == "false"
        assert cfg.get_json("scouting/gossip/enabled") == "false"
        assert cfg.get_json("listen/endpoints") == "[]"
        assert endpoint in cfg.get_json("connect/endpoints")
    assert endpoint.startswith("unixsock-stream//tmp/")
    assert endpoint != unique_socket_endpoint("cfgtest")


def test_only_a_listener_on_port_0_opens_the_admin_space_and_only_to_read_it():
    assert make_config("router", listen=[unique_socket_endpoint("cfgtest")]).get_json(
        "adminspace/enabled") == "false"
    connecting = make_config("peer", connect=["tcp/127.0.0.1:0"])
    assert connecting.get_json("adminspace/enabled") == "false"
    cfg = make_config("router", listen=["tcp/127.0.0.1:7447", "tcp/127.0.0.1:0"])
    assert cfg.get_json("adminspace/enabled") == "true"
    assert cfg.get_json("adminspace/permissions/write") == "false"


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_a_hub_on_port_0_reports_the_ports_it_bound_in_the_order_asked():
    with Bus(listen=["tcp/127.0.0.1:0", "tcp/127.0.0.1:0"], sender_timeout_s=10.0) as bus:
        ports = [int(e.rsplit(":", 1)[1]) for e in bus.endpoints]
        assert len(set(ports)) == 2 and 0 not in ports
        for frame, endpoint in enumerate(bus.endpoints):    # each reaches the hub
            with AgentLink(LinkSpec((endpoint,), "client", bus.keys, 3.0, 10.0)) as link:
                link.publisher(9).send(frame, [endpoint.encode()])
            assert bus.receiver.collect(frame, {9}).fragments == {9: (endpoint.encode(),)}


def test_transport_section_parses_units_and_lists(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text("name: t\ntransport:\n  mode: peer\n  listen: [tcp/127.0.0.1:7447]\n"
                    "  sender_timeout: 250ms\n  connect_timeout: 2s\n  run_id: r-1\n")
    cfg = load_scenario(path).transport
    assert cfg == TransportConfig(mode="peer", listen=("tcp/127.0.0.1:7447",),
                                  sender_timeout_s=0.25, connect_timeout_s=2.0, run_id="r-1")
    assert Scenario(name="x").transport == TransportConfig()


@pytest.mark.parametrize("section, path, words", [
    ({"mode": "router"}, "transport.mode", "'client'"),
    ({"timeout": "1s"}, "transport.timeout", "unknown key"),
    ({"sender_timeout": 5}, "transport.sender_timeout", "no unit"),
    ({"sender_timeout": "0s"}, "transport.sender_timeout", "minimum"),
    ({"connect": ["udp//tmp/x"]}, "transport.connect[0]", "HOST:PORT"),
    ({"listen": ["tcp/127.0.0.1:0"]}, "transport.listen[0]", "port from 1"),
    ({"listen": ["127.0.0.1:7447"]}, "transport.listen[0]", "not a Zenoh endpoint"),
    ({"connect": ["unixsock-stream/tmp/x.sock"]}, "transport.connect[0]", "absolute"),
    ({"listen": ["tcp/127.0.0.1:1"], "connect": ["tcp/127.0.0.1:2"]}, "transport.connect",
     "not both"),
    ({"key_prefix": "cosim/*"}, "transport.key_prefix", "not a key prefix"),
    ({"key_prefix": "a//b"}, "transport.key_prefix", "not a key prefix"),
    ({"run_id": "a/b"}, "transport.run_id", "letters"),
])
def test_transport_section_rejects_bad_values(section, path, words):
    with pytest.raises(ConfigError) as info:
        build(TransportConfig, section, source="s.yaml", path="transport")
    assert info.value.path == path
    assert words in str(info.value)


# ---------------------------------------------------------------- one process


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_bytes_cross_intact_and_in_order_for_several_senders():
    rng = np.random.default_rng(7)
    with Bus(sender_timeout_s=10.0) as bus:
        senders = {agent: bus.publisher(agent) for agent in (3, 1, 8)}
        for frame in range(4):
            sent = {agent: _fragments(rng, int(rng.integers(0, 45)), int(rng.integers(1, 1500)))
                    for agent in senders}
            for agent in (8, 3, 1):          # publish order differs from key order
                senders[agent].send(frame, sent[agent])
            got = bus.receiver.collect(frame, set(senders))
            assert got.frame == frame
            assert got.fragments == {a: tuple(f) for a, f in sent.items()}
            assert got.missing == frozenset()
            assert got.bytes_received == {a: sum(map(len, f)) for a, f in sent.items()}


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_an_agent_reads_the_medium_reports_of_the_frames_it_asks_for():
    with Bus(sender_timeout_s=LONG_S) as bus, AgentLink(bus.spec) as link:
        reports = link.medium()                      # subscribed before the first send
        with link.publisher(1) as sender:
            sender.send(0, [b"x"])
            assert bus.receiver.collect(0, {1}).fragments == {1: (b"x",)}
            for frame in range(3):                   # the ego reports each frame it handled
                bus.medium().put(frame, f"report {frame}".encode())
            assert reports.wait(1, LONG_S) == b"report 1"     # report 0 is dropped unread
            assert reports.wait(2, LONG_S) == b"report 2"
            start = time.monotonic()
            with pytest.raises(TransportError, match="no medium report for frame 0"):
                reports.wait(0, 0.2)                 # dropped: it never comes again
            assert time.monotonic() - start >= 0.2


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_end_of_frame_closes_at_once_even_with_zero_fragments():
    with Bus(sender_timeout_s=LONG_S) as bus:
        quiet, busy = bus.publisher(1), bus.publisher(2)
        quiet.send(0, [])
        busy.send(0, [b"a", b"b"], note=b"2 items")
        start = time.monotonic()
        got = bus.receiver.collect(0, {1, 2})
        assert _ended_early(start)                  # closed by markers, not the timeout
        assert got.fragments == {1: (), 2: (b"a", b"b")}
        assert got.notes == {1: b"", 2: b"2 items"}   # the marker's note, unchanged
        assert got.missing == frozenset() and got.total_bytes == 2


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_frames_sent_ahead_wait_and_late_data_is_dropped():
    with Bus(sender_timeout_s=10.0) as bus:
        sender = bus.publisher(5)
        for frame in range(3):
            sender.send(frame, [bytes([frame]) * 10] * (frame + 1))
        for frame in range(3):
            got = bus.receiver.collect(frame, {5})
            assert got.fragments == {5: (bytes([frame]) * 10,) * (frame + 1)}
        sender.send(1, [b"late"])                    # a frame the ego already closed
        sender.send(3, [b"new"])
        assert bus.receiver.collect(3, {5}).fragments == {5: (b"new",)}
        assert bus.receiver.stale_samples == 2       # the late fragment and its marker
        with pytest.raises(ValueError):
            bus.receiver.collect(2, {5})


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_closed_sender_is_reported_gone_for_later_frames_without_waiting():
    with Bus(sender_timeout_s=LONG_S) as bus:
        leaving, staying = bus.publisher(1), bus.publisher(2)
        assert bus.receiver.wait_alive({1, 2}, 5.0) == {1, 2}
        leaving.send(0, [b"last words"])
        staying.send(0, [b"x"])
        leaving.close()
        staying.send(1, [b"y"])
        start = time.monotonic()
        first = bus.receiver.collect(0, {1, 2})
        second = bus.receiver.collect(1, {1, 2})
        assert _ended_early(start)                  # the goodbye counts at once
        assert first.fragments == {1: (b"last words",), 2: (b"x",)}   # sent before closing
        assert second.fragments == {2: (b"y",)}
        assert second.gone == {1} and second.timed_out == frozenset()
        with pytest.raises(TransportError):
            leaving.send(2, [b"z"])


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_silent_sender_times_out_once_then_rejoins_when_it_sends():
    with Bus(sender_timeout_s=LONG_S, gone_grace_s=0.05) as bus:
        slow, fast = bus.publisher(1), bus.publisher(2)
        fast.send(0, [b"f0"])
        start = time.monotonic()
        got = bus.receiver.collect(0, {1, 2}, timeout_s=1.0)
        assert time.monotonic() - start >= 1.0      # waited out the timeout
        assert got.timed_out == {1} and got.fragments == {2: (b"f0",)}
        fast.send(1, [b"f1"])
        start = time.monotonic()
        got = bus.receiver.collect(1, {1, 2})       # waited for a grace, not the timeout
        assert _ended_early(start) and got.timed_out == {1}
        slow.send(2, [b"s2"])
        fast.send(2, [b"f2"])
        got = bus.receiver.collect(2, {1, 2}, timeout_s=10.0)
        assert got.fragments == {1: (b"s2",), 2: (b"f2",)} and got.missing == frozenset()


@pytest.mark.zenoh
@pytest.mark.timeout(60)
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(messages=st.lists(st.lists(st.binary(min_size=0, max_size=3000), max_size=12),
                         min_size=1, max_size=4))
def test_property_each_sender_gets_back_exactly_what_it_sent(messages):
    with Bus(sender_timeout_s=10.0) as bus:
        senders = [bus.publisher(agent) for agent in range(len(messages))]
        for sender, fragments in zip(senders, messages):
            sender.send(0, fragments)
        got = bus.receiver.collect(0, range(len(messages)))
        assert got.fragments == {i: tuple(f) for i, f in enumerate(messages)}


def test_transport_frames_number_every_method_of_every_frame_in_loop_order():
    order = [transport_frame(f, m, 3) for f in range(4) for m in range(3)]
    assert order == list(range(12))          # increasing: the ego collects frames in order
    with pytest.raises(ValueError):
        transport_frame(0, 3, 3)


def test_a_joining_agent_waits_for_the_ego_as_long_as_the_ego_waits_for_it():
    spec = LinkSpec.joining(["tcp/127.0.0.1:7447"], "client", Keys("cosim", "r"),
                            sender_timeout_s=5.0, connect_timeout_s=3.0)
    assert spec == LinkSpec(("tcp/127.0.0.1:7447",), "client", Keys("cosim", "r"), 3.0, 5.0)
    assert LinkSpec.joining([], "peer", Keys("c", "r"), sender_timeout_s=1.0,
                            connect_timeout_s=30.0).receiver_timeout_s == 30.0


# ---------------------------------------------------------------- topologies


@pytest.mark.zenoh
@pytest.mark.timeout(60)
@pytest.mark.parametrize("mode", ["client", "peer"])
def test_hub_and_separate_agent_session_over_tcp_loopback(mode):
    with Bus(mode=mode, listen=["tcp/127.0.0.1:0"], sender_timeout_s=10.0) as bus:
        (endpoint,) = bus.endpoints                 # the port the hub bound
        assert endpoint.startswith("tcp/127.0.0.1:") and not endpoint.endswith(":0")
        assert bus.spec.endpoints == (endpoint,)
        with AgentLink(bus.spec) as link:
            sender = link.publisher(4)
            assert bus.receiver.wait_alive({4, 5}, 0.5) == {4}
            sender.send(0, [b"over", b"tcp"])
            assert bus.receiver.collect(0, {4}).fragments == {4: (b"over", b"tcp")}
        got = bus.receiver.collect(1, {4})          # the link closed: gone, not waited for
        assert got.gone == {4}


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_runs_sharing_an_existing_router_stay_apart():
    with Bus(run_id="hub") as hub:                  # stands in for an existing router
        with Bus(connect=hub.endpoints, run_id="a", sender_timeout_s=10.0) as run_a, \
                Bus(connect=hub.endpoints, run_id="b", sender_timeout_s=0.3) as run_b:
            run_a.publisher(1).send(0, [b"for a"])
            assert run_a.receiver.collect(0, {1}).fragments == {1: (b"for a",)}
            assert run_b.receiver.collect(0, {1}).timed_out == {1}


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_build_bus_follows_the_transport_section():
    cfg = TransportConfig(key_prefix="lab/cosim", run_id="r7", sender_timeout_s=0.2,
                          connect_timeout_s=0.1)
    with build_bus(cfg) as bus:
        assert bus.keys == Keys("lab/cosim", "r7")
        assert bus.spec.endpoints[0].startswith("unixsock-stream//tmp/")
        assert (bus.spec.connect_timeout_s, bus.spec.receiver_timeout_s) == (0.1, 0.2)
        bus.publisher(0).send(0, [b"k"])
        assert bus.receiver.collect(0, {0}).fragments == {0: (b"k",)}
        start = time.monotonic()
        assert bus.receiver.collect(1, {0}).timed_out == {0}
        # at least the section's 200 ms, and over before the default would be
        assert 0.2 <= time.monotonic() - start < TransportConfig().sender_timeout_s


# ---------------------------------------------------------------- failures


@pytest.mark.zenoh
@pytest.mark.timeout(30)
def test_unreachable_endpoint_fails_quickly_with_one_clear_line():
    endpoint = unique_socket_endpoint("nobody")
    spec = LinkSpec((endpoint,), "client", Keys("cosim", "t"), connect_timeout_s=0.5,
                    receiver_timeout_s=0.5)
    start = time.monotonic()
    with pytest.raises(TransportError) as info:
        AgentLink(spec)
    assert time.monotonic() - start >= 0.5          # it retried for its connect timeout
    message = str(info.value)
    assert endpoint in message and "\n" not in message
    with _refusing_port() as port:
        with pytest.raises(TransportError, match=f"tcp/127.0.0.1:{port} within 0.3 s"):
            Bus(connect=[f"tcp/127.0.0.1:{port}"], connect_timeout_s=0.3)


@pytest.mark.zenoh
@pytest.mark.timeout(30)
def test_hub_endpoint_already_taken_is_a_transport_error():
    with Bus(listen=["tcp/127.0.0.1:0"]) as hub:
        (endpoint,) = hub.endpoints
        with pytest.raises(TransportError, match=f"cannot listen on {endpoint}"):
            Bus(listen=[endpoint])


@pytest.mark.zenoh
@pytest.mark.timeout(30)
def test_peer_with_nobody_listening_fails_on_send_not_hangs():
    endpoint = unique_socket_endpoint("nobody")
    spec = LinkSpec((endpoint,), "peer", Keys("cosim", "t"), connect_timeout_s=0.5,
                    receiver_timeout_s=0.5)
    with AgentLink(spec) as link:                   # a peer opens and retries quietly
        sender = link.publisher(1)
        start = time.monotonic()
        with pytest.raises(TransportError, match="no receiver subscribed") as info:
            sender.send(0, [b"x"])
        assert time.monotonic() - start >= 0.5      # it waited as long as told, then failed
        assert endpoint in str(info.value) and "within 0.5 s" in str(info.value)


@pytest.mark.zenoh
@pytest.mark.timeout(30)
def test_bad_arguments_are_refused():
    with Bus(sender_timeout_s=1.0) as bus:
        sender = bus.publisher(1)
        with pytest.raises(TypeError):
            sender.send(0, ["text"])
        with pytest.raises(ValueError):
            sender.send(-1, [])
        with pytest.raises(TypeError):
            sender.send(0, [b"a"], note="text")
        with pytest.raises(ValueError):
            bus.publisher(-3)
        with pytest.raises(ValueError, match="already has an open sender"):
            bus.publisher(1)
        assert sender.send(0, [memoryview(b"abc")]) == 3
        assert bus.receiver.collect(0, {1}).fragments == {1: (b"abc",)}


# ---------------------------------------------------------------- another process


# A stand-in for ``cosim agent``, run by path (runpy) in a spawned interpreter, so the
# child needs neither this test module nor pytest's import path.
_AGENT_SCRIPT = """
import time
from cosim.link.transport import AgentLink
with AgentLink(spec) as link:
    sender = link.publisher(agent_id)
    for frame in range(frames):
        sender.send(frame, [bytes([agent_id, frame, i]) * 466 for i in range(frame + 2)])
    time.sleep(60)   # until killed
"""


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(90)
def test_spawned_agent_process_delivers_and_its_death_is_noticed(tmp_path):
    script = tmp_path / "agent.py"
    script.write_text(_AGENT_SCRIPT)
    with Bus(sender_timeout_s=LONG_S) as bus:
        process = multiprocessing.get_context("spawn").Process(
            target=runpy.run_path, args=(str(script),),
            kwargs={"init_globals": {"spec": bus.spec, "agent_id": 6, "frames": 3}},
            daemon=True)
        process.start()
        try:
            for frame in range(3):
                got = bus.receiver.collect(frame, {6})
                assert got.fragments == {6: tuple(bytes([6, frame, i]) * 466
                                                  for i in range(frame + 2))}
            os.kill(process.pid, signal.SIGKILL)    # no goodbye: only liveliness tells
            start = time.monotonic()
            got = bus.receiver.collect(3, {6})
            assert got.gone == {6} and got.timed_out == frozenset()
            assert _ended_early(start)
        finally:
            if process.is_alive():
                os.kill(process.pid, signal.SIGKILL)
            process.join(timeout=10)

