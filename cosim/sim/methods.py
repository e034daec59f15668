"""The cooperation methods a run compares, each in one place.

A method says what a CAV sends for a per-message budget (``offer``: real packets
from :mod:`cosim.wire.encoding`) and what the ego makes of whatever arrived (``fuse``).
Every method sees the same frames and the same channel realisation.

* ``no_fusion``: the ego's own detections; sends nothing.
* ``late``: each CAV's post-processed boxes (highest scores first, as many as fit),
  merged in the ego frame with rotated NMS; ``late_compensated``: the same boxes, each
  moved to the ego's capture time at the velocity of its track over the sender's
  arrived messages (no bits added; :mod:`cosim.sim.compensation`); ``cpm``: the same
  boxes as the ETSI Collective Perception Message a deployed stack sends
  (:mod:`cosim.wire.cpm`: UPER, the standard's quantisation, segmented at the MTU), fused
  as late fusion fuses.
* ``cocmt``: each CAV's top-k queries with their boxes and scores (k as large as the
  budget allows), per-fragment layout, so every arrived fragment is fused;
  ``cocmt_compensated``: the same messages, fused by a fusion fine-tuned on stale
  messages and pose error, whose MLN takes each message's age (``cocmt.mln``; the
  weights ``model.compensated_checkpoint``, on the same detector, no bits added);
  ``cocmt_whole``: the same queries in the whole-message layout, which the ego fuses
  only whole: one lost chunk loses the message, unless the chunks are erasure-coded
  (``channel.codec.parity``, 0.5 by default), when any ``data`` of them rebuild it.
  With ``channel.codec.box_tail`` a CoCMT message also carries boxes (a box message
  of its own beside the queries): for the detections its queries leave out, or for
  all of them; they fill what the fusion lacks.
* ``attfuse`` (and ``_fp16``, ``_int8``, ``_xR`` compressed): each CAV's whole BEV map
  (stage 1's BEV tokens, D x 32 x 32, of its cloud turned to the ego's heading) as map
  fragments (:mod:`cosim.wire.maps`), cells in the order its centre heatmap rates them,
  so a deadline cuts the least likely first; the ego warps every map into its frame
  and fuses them by OPV2V's attentive fusion (:mod:`cocmt.mapfusion`, weights
  ``model.maps_checkpoint``). The message does not
  follow the budget: a map is what it is. ``where2comm`` (same suffixes): only the
  cells its sender rates likeliest, as many as the budget holds, the others absent at
  the ego. A lost fragment is missing cells, never a lost map.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from cocmt.boxes import relative_pose, transform_boxes
from cocmt.heads import boxes_to_codes, codes_to_boxes
from cocmt.late import AgentDetections, fill_gaps, late_fusion
from cocmt.mapfusion import map_transform
from cocmt.message import QueryMessage
from cocmt.model import CoCMT
from cocmt.postprocess import drop_own_box
from cosim import wire
from cosim.core.config import CodecConfig
from cosim.scene.perception import AgentPerception, FramePerception
from cosim.sim.compensation import Tracks, compensated
from cosim.core.config import map_method
from cosim.wire.cpm import cpm_packets, fit_cpm
from cosim.wire.maps import MapPacket, fit_cells, map_packets


@dataclass(frozen=True)
class Offered:
    """What one CAV puts on the air for one frame."""

    fragments: list[bytes]
    bits: int              # exactly the bits of the fragments
    items: int             # queries or boxes in the message
    precision: str


@dataclass(frozen=True)
class Fused:
    boxes: np.ndarray      # (K, 7) ego frame
    scores: np.ndarray     # (K,)
    items_fused: int       # queries (or boxes) from CAVs that entered the fusion


NOTHING = Offered(fragments=[], bits=0, items=0, precision="fp32")
DEFAULT_MERGE_IOU = 0.5  # late_merged's IoU when CoCMT's NMS is plain NMS
# A detection is one query's box after NMS, so its own query's centre lies on it; a
# query within a metre of it is a duplicate NMS removed (cars are ~1.8 m wide).
COVER_M = 1.0


class Method(Protocol):
    name: str

    def offer(self, agent: AgentPerception, agent_id: int, frame: int, time_s: float,
              budget_bits: float, message_id: int) -> Offered: ...

    def fuse(self, frame: FramePerception, received: dict[int, list[wire.Received]]) -> Fused: ...


class NoFusion:
    name = "no_fusion"

    def __init__(self, range_m: float):
        self.range_m = range_m

    def offer(self, agent, agent_id, frame, time_s, budget_bits, message_id) -> Offered:
        return NOTHING

    def fuse(self, frame: FramePerception, received) -> Fused:
        ego = frame.agents[0]
        return Fused(ego.boxes, ego.box_scores, 0)


class LateFusion:
    """The paper's late fusion; with ``merge_iou`` its NMS merges duplicates instead; with
    ``compensate`` each received box moves to the ego's capture time at the velocity of
    its track over its sender's arrived messages (:mod:`cosim.sim.compensation`)."""

    def __init__(self, codec_cfg: CodecConfig, range_m: float, max_boxes: int = 256, *,
                 merge_iou: float | None = None, name: str = "late", compensate: bool = False):
        self.codec, self.range_m, self.max_boxes = codec_cfg, range_m, max_boxes
        self.merge_iou, self.name = merge_iou, name
        self.tracks = Tracks() if compensate else None

    @property
    def stateful(self) -> bool:
        """Whether what it makes of a frame depends on the frames before."""
        return self.tracks is not None

    def offer(self, agent: AgentPerception, agent_id: int, frame: int, time_s: float,
              budget_bits: float, message_id: int) -> Offered:
        n_max = min(len(agent.box_scores), self.max_boxes)
        parity = parity_of(self.codec, self.codec.layout)
        n, _, bits = wire.fit_k(budget_bits, n_max, kind="box", layout=self.codec.layout,
                                 mtu_bytes=self.codec.mtu_bytes, parity=parity)
        if bits == 0:
            return NOTHING
        packet = wire.BoxPacket(agent_id, frame, time_s, agent.pose_as_reported,
                                 agent.boxes[:n].astype(np.float32),
                                 agent.box_scores[:n].astype(np.float32))
        fragments = wire.fragment(packet, "fp32", mtu_bytes=self.codec.mtu_bytes,
                                   layout=self.codec.layout, message_id=message_id,
                                   parity=parity)
        return Offered(fragments, 8 * sum(map(len, fragments)), n, "fp32")

    def fuse(self, frame: FramePerception, received: dict[int, list[wire.Received]]) -> Fused:
        ego = frame.agents[0]
        messages, items = [], 0
        for slot in sorted(received):
            for r in received[slot]:
                if r.packet is None or not isinstance(r.packet, wire.BoxPacket):
                    continue
                to_ego = relative_pose(r.packet.pose, ego.pose_as_reported)
                boxes = r.packet.boxes.astype(np.float64)
                if self.tracks is not None:
                    station = frame.agents[slot].vehicle_id
                    speed = self.tracks.velocities(station, r.packet.timestamp_s,
                                                   transform_boxes(boxes, r.packet.pose))
                    boxes = compensated(boxes, r.packet.pose, speed,
                                        frame.time_s - r.packet.timestamp_s)
                messages.append(AgentDetections(boxes, r.packet.scores.astype(np.float64),
                                                to_ego))
                items += r.packet.k
        boxes, scores = late_fusion(ego.boxes, ego.box_scores, messages, range_m=self.range_m,
                                    merge_iou=self.merge_iou)
        return Fused(boxes, scores, items)


