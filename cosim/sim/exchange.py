"""How one method's messages get from the CAVs to the ego in one frame: one exchange per agent mode.

Both exchanges give the ego the same :class:`Traffic`: what each CAV put on the air,
what the channel decided about every fragment, and the fragments that arrived. They
differ only in where the CAVs live and so in the order of the steps:

* :class:`InProcess` (``--agents inline``): the CAVs' messages are made here, the
  channel decides first, and only the delivered fragments cross Zenoh;
* :class:`AgentProcesses` (``--agents spawn`` / ``external``): ``cosim agent``
  processes publish everything they offer, and the channel then decides on what
  crossed Zenoh.

Both give the same decisions: the channel is a pure function of the offers, the
geometry and the seed. The channel owns sim time: every arrival time comes from its
:class:`~cosim.link.channel.Outcome`, computed in the ego's process in both modes, and
none travels with the bytes. What the ego fuses is decoded once, by the caller, from
``Traffic.arrived``.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from typing import Protocol, Sequence

import numpy as np

from cosim.core.config import BackgroundConfig
from cosim.core.errors import TransportError
from cosim.link.backlog import Backlog
from cosim.link.background import beacons
from cosim.link.channel import Channel, Offer, Outcome, Scene
from cosim.link.transport import Bus, Sender
from cosim.scene.perception import FramePerception
from cosim.sim.methods import Method, Offered

# Longest wait for an agent process's frame before it counts as missing. Agent processes
# compute their own frame (SUMO, LiDAR, stage 1) before sending, and their first frame
# waits on start-up; a crashed agent is noticed through its liveliness token at once, so
# a long wait costs nothing in a healthy run.
AGENT_WAIT_S = 120.0

NO_OFFER = (0, "fp32")   # items and precision reported for a CAV that offered nothing


@dataclass(frozen=True, eq=False)
class Traffic:
    """One method's messages in one frame, keyed by CAV slot.

    A slot that is absent from ``offered`` is missing (its agent process did not
    close the frame); ``items`` holds what the sender put in its message (queries or
    boxes, and their precision), which the ego's report needs even when nothing arrived.
    """

    offered: dict[int, list[bytes]]
    items: dict[int, tuple[int, str]]
    fates: dict[int, Outcome]
    arrived: dict[int, list[bytes]]
    cbr: float = 0.0                # the frame's channel busy ratio (this method's medium)
    background_frames: int = 0      # beacons of other stations that shared it
    queued: dict[int, tuple[int, int]] = field(default_factory=dict)  # slot -> (fragments of
    #                                 earlier frames sent ahead, this message's tail dropped)


class Exchange(Protocol):
    def __call__(self, fp: FramePerception, method: Method, budget_bits: dict[int, float],
                 transport_frame: int, timings: dict,
                 backlog: Backlog | None = None) -> Traffic: ...


class InProcess:
    """CAVs simulated in this process, each publishing on its own Zenoh key."""

    def __init__(self, bus: Bus, slots: list[int], channel: Channel,
                 background: BackgroundConfig = BackgroundConfig()):
        self.bus, self.slots, self.channel = bus, slots, channel
        self.background = Beacons(background, channel.seed, channel.cbr_window_s)
        self.senders: dict[int, Sender] = {s: bus.publisher(s) for s in slots}
        for sender in self.senders.values():
            sender.wait_for_receiver()

    def __call__(self, fp: FramePerception, method: Method, budget_bits: dict[int, float],
                 transport_frame: int, timings: dict,
                 backlog: Backlog | None = None) -> Traffic:
        """``budget_bits``: what each CAV slot may send this frame (its sizing's call);
        ``backlog``: the senders' queues on this method's medium."""
        t0 = time.perf_counter()
        offers = {slot: method.offer(agent, slot, fp.frame, agent.captured(fp.time_s),
                                     budget_bits[slot],
                                     message_id=message_id(transport_frame))
                  for slot, agent in enumerate(fp.agents[1:], start=1)}
        offered = {slot: o.fragments for slot, o in offers.items()}
        timings["codec_s"] += time.perf_counter() - t0
        fates, delivery_cbr, beacon_frames, queued = channel_fates(
            fp, self.channel, offered, timings, self.background.offers(fp), backlog)
        t0 = time.perf_counter()
        for slot in offered:      # the ego knows which slots hold a CAV this frame
            keep = np.flatnonzero(fates[slot].delivered)
            self.senders[slot].send(transport_frame, [offered[slot][i] for i in keep])
        delivery = self.bus.receiver.collect(transport_frame, list(offered))
        timings["zenoh_s"] += time.perf_counter() - t0
        return Traffic(offered, {slot: (o.items, o.precision) for slot, o in offers.items()},
                       fates, {slot: list(delivery.fragments.get(slot, ())) for slot in offered},
                       delivery_cbr, beacon_frames, queued)


class AgentProcesses:
    """CAVs in ``cosim agent`` processes (:mod:`cosim.sim.agent`), which publish all they
    offer; they size each message for its budget themselves (the run's ladder)."""

    def __init__(self, bus: Bus, slots: list[int], channel: Channel,
                 background: BackgroundConfig = BackgroundConfig()):
        self.bus, self.slots, self.channel = bus, slots, channel
        self.background = Beacons(background, channel.seed, channel.cbr_window_s)

    def __call__(self, fp: FramePerception, method: Method, budget_bits: dict[int, float],
                 transport_frame: int, timings: dict,
                 backlog: Backlog | None = None) -> Traffic:
        t0 = time.perf_counter()
        delivery = self.bus.receiver.collect(transport_frame, self.slots, timeout_s=AGENT_WAIT_S)
        timings["zenoh_s"] += time.perf_counter() - t0
        present = [slot for slot in range(1, len(fp.agents)) if slot not in delivery.missing]
        offered = {slot: list(delivery.fragments.get(slot, ())) for slot in present}
        items = {slot: read_note(delivery.notes.get(slot, b"")) for slot in present}
        fates, cbr, beacon_frames, queued = channel_fates(
            fp, self.channel, offered, timings, self.background.offers(fp), backlog)
        arrived = {slot: [f for f, ok in zip(offered[slot], fates[slot].delivered) if ok]
                   for slot in offered}
        return Traffic(offered, items, fates, arrived, cbr, beacon_frames, queued)


def message_id(transport_frame: int) -> int:
    """The wire's 32-bit message id of a sender's message in ``transport_frame``.

    Each sender sends one message per transport frame, so its ids are unique for 2^32
    transport frames (5 methods on a ladder of 5 budgets wrap after 171 million sim
    frames), and the ego reassembles each transport frame on its own, so no reassembler
    sees a sender's id
    twice: the wire does not make ids unique itself (cosim.wire.format, "Message ids").
    """
    return transport_frame & 0xFFFFFFFF


def offer_note(offer: Offered) -> bytes:
    """What an agent process tells the ego about its message, on the end-of-frame marker.

    The ego reports each message's items and precision as sent, also when the channel
    delivers none of it; an agent process says them instead of the ego decoding every
    offered fragment to find out.
    """
    return json.dumps([offer.items, offer.precision]).encode()


def read_note(note: bytes) -> tuple[int, str]:
    """(items, precision) from :func:`offer_note`; a sender that says nothing offered nothing."""
    try:
        items, precision = json.loads(note) if note else NO_OFFER
    except (ValueError, TypeError):
        return NO_OFFER
    if isinstance(items, bool) or not isinstance(items, int) or not isinstance(precision, str):
        return NO_OFFER
    return items, precision


def medium_report(cbr: float, senders: dict[int, float]) -> bytes:
    """What the ego tells agent processes of a frame's medium, for their sizing: the busy
    ratio every station sensed and the air each CP sender's message held (by station).
    JSON floats are exact, so an agent's sizing decides as the ego's would."""
    return json.dumps({"cbr": cbr, "senders": {str(k): v for k, v in senders.items()}}).encode()


def read_medium_report(report: bytes) -> tuple[float, dict[int, float]]:
    """(cbr, senders) from :func:`medium_report`; TransportError when it is not one."""
    try:
        content = json.loads(report)
        cbr = float(content["cbr"])
        senders = {int(k): float(v) for k, v in content["senders"].items()}
    except (ValueError, TypeError, KeyError, AttributeError):
        raise TransportError("malformed medium report") from None
    return cbr, senders


def channel_fates(fp: FramePerception, channel: Channel, offered: dict[int, list[bytes]],
                  timings: dict, background: Sequence[Offer] = (),
                  backlog: Backlog | None = None
                  ) -> tuple[dict[int, Outcome], float, int, dict[int, tuple[int, int]]]:
    """The channel's decision on every offered fragment, per CAV slot; the frame's CBR;
    how many background beacons shared the medium; per slot, the fragments of earlier
    frames its queue sent first and those of this message it dropped (``backlog``)."""
    t0 = time.perf_counter()
    ego = fp.agents[0]
    backlog = backlog or Backlog()
    # The channel keys its random streams and shadowing by sender: use the vehicle's
    # stable number, not the slot, which changes as CAVs come and go.
    link_ids = {slot: vehicle_number(fp.agents[slot].vehicle_id) for slot in offered}
    message_bits = {slot: np.array([8 * len(f) for f in fragments], float)
                    for slot, fragments in offered.items()}
    queues = {slot: backlog.admit(link_ids[slot], bits) for slot, bits in message_bits.items()}
    channel_offers = [Offer(sender=link_ids[slot], position_m=fp.agents[slot].position_m,
                            fragment_bits=queues[slot].bits(message_bits[slot]),
                            vehicle=int(fp.agent_vehicles[slot]),
                            held=len(queues[slot].carried_bits))
                      for slot in offered]
    delivery = channel.transmit(frame=fp.frame, capture_s=fp.time_s,
                                receiver=vehicle_number(ego.vehicle_id),
                                receiver_position_m=ego.position_m, offers=channel_offers,
                                scene=Scene(fp.building_boxes, fp.vehicle_boxes),
                                receiver_vehicle=int(fp.agent_vehicles[0]),
                                background=background)
    by_link = {o.sender: o for o in delivery.outcomes}
    backlog.keep({o.sender: (np.asarray(offer.fragment_bits), o.start_s)
                  for o, offer in zip(delivery.outcomes, channel_offers)})
    timings["channel_s"] += time.perf_counter() - t0
    fates = {slot: by_link[link_ids[slot]].after(len(queues[slot].carried_bits),
                                                 queues[slot].dropped) for slot in offered}
    return (fates, delivery.cbr, delivery.background_frames,
            {slot: (len(q.carried_bits), q.dropped) for slot, q in queues.items()})


class Beacons:
    """The beacons of the stations within ``cfg.range`` of the ego (none when off):
    connected vehicles, or every vehicle, the ego aside. A frame's beacons are the same
    for every method and budget, so they are made once per frame."""

    def __init__(self, cfg: BackgroundConfig, seed: int, frame_s: float):
        self.cfg, self.seed, self.frame_s = cfg, seed, frame_s
        self._frame: int | None = None
        self._offers: list[Offer] = []

    def offers(self, fp: FramePerception) -> list[Offer]:
        if not self.cfg.enabled or not fp.vehicle_ids:
            return []
        if fp.frame != self._frame:
            self._frame, self._offers = fp.frame, self._make(fp)
        return self._offers

    def _make(self, fp: FramePerception) -> list[Offer]:
        cfg = self.cfg
        ego = int(fp.agent_vehicles[0])
        antenna = fp.vehicle_boxes[:, :3] + np.c_[np.zeros((len(fp.vehicle_boxes), 2)),
                                                  fp.vehicle_boxes[:, 5] / 2]   # on the roof
        near = np.linalg.norm(fp.vehicle_boxes[:, :2] - fp.vehicle_boxes[ego, :2], axis=1)
        chosen = (near <= cfg.range_m) & (np.arange(len(near)) != ego)
        if cfg.senders == "connected":
            chosen &= fp.vehicle_connected
        stations = [(vehicle_number(fp.vehicle_ids[i]), antenna[i], i)
                    for i in np.flatnonzero(chosen)]
        return beacons(seed=self.seed, frame=fp.frame, time_s=fp.time_s, frame_s=self.frame_s,
                       stations=stations, size_min_bits=cfg.size_min_bits,
                       size_max_bits=cfg.size_max_bits, rate_hz=cfg.rate_hz)


def vehicle_number(vehicle_id: str) -> int:
    """A stable 32-bit number for a SUMO vehicle id (the channel's link key)."""
    return int.from_bytes(hashlib.blake2b(vehicle_id.encode(), digest_size=4).digest(), "little")
