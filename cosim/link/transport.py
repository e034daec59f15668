"""V2V bytes over real Zenoh sessions; the only module that imports zenoh.

Each agent publishes the fragments of its frame message on its own key
``<prefix>/<run>/v2v/<agent>`` and then an end-of-frame marker that says how many
fragments it sent; the ego subscribes to ``<prefix>/<run>/v2v/*``. Puts are RELIABLE
with BLOCK congestion control, because Zenoh's default (DROP) loses messages silently
and the channel model must be the only source of loss. Per-fragment metadata (kind,
frame, index) rides in the attachment, so the payload is the fragment, byte for byte.
Nothing here is sim time: when a fragment arrives in the simulation is the channel
model's decision (:mod:`cosim.link.channel`), made where the channel runs, and never
travels with the bytes. The end-of-frame marker may carry a short note from the sender
(its payload), handed to the ego unchanged.

Under adaptive sizing the ego also publishes, after each transport frame, a report of
the medium on ``<prefix>/<run>/medium`` (:class:`MediumFeed`), which agent processes
read (:class:`MediumListener`) before sizing their next message.

The ego closes frame ``f`` when, for every expected sender, the marker for ``f`` and
every fragment it counts have arrived, or the sender is gone: it said goodbye
(:meth:`Sender.close`), its liveliness token ``<prefix>/<run>/alive/<agent>`` was
deleted (a crash), or it missed the timeout. Fragments are ordered by their index,
never by arrival, so what the ego returns does not depend on wall-clock timing.

Topology: Zenoh peers do not forward samples for other peers, only routers do, so the
run hosts a hub session, a Zenoh router that client agents connect to (or a listening
peer for peer agents), on a fresh unix socket unless endpoints are named; or everyone
joins an existing router. Every Zenoh Config is built by :func:`make_config`, which turns
multicast scouting and gossip off, so nothing is sent to an address nobody named.

Traps this module handles: a session left open with a callback subscriber hangs the
interpreter at exit (everything here is a context manager); Zenoh does not survive
``fork`` (open sessions in the process that uses them, spawn workers); a client fails
at once when its router is not up yet (bounded retries); a stalled subscriber makes
BLOCK puts stall (callbacks only append to an unbounded queue, the caller drains it).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import queue
import re
import secrets
import struct
import time

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import zenoh

from cosim.core.config import TransportConfig
from cosim.core.errors import TransportError

log = logging.getLogger(__name__)

Mode = Literal["client", "peer"]

# Attachment of every v2v sample: version, kind, frame, index (a fragment's position, or
# an end-of-frame marker's fragment count).
_META = struct.Struct("<BBQI")
_VERSION = 2
_FRAGMENT, _END, _BYE = 0, 1, 2
_MEDIUM = struct.Struct("<Q")   # attachment of a medium report: its transport frame
_SOCKET_PREFIX = "unixsock-stream/"


# ---------------------------------------------------------------- sessions


def make_config(mode: Literal["router", "peer", "client"], *, listen: Sequence[str] = (),
                connect: Sequence[str] = ()) -> zenoh.Config:
    """The one place a Zenoh Config is built: no scouting, only the endpoints given.

    A default peer listens on every interface and scouts by multicast; here multicast
    and gossip are off and the session listens / connects only where told. Shared
    memory is off too: fragments are ~1.4 kB (below Zenoh's 3 kB threshold anyway) and
    its pool files outlive the process in /dev/shm.
    """
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    # Without this a router or peer waits 500 ms at open for peers it will never scout.
    cfg.insert_json5("scouting/delay", "0")
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    if any(_port_zero(e) for e in listen):
        # Read-only, as by default: the admin space is the only place the session says
        # which port it bound (see _bound_endpoints).
        cfg.insert_json5("adminspace/enabled", "true")
    return cfg


def _port_zero(endpoint: str) -> bool:
    """Whether ``endpoint`` asks for any free port (``tcp/127.0.0.1:0``)."""
    return re.split(r"[?#]", endpoint, maxsplit=1)[0].endswith(":0")


def _bound_endpoints(session: zenoh.Session, mode: Literal["router", "peer"],
                    listen: Sequence[str]) -> tuple[str, ...]:
    """``listen`` with every port-0 endpoint replaced by the locator ``session`` bound.

    The caller's code binds the port and reports it, so no port is picked first and
    released (another process could take it in between).
    """
    if not any(_port_zero(e) for e in listen):
        return tuple(listen)
    locators: list[str] = []
    for reply in session.get(f"@/{session.zid()}/{mode}", timeout=5.0):
        if reply.ok is not None:
            locators = json.loads(reply.ok.payload.to_string()).get("locators", [])
    endpoints = []
    for endpoint in listen:
        if _port_zero(endpoint):
            host = re.split(r"[?#]", endpoint, maxsplit=1)[0][:-1]   # "tcp/127.0.0.1:"
            found = [loc for loc in locators if loc.startswith(host) and loc not in endpoints]
            if not found:
                raise TransportError(f"Zenoh {mode} session listening on {endpoint} "
                                     f"does not report its port (locators: {locators})")
            endpoint = found[0]
        endpoints.append(endpoint)
    return tuple(endpoints)


def unique_socket_endpoint(tag: str = "cosim") -> str:
    """A unix-socket endpoint under /tmp that no other run or test uses.

    The name holds its owner's PID. A run ended cleanly removes its socket; one killed
    outright cannot, so every new endpoint first removes the sockets (and Zenoh's lock
    files beside them) of owners that are gone.
    """
    remove_orphan_sockets(Path("/tmp"))
    return f"{_SOCKET_PREFIX}/tmp/{tag}-{os.getpid()}-{secrets.token_hex(6)}.sock"


_SOCKET_NAME = re.compile(r"^[\w.-]+-(\d+)-[0-9a-f]{12}\.sock(\.lock)?$")


def remove_orphan_sockets(directory: Path) -> list[Path]:
    """Remove ``unique_socket_endpoint`` files in ``directory`` whose PID is not alive."""
    removed = []
    for path in directory.glob("*-*-*.sock*"):
        match = _SOCKET_NAME.match(path.name)
        if match and not _alive(int(match.group(1))):
            try:
                path.unlink()
                removed.append(path)
            except OSError:   # another process removed it first, or it is not ours
                pass
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:   # another user's process
        return True
    return True


def _open(mode: Literal["router", "peer", "client"], *, listen: Sequence[str] = (),
          connect: Sequence[str] = (), connect_timeout_s: float) -> zenoh.Session:
    """Open a session; a client retries until its router listens or the timeout passes."""
    deadline = time.monotonic() + connect_timeout_s
    pause = 0.02
    while True:
        try:
            return zenoh.open(make_config(mode, listen=listen, connect=connect))
        except zenoh.ZError as exc:
            error = str(exc).split(" at ", 1)[0].strip()   # drop Zenoh's source location
            now = time.monotonic()
            if connect and mode == "client" and now < deadline:
                time.sleep(min(pause, deadline - now))
                pause = min(2 * pause, 0.25)
                continue
            where = f"connect to {', '.join(connect)}" if connect else \
                f"listen on {', '.join(listen)}"
            waited = f" within {connect_timeout_s:g} s" if connect and mode == "client" else ""
            raise TransportError(f"Zenoh {mode} session cannot {where}{waited}: {error}") \
                from None


def _close(session: zenoh.Session | None) -> None:
    if session is not None and not session.is_closed():
        session.close()


@dataclass(frozen=True)
class Keys:
    """The key expressions of one run."""

    prefix: str
    run_id: str

    def v2v(self, agent_id: int | str) -> str:
        return f"{self.prefix}/{self.run_id}/v2v/{agent_id}"

    def alive(self, agent_id: int | str) -> str:
        return f"{self.prefix}/{self.run_id}/alive/{agent_id}"

    def medium(self) -> str:
        return f"{self.prefix}/{self.run_id}/medium"


@dataclass(frozen=True)
class LinkSpec:
    """Everything an agent process needs to join a run; plain data, so it pickles."""

    endpoints: tuple[str, ...]
    mode: Mode
    keys: Keys
    connect_timeout_s: float
    receiver_timeout_s: float   # how long a sender waits for the ego's subscriber

    @classmethod
    def joining(cls, endpoints: Sequence[str], mode: Mode, keys: Keys, *,
                sender_timeout_s: float, connect_timeout_s: float) -> LinkSpec:
        """The spec of an agent joining a run whose ego waits ``sender_timeout_s`` for it.

        A sender waits for the ego's subscriber at least as long as the ego waits for its
        frames, and at least as long as connecting may take (the ego may still be starting).
        """
        return cls(tuple(endpoints), mode, keys, connect_timeout_s,
                   receiver_timeout_s=max(sender_timeout_s, connect_timeout_s))


def transport_frame(frame: int, variant: int, variants: int) -> int:
    """The transport frame of the ``variant``-th of ``variants`` (budget, method) pairs a
    run evaluates in sim frame ``frame``.

    Every method at every budget of every sim frame is its own transport frame,
    numbered in the order the run's loop handles them, because the ego collects frames
    in increasing order.
    """
    if not 0 <= variant < variants:
        raise ValueError(f"variant {variant} is not one of {variants}")
    return frame * variants + variant


# ---------------------------------------------------------------- sending


class Sender:
    """One agent's publisher: fragments of a frame, then its end-of-frame marker."""

    def __init__(self, session: zenoh.Session, keys: Keys, agent_id: int, *,
                 receiver_timeout_s: float, endpoints: Sequence[str] = ()):
        if isinstance(agent_id, bool) or not isinstance(agent_id, int) or agent_id < 0:
            raise ValueError(f"agent id must be a non-negative int, got {agent_id!r}")
        self.agent_id = agent_id
        self.key = keys.v2v(agent_id)
        self._endpoints = tuple(endpoints)
        self._receiver_timeout_s = receiver_timeout_s
        self._matched = False
        self._publisher = session.declare_publisher(
            self.key, reliability=zenoh.Reliability.RELIABLE,
            congestion_control=zenoh.CongestionControl.BLOCK)
        self._token = session.liveliness().declare_token(keys.alive(agent_id))
        self._closed = False

    def wait_for_receiver(self, timeout_s: float | None = None) -> None:
        """Block until the ego subscribes: a put before that is lost, not delayed."""
        timeout_s = self._receiver_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        # MatchingStatus is always truthy: read its flag.
        while not self._publisher.matching_status.matching:
            if time.monotonic() >= deadline:
                via = f" via {', '.join(self._endpoints)}" if self._endpoints else ""
                raise TransportError(f"no receiver subscribed to {self.key}{via} "
                                     f"within {timeout_s:g} s")
            time.sleep(0.005)
        self._matched = True

    def send(self, frame: int, fragments: Sequence[bytes], note: bytes = b"") -> int:
        """Publish ``fragments`` for ``frame`` (possibly none) and the marker; returns bytes sent.

        ``note`` rides on the end-of-frame marker and reaches the ego unchanged.
        """
        if self._closed:
            raise TransportError(f"sender {self.key} is closed")
        if isinstance(frame, bool) or not isinstance(frame, int) or frame < 0:
            raise ValueError(f"frame must be a non-negative int, got {frame!r}")
        if not isinstance(note, bytes):
            raise TypeError(f"note is {type(note).__name__}, not bytes")
        if not self._matched:
            self.wait_for_receiver()
        sent = 0
        for index, fragment in enumerate(fragments):
            if isinstance(fragment, memoryview):
                fragment = fragment.tobytes()     # Zenoh takes bytes/bytearray only
            elif not isinstance(fragment, (bytes, bytearray)):
                raise TypeError(f"fragment {index} is {type(fragment).__name__}, not bytes")
            self._publisher.put(fragment, attachment=_META.pack(_VERSION, _FRAGMENT, frame, index))
            sent += len(fragment)
        self._publisher.put(note, attachment=_META.pack(_VERSION, _END, frame, len(fragments)))
        return sent

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Say goodbye on the data key (after all data, so the ego knows it has it all)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._publisher.put(b"", attachment=_META.pack(_VERSION, _BYE, 0, 0))
        finally:
            self._token.undeclare()
            self._publisher.undeclare()

    def __enter__(self) -> Sender:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class MediumFeed:
    """The ego's side of what the medium tells its stations: after each transport frame,
    a short report (the busy ratio they sensed, the air each sender held) that agent
    processes read before sizing their next message (``channel.sizing``)."""

    def __init__(self, session: zenoh.Session, keys: Keys):
        self._publisher = session.declare_publisher(
            keys.medium(), reliability=zenoh.Reliability.RELIABLE,
            congestion_control=zenoh.CongestionControl.BLOCK)

    def put(self, frame: int, report: bytes) -> None:
        self._publisher.put(report, attachment=_MEDIUM.pack(frame))

    def close(self) -> None:
        self._publisher.undeclare()


class MediumListener:
    """An agent's side of :class:`MediumFeed`: the reports in frame order."""

    def __init__(self, session: zenoh.Session, keys: Keys):
        self.key = keys.medium()
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        put = self._queue.put
        self._held: dict[int, bytes] = {}
        self._subscriber = session.declare_subscriber(
            self.key, lambda s: put((None if s.attachment is None else s.attachment.to_bytes(),
                                     s.payload.to_bytes())))

    def wait(self, frame: int, timeout_s: float) -> bytes:
        """The report of transport frame ``frame``; those of earlier frames are dropped.
        TransportError when none came within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while frame not in self._held:
            left = deadline - time.monotonic()
            try:
                attachment, report = self._queue.get(timeout=max(left, 0.0)) if left > 0 \
                    else self._queue.get_nowait()
            except queue.Empty:
                raise TransportError(f"no medium report for frame {frame} on {self.key} "
                                     f"within {timeout_s:g} s") from None
            if attachment is None or len(attachment) != _MEDIUM.size:
                log.warning("medium report on %s without a valid attachment", self.key)
                continue
            self._held[_MEDIUM.unpack(attachment)[0]] = report
        report = self._held.pop(frame)
        self._held = {f: r for f, r in self._held.items() if f > frame}
        return report

    def close(self) -> None:
        self._subscriber.undeclare()


class AgentLink:
    """An agent-side session joining a run (client of its router, or peer of its hub).

    In-process agents share the run's link; a ``cosim agent`` process opens its own
    from the run's :class:`LinkSpec`.
    """

    def __init__(self, spec: LinkSpec):
        self.spec = spec
        self._session = _open(spec.mode, connect=spec.endpoints,
                              connect_timeout_s=spec.connect_timeout_s)
        self._senders: list[Sender] = []
        self._listener: MediumListener | None = None

    def medium(self) -> MediumListener:
        """The run's medium reports (subscribed on the first call: call it before the
        first send, so the report of the frame sent is not missed)."""
        if self._listener is None:
            self._listener = MediumListener(self._session, self.spec.keys)
        return self._listener

    def publisher(self, agent_id: int) -> Sender:
        """A sender for ``agent_id``; one open sender per agent, or the ego sees doubles."""
        if any(s.agent_id == agent_id and not s.closed for s in self._senders):
            raise ValueError(f"agent {agent_id} already has an open sender")
        sender = Sender(self._session, self.spec.keys, agent_id,
                        receiver_timeout_s=self.spec.receiver_timeout_s,
                        endpoints=self.spec.endpoints)
        self._senders.append(sender)
        return sender

    def close(self) -> None:
        try:
            for sender in self._senders:
                sender.close()
            if self._listener is not None:
                self._listener.close()
        finally:
            self._senders.clear()
            self._listener = None
            _close(self._session)

    def __enter__(self) -> AgentLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------- receiving


@dataclass(frozen=True)
class FrameDelivery:
    """What crossed Zenoh for one frame: every closed sender's fragments, in publish order."""

    frame: int
    fragments: dict[int, tuple[bytes, ...]]    # agent -> fragments, closed senders only
    notes: dict[int, bytes]                    # agent -> its end-of-frame marker's note
    gone: frozenset[int]        # expected, not closed: said goodbye or lost liveliness
    timed_out: frozenset[int]   # expected, not closed, neither: no marker by the deadline
    #                             (or timed out before and silent since: not waited for)

    @property
    def missing(self) -> frozenset[int]:
        return self.gone | self.timed_out

    @property
    def bytes_received(self) -> dict[int, int]:
        return {agent: sum(map(len, frags)) for agent, frags in self.fragments.items()}

    @property
    def total_bytes(self) -> int:
        return sum(self.bytes_received.values())