class CpmFusion(LateFusion):
    """Late fusion whose message is an ETSI CPM: as many boxes, best first, as the
    budget's CPM packets hold (at most 255 a segment, 8 segments); the ego fuses the
    boxes of every segment that arrived, as the standard quantised them."""

    def __init__(self, codec_cfg: CodecConfig, range_m: float, max_boxes: int = 256, *,
                 sensor: tuple[float, float, float] = (120.0, -25.0, 15.0)):
        super().__init__(codec_cfg, range_m, max_boxes, name="cpm")
        self.sensor = sensor    # LiDAR range (m), lowest and highest elevation (deg)

    def offer(self, agent: AgentPerception, agent_id: int, frame: int, time_s: float,
              budget_bits: float, message_id: int) -> Offered:
        n_max = min(len(agent.box_scores), self.max_boxes)
        n, bits = fit_cpm(budget_bits, n_max, self.codec.mtu_bytes)
        if bits == 0:
            return NOTHING
        fragments = cpm_packets(agent_id, frame, time_s, agent.pose_as_reported,
                                agent.boxes[:n], agent.box_scores[:n], message_id=message_id,
                                mtu_bytes=self.codec.mtu_bytes, sensor_range_m=self.sensor[0],
                                vertical_fov_deg=self.sensor[1:])
        return Offered(fragments, 8 * sum(map(len, fragments)), n, "fp32")


class CoCMTFusion:
    """CoCMT with a given packet layout; the ego fuses every query that arrived, each
    message with its age (the ego's capture time less the sender's), with ``fuser``'s
    fusion (``model``'s own by default; it must share ``model``'s detector)."""

    def __init__(self, model: CoCMT, codec_cfg: CodecConfig, *, layout: str, k_max: int,
                 name: str, range_m: float, fuser: CoCMT | None = None):
        self.model, self.codec, self.layout, self.name = model, codec_cfg, layout, name
        self.fuser = model if fuser is None else fuser
        self.k_max = min(k_max, model.config.fusion_queries)
        self.range_m = range_m

    def offer(self, agent: AgentPerception, agent_id: int, frame: int, time_s: float,
              budget_bits: float, message_id: int) -> Offered:
        width = agent.queries.shape[1]
        k_max = min(self.k_max, len(agent.scores))      # no more than the agent has
        parity = parity_of(self.codec, self.layout)
        fit = dict(precisions=self.codec.precisions, kind=self.codec.query_kind, width=width,
                   layout=self.layout, mtu_bytes=self.codec.mtu_bytes, parity=parity)
        ranks = None
        if self.codec.box_tail != "none":
            # the rank of the query that covers each detection; "all": none does
            ranks = (cover_rank(agent, k_max) if self.codec.box_tail == "uncovered"
                     else np.full(len(agent.boxes), k_max))
            k, precision, tail, bits = wire.fit_mixed(budget_bits, k_max, ranks, **fit)
        else:
            (k, precision, bits), tail = wire.fit_k(budget_bits, k_max, **fit), 0
        if bits == 0 or k + tail == 0:
            return NOTHING
        fragments = []
        if k:
            if self.codec.query_boxes:
                boxes = codes_to_boxes(torch.from_numpy(agent.codes[:k])).numpy()
            else:
                boxes = agent.centres[:k]                # the paper's message
            packet = wire.QueryPacket(agent_id, frame, time_s, agent.pose_as_reported,
                                       agent.queries[:k], boxes, agent.scores[:k], precision)
            fragments = wire.fragment(packet, precision, mtu_bytes=self.codec.mtu_bytes,
                                       layout=self.layout, message_id=message_id, parity=parity)
        if tail:        # the detections the k queries leave out, best-scored first
            order = np.flatnonzero(ranks >= k)[:tail]
            packet = wire.BoxPacket(agent_id, frame, time_s, agent.pose_as_reported,
                                     agent.boxes[order].astype(np.float32),
                                     agent.box_scores[order].astype(np.float32))
            fragments += wire.fragment(packet, "fp32", mtu_bytes=self.codec.mtu_bytes,
                                        layout=self.layout, message_id=tail_id(message_id),
                                        parity=parity)
        return Offered(fragments, 8 * sum(map(len, fragments)), k + tail, precision)

    @torch.inference_mode()
    def fuse(self, frame: FramePerception, received: dict[int, list[wire.Received]]) -> Fused:
        ego = frame.agents[0]
        n = self.model.config.fusion_queries
        own = QueryMessage(torch.from_numpy(ego.queries[:n]), torch.from_numpy(ego.centres[:n]),
                           torch.from_numpy(ego.scores[:n]), ego.pose_as_reported, agent_id=0,
                           frame=frame.frame, codes=torch.from_numpy(ego.codes[:n]))
        messages, tails, items = [], [], 0
        for agent_id in sorted(received):
            packets = [r.packet for r in received[agent_id]
                       if r.packet is not None and isinstance(r.packet, wire.QueryPacket)]
            tails += [boxes_left(r.packet, packets, ego.pose_as_reported)
                      for r in received[agent_id]
                      if r.packet is not None and isinstance(r.packet, wire.BoxPacket)]
            if not packets:
                continue
            p = packets[0]
            queries = np.concatenate([q.queries for q in packets]).astype(np.float32)
            boxes = torch.from_numpy(np.concatenate([q.boxes for q in packets]).astype(np.float32))
            scores = np.concatenate([q.scores for q in packets]).astype(np.float32)
            codes = boxes_to_codes(boxes) if boxes.shape[1] == 7 else None   # centres only: None
            messages.append(QueryMessage(torch.from_numpy(queries), boxes[:, :3].contiguous(),
                                         torch.from_numpy(scores), p.pose, agent_id=agent_id,
                                         frame=frame.frame, codes=codes,
                                         age_s=frame.time_s - p.timestamp_s))
            items += len(scores)
        # No message is dropped here: the ego fuses at most the scenario's max_agents - 1
        # senders (runner.fused_slots), within the model's (weights.check_fits); the
        # fusion refuses more.
        boxes, scores = self.fuser.boxes(self.fuser.fuse(own, messages))
        if tails:       # a mixed message's boxes fill what the fusion lacks
            boxes, scores = fill_gaps(boxes, scores, tails, range_m=self.range_m)
            items += sum(len(t.scores) for t in tails)
        return Fused(boxes, scores, items)