@dataclass
class _Partial:
    fragments: dict[int, bytes] = dataclasses.field(default_factory=dict)
    count: int | None = None    # from the end-of-frame marker
    note: bytes = b""           # the marker's payload

    @property
    def closed(self) -> bool:
        return self.count is not None and len(self.fragments) == self.count


class Receiver:
    """The ego's side: a v2v subscriber and a liveliness subscriber feeding one queue.

    Callbacks run on Zenoh's threads and only append to the queue; :meth:`collect`
    drains it on the caller's thread, so no Zenoh call and no blocking ever happens
    inside a callback and BLOCK publishers never stall on the ego.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, *, sender_timeout_s: float,
                 gone_grace_s: float = 0.25):
        self._keys = keys
        self._sender_timeout_s = sender_timeout_s
        # A liveliness DELETE travels as a declaration, which may overtake data still
        # queued; it counts only after this grace (a goodbye marker counts at once).
        self._gone_grace_s = gone_grace_s
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._pending: dict[tuple[int, int], _Partial] = {}
        self._alive: set[int] = set()
        self._deleted_at: dict[int, float] = {}    # liveliness DELETE seen, wall time
        self._said_bye: set[int] = set()
        self._timed_out: set[int] = set()          # sticky until the sender shows up again
        self._next_frame = 0
        self.stale_samples = 0       # data for frames already collected
        self.malformed_samples = 0
        put = self._queue.put
        self._subscriber = session.declare_subscriber(
            keys.v2v("*"), lambda s: put((True, str(s.key_expr), s.payload.to_bytes(),
                                          None if s.attachment is None
                                          else s.attachment.to_bytes())))
        try:
            self._liveliness = session.liveliness().declare_subscriber(
                keys.alive("*"), lambda s: put((False, str(s.key_expr),
                                                s.kind == zenoh.SampleKind.PUT, None)),
                history=True)
        except BaseException:
            self._subscriber.undeclare()
            raise

    @property
    def alive(self) -> frozenset[int]:
        """Agents whose liveliness token is currently seen (after draining the queue)."""
        self._drain(block_s=0.0)
        return frozenset(self._alive)

    def wait_alive(self, agents: Iterable[int], timeout_s: float) -> frozenset[int]:
        """Wait (bounded) until ``agents`` are all alive; returns those that are."""
        wanted = set(agents)
        deadline = time.monotonic() + timeout_s
        while not wanted <= self._alive and time.monotonic() < deadline:
            self._drain(block_s=min(0.05, max(0.0, deadline - time.monotonic())))
        return frozenset(wanted & self._alive)

    def collect(self, frame: int, expected: Iterable[int],
                timeout_s: float | None = None) -> FrameDelivery:
        """Wait until every expected sender closed ``frame`` or is gone, then hand it over.

        Frames are collected in increasing order; data for earlier frames that arrives
        later is counted in ``stale_samples`` and dropped.
        """
        if frame < self._next_frame:
            raise ValueError(f"frame {frame} was already collected (next is {self._next_frame})")
        expected = frozenset(expected)
        timeout_s = self._sender_timeout_s if timeout_s is None else timeout_s
        start = time.monotonic()
        deadline = start + timeout_s
        self._drain(block_s=0.0)
        while True:
            now = time.monotonic()
            waiting = {a for a in expected
                       if not self._closed(a, frame) and now < self._gone_from(a, start)}
            if not waiting or now >= deadline:
                break
            wake = min([deadline] + [self._gone_from(a, start) for a in waiting])
            self._drain(block_s=max(0.0, wake - now))
        closed = sorted(a for a in expected if self._closed(a, frame))
        fragments, notes = {}, {}
        for agent in closed:
            part = self._pending[(agent, frame)]
            fragments[agent] = tuple(part.fragments[i] for i in range(part.count))
            notes[agent] = part.note
        open_ = expected.difference(closed)
        gone = frozenset(a for a in open_ if self._declared_gone(a))
        timed_out = frozenset(open_ - gone)
        for agent in timed_out - self._timed_out:
            log.warning("frame %d: no end-of-frame from agent %d within %g s", frame, agent,
                        timeout_s)
        self._timed_out |= timed_out
        self._next_frame = frame + 1
        self._pending = {k: v for k, v in self._pending.items() if k[1] > frame}
        return FrameDelivery(frame, fragments, notes, gone, timed_out)

    def _closed(self, agent: int, frame: int) -> bool:
        part = self._pending.get((agent, frame))
        return part is not None and part.closed

    def _gone_from(self, agent: int, start: float) -> float:
        """When to stop waiting for ``agent`` (monotonic s), short of the frame's deadline.

        A goodbye ends the wait at once; a liveliness DELETE, or an earlier timeout of a
        sender silent since, after the grace (data may still be in flight).
        """
        if agent in self._said_bye:
            return -math.inf
        if agent in self._deleted_at:
            return self._deleted_at[agent] + self._gone_grace_s
        if agent in self._timed_out:
            return start + self._gone_grace_s
        return math.inf

    def _declared_gone(self, agent: int) -> bool:
        if agent in self._said_bye:
            return True
        deleted = self._deleted_at.get(agent)
        return deleted is not None and time.monotonic() >= deleted + self._gone_grace_s

    def _drain(self, block_s: float) -> None:
        """Handle every queued sample; wait up to ``block_s`` for the first one."""
        try:
            item = self._queue.get(timeout=block_s) if block_s > 0 else \
                self._queue.get_nowait()
        except queue.Empty:
            return
        while True:
            self._handle(*item)
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return

    def _handle(self, is_data: bool, key: str, payload: bytes | bool,
                attachment: bytes | None) -> None:
        try:
            agent = int(key.rsplit("/", 1)[1])
        except ValueError:
            self.malformed_samples += 1
            log.warning("sample on %s: the last key chunk is not an agent id", key)
            return
        if not is_data:
            if payload:   # liveliness PUT: (re)appeared
                self._alive.add(agent)
                self._deleted_at.pop(agent, None)
                self._said_bye.discard(agent)
            else:
                self._alive.discard(agent)
                self._deleted_at[agent] = time.monotonic()
            return
        if attachment is None or len(attachment) != _META.size:
            self.malformed_samples += 1
            log.warning("sample on %s without a valid attachment", key)
            return
        version, kind, frame, index = _META.unpack(attachment)
        if version != _VERSION or kind not in (_FRAGMENT, _END, _BYE):
            self.malformed_samples += 1
            log.warning("sample on %s: version %d kind %d not understood", key, version, kind)
            return
        if kind == _BYE:
            self._said_bye.add(agent)
            return
        self._timed_out.discard(agent)    # it is sending again
        self._said_bye.discard(agent)
        if frame < self._next_frame:
            self.stale_samples += 1
            return
        part = self._pending.setdefault((agent, frame), _Partial())
        if kind == _END:
            part.count, part.note = index, payload
        elif index in part.fragments:
            self.malformed_samples += 1
            log.warning("agent %d frame %d: fragment %d twice", agent, frame, index)
            return
        else:
            part.fragments[index] = payload
        if part.count is not None and len(part.fragments) > part.count:
            self.malformed_samples += 1
            log.warning("agent %d frame %d: %d fragments, marker says %d", agent, frame,
                        len(part.fragments), part.count)

    def close(self) -> None:
        try:
            self._liveliness.undeclare()
        finally:
            self._subscriber.undeclare()


# ---------------------------------------------------------------- the run's bus


class Bus:
    """The run's Zenoh side: the hub session, the ego's receiver, in-process agents.

    ``connect`` empty: the run hosts the hub (a router for client agents, a listening
    peer for peer agents) on ``listen`` or on a fresh unix socket, and agents connect
    to :attr:`endpoints` (where a port 0 in ``listen`` is the port the hub bound).
    ``connect`` set: the ego joins that router like any agent.
    In-process agents share one agent-side session, so their bytes cross a real Zenoh
    link to the ego exactly as a ``cosim agent`` process's would.
    """

    def __init__(self, *, mode: Mode = "client", listen: Sequence[str] = (),
                 connect: Sequence[str] = (), key_prefix: str = "cosim", run_id: str = "",
                 sender_timeout_s: float = 5.0, connect_timeout_s: float = 3.0,
                 gone_grace_s: float = 0.25):
        if mode not in ("client", "peer"):
            raise ValueError(f"mode must be 'client' or 'peer', got {mode!r}")
        if listen and connect:
            raise ValueError("give listen or connect, not both")
        self.keys = Keys(key_prefix, run_id or f"run{os.getpid()}-{secrets.token_hex(4)}")
        self._owned_socket: Path | None = None
        if connect:
            self.endpoints = tuple(connect)
            self._hub = _open(mode, connect=self.endpoints, connect_timeout_s=connect_timeout_s)
        else:
            if not listen:
                listen = (unique_socket_endpoint(),)
                self._owned_socket = Path(listen[0][len(_SOCKET_PREFIX):])
            hub_mode = "router" if mode == "client" else "peer"
            self._hub = _open(hub_mode, listen=listen, connect_timeout_s=connect_timeout_s)
            try:
                self.endpoints = _bound_endpoints(self._hub, hub_mode, listen)
            except BaseException:
                self._shutdown()
                raise
        self.spec = LinkSpec.joining(self.endpoints, mode, self.keys,
                                     sender_timeout_s=sender_timeout_s,
                                     connect_timeout_s=connect_timeout_s)
        self._link: AgentLink | None = None
        self._feed: MediumFeed | None = None
        try:
            self.receiver = Receiver(self._hub, self.keys, sender_timeout_s=sender_timeout_s,
                                     gone_grace_s=gone_grace_s)
        except BaseException:
            self._shutdown()
            raise

    def publisher(self, agent_id: int) -> Sender:
        """A sender for an agent simulated in this process."""
        if self._link is None:
            self._link = AgentLink(self.spec)
        return self._link.publisher(agent_id)

    def medium(self) -> MediumFeed:
        """The ego's publisher of medium reports to agent processes."""
        if self._feed is None:
            self._feed = MediumFeed(self._hub, self.keys)
        return self._feed

    def close(self) -> None:
        try:
            if self._feed is not None:
                self._feed.close()
            if self._link is not None:
                self._link.close()
        finally:
            try:
                self.receiver.close()
            finally:
                self._shutdown()

    def _shutdown(self) -> None:
        _close(self._hub)
        if self._owned_socket is not None:
            self._owned_socket.unlink(missing_ok=True)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def build_bus(cfg: TransportConfig) -> Bus:
    """The run's bus from the scenario's ``transport:`` section."""
    return Bus(mode=cfg.mode, listen=cfg.listen, connect=cfg.connect,
               key_prefix=cfg.key_prefix, run_id=cfg.run_id,
               sender_timeout_s=cfg.sender_timeout_s, connect_timeout_s=cfg.connect_timeout_s)