class MapFusionMethod:
    """A feature-map baseline: ``sparse`` False sends the whole map (attfuse), True the
    sender's likeliest cells within the budget (where2comm); ``ratio`` compresses each
    cell by ``maps``' learned compressor; ``precision`` is how the cells travel."""

    def __init__(self, maps: CoCMT, codec_cfg: CodecConfig, *, name: str, sparse: bool,
                 ratio: int | None, precision: str):
        self.model, self.codec, self.name = maps, codec_cfg, name
        self.sparse, self.precision = sparse, precision
        self.compressor = None if ratio is None else maps.maps.compressor(ratio)
        self.range_m = maps.config.range_xy_m

    def _device(self):
        return self.model.detector.token_xy.device

    @torch.inference_mode()
    def cells(self, agent: AgentPerception) -> tuple[np.ndarray, np.ndarray, int]:
        """(S*S, C) the agent's map as sent (compressed where the method does), cell rows
        row-major; (S*S,) the cells best first by its centre heatmap; S."""
        if agent.bev is None or agent.heat is None:
            raise ValueError(f"{self.name} needs every agent's BEV map: Perception(maps=True)")
        bev = torch.from_numpy(agent.bev)
        if self.compressor is not None:
            bev = self.compressor.encode(bev[None].to(self._device()))[0].cpu()
        side = bev.shape[-1]
        order = np.argsort(-agent.heat.reshape(-1), kind="stable")
        return bev.reshape(bev.shape[0], -1).T.contiguous().numpy(), order, side

    def offer(self, agent: AgentPerception, agent_id: int, frame: int, time_s: float,
              budget_bits: float, message_id: int) -> Offered:
        cells, order, side = self.cells(agent)
        n, mtu = len(order), self.codec.mtu_bytes
        if self.sparse:
            n, _ = fit_cells(budget_bits, n, cells.shape[1], self.precision, mtu)
        if n == 0:
            return NOTHING
        fragments = map_packets(agent_id, frame, time_s, agent.pose_as_reported, cells[order[:n]],
                                order[:n], side=side, cell_m=2 * self.range_m / side,
                                precision=self.precision, message_id=message_id, mtu_bytes=mtu)
        return Offered(fragments, 8 * sum(map(len, fragments)), n, self.precision)

    @torch.inference_mode()
    def fuse(self, frame: FramePerception, received: dict[int, list[wire.Received]]) -> Fused:
        ego = frame.agents[0]
        if ego.bev is None or frame.ego_points is None:
            raise ValueError(f"{self.name} needs the ego's BEV map and points: Perception(maps=True)")
        device = self._device()
        own = torch.from_numpy(ego.bev).to(device)
        channels, side = own.shape[0], own.shape[-1]
        sent = channels if self.compressor is None else channels // self.compressor.ratio
        maps, held, transforms, items = [own], [torch.ones(side, side, dtype=torch.bool)], [np.eye(4)], 0
        for slot in sorted(received):
            for r in received[slot]:
                p = r.packet
                if not isinstance(p, MapPacket) or p.side != side or p.channels != sent:
                    continue
                grid = torch.zeros(side * side, sent)
                grid[torch.from_numpy(p.indices)] = torch.from_numpy(p.features)
                m = grid.T.reshape(sent, side, side).to(device)
                if self.compressor is not None:
                    m = self.compressor.decode(m[None])[0]
                mask = torch.zeros(side * side, dtype=torch.bool)
                mask[torch.from_numpy(p.indices)] = True
                maps.append(m)
                held.append(mask.view(side, side))
                transforms.append(map_transform(p.pose, ego.pose_as_reported))
                items += p.k
        points = torch.from_numpy(frame.ego_points).to(device)
        out = self.model.maps(torch.stack(maps)[None], torch.stack(held)[None].to(device),
                              torch.as_tensor(np.stack(transforms), dtype=torch.float32,
                                              device=device)[None],
                              points, torch.zeros(len(points), dtype=torch.long, device=device))
        out = dataclasses.replace(out, **{k: v.cpu() for k, v in vars(out).items()
                                          if torch.is_tensor(v)})
        boxes, scores = self.model.single_boxes(out, 0)
        return Fused(boxes, scores, items)


def parity_of(codec: CodecConfig, layout: str) -> float:
    """The erasure code's parity for a message in ``layout``: whole messages only."""
    return codec.parity if layout == "whole_message" else 0.0


def cover_rank(agent: AgentPerception, k_max: int) -> np.ndarray:
    """(n,) for each of the agent's detections, the rank of the first of its top-``k_max``
    queries whose box centre lies within ``COVER_M`` of the detection's (k_max where none
    does): a message of k queries covers the detections ranked below k."""
    if len(agent.boxes) == 0:
        return np.zeros(0, np.int64)
    centres = codes_to_boxes(torch.from_numpy(agent.codes[:k_max])).numpy()
    near = covers(agent.boxes, centres)
    return np.where(near.any(axis=1), near.argmax(axis=1), k_max)


def covers(boxes: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """(n, m) True where query box or centre j (``queries`` (m, >= 2)) lies within
    ``COVER_M`` of detection i (``boxes`` (n, >= 2)), in the BEV of one frame."""
    return np.linalg.norm(boxes[:, None, :2] - queries[None, :, :2], axis=2) < COVER_M


def boxes_left(tail: wire.BoxPacket, queries: list[wire.QueryPacket],
               ego_pose: np.ndarray) -> AgentDetections:
    """A sender's boxes less those one of its arrived queries covers (within COVER_M,
    both in the sender's frame), for the ego to fuse as late fusion does."""
    boxes, scores = tail.boxes.astype(np.float64), tail.scores.astype(np.float64)
    if queries and len(boxes):
        keep = ~covers(boxes, np.concatenate([q.boxes for q in queries]).astype(np.float64)
                       ).any(axis=1)
        boxes, scores = boxes[keep], scores[keep]
    return AgentDetections(boxes, scores, relative_pose(tail.pose, ego_pose))


def tail_id(message_id: int) -> int:
    """The message id of a mixed message's box part: bit 15 flipped, so it differs from
    its query part's id also modulo 65,536 (what a compact fragment carries)."""
    return message_id ^ 0x8000


def without_own_box(fused: Fused, frame: FramePerception) -> Fused:
    """The ego's report: ``fused`` less the boxes on its own footprint, which CAVs that
    see the ego send back to it (``evaluation.drop_self``)."""
    boxes, scores = drop_own_box(fused.boxes, fused.scores, frame.own_box)
    return Fused(boxes, scores, fused.items_fused)


def lidar_sensor(lidar) -> tuple[float, float, float]:
    """A scenario's ``lidar`` section as ``build_methods``' ``sensor``."""
    return (lidar.range_m, math.degrees(lidar.fov_down_rad), math.degrees(lidar.fov_up_rad))


def build_methods(names: tuple[str, ...], model: CoCMT, codec_cfg: CodecConfig, *, k_max: int,
                  range_m: float, compensated: CoCMT | None = None, maps: CoCMT | None = None,
                  sensor: tuple[float, float, float] = (120.0, -25.0, 15.0)) -> list[Method]:
    """The methods of a run, in the order given; ConfigError when the scenario's MTU
    cannot carry one of the model's queries. ``cocmt_compensated`` fuses with
    ``compensated`` (``weights.load_compensated``), the map methods with ``maps``
    (``weights.load_maps``), which they need; ``cpm`` describes ``sensor`` (LiDAR
    range in m, lowest and highest elevation in deg) in its CPMs."""
    wire.check_codec(codec_cfg, width=model.config.width)
    makers = {
        "no_fusion": lambda: NoFusion(range_m),
        "late": lambda: LateFusion(codec_cfg, range_m),
        "late_merged": lambda: LateFusion(codec_cfg, range_m, name="late_merged",
                                          merge_iou=model.config.merge_iou or DEFAULT_MERGE_IOU),
        "late_compensated": lambda: LateFusion(codec_cfg, range_m, name="late_compensated",
                                               compensate=True),
        "cpm": lambda: CpmFusion(codec_cfg, range_m, sensor=sensor),
        "cocmt": lambda: CoCMTFusion(model, codec_cfg, layout=codec_cfg.layout, k_max=k_max,
                                     name="cocmt", range_m=range_m),
        "cocmt_whole": lambda: CoCMTFusion(model, codec_cfg, layout="whole_message", k_max=k_max,
                                           name="cocmt_whole", range_m=range_m),
        "cocmt_compensated": lambda: CoCMTFusion(model, codec_cfg, layout=codec_cfg.layout,
                                                 k_max=k_max, name="cocmt_compensated",
                                                 range_m=range_m, fuser=compensated),
    }
    if "cocmt_compensated" in names and compensated is None:
        raise ValueError("cocmt_compensated needs the compensated model (weights.load_compensated)")
    for name in names:
        parsed = map_method(name)
        if parsed is None:
            continue
        if maps is None:
            raise ValueError(f"{name} needs the map fusion model (weights.load_maps)")
        kind, ratio, precision = parsed
        makers[name] = (lambda name=name, kind=kind, ratio=ratio, precision=precision:
                        MapFusionMethod(maps, codec_cfg, name=name, sparse=kind == "where2comm",
                                        ratio=ratio, precision=precision))
    return [makers[n]() for n in names]
