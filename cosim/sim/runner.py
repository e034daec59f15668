"""The frame loop: perception -> per-method packets -> channel -> Zenoh -> fusion -> AP.

Per frame, every method is run on the same perception and the same channel
realisation (the channel's streams are keyed by seed, frame and link only). The
CAV slots of the frame (nearest CAV first; every CAV within communication range, or
only the L-1 the ego can fuse: ``agents.senders``) are the transport's agents: each
publishes its fragments and an end-of-frame marker on its own Zenoh key (in this
process or in its own, :mod:`cosim.sim.exchange`), and all of them load the medium.
The ego decodes exactly what the channel delivered of what it collected from the
session, and fuses the messages of at most L-1 senders (``agents.fuse``). Results tables hold
only sim-time quantities, so one seed gives identical tables; wall-clock stage
times go to a table of their own.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from cocmt.evaluate import APAccumulator, match_frame
from cocmt.model import CoCMT
from cosim import wire
from cosim.link.backlog import Backlog
from cosim.link.channel import Fate, build_channel
from cosim.link.sizing import build_sizing
from cosim.core.config import Scenario, to_dict
from cosim.core.errors import PacketError
from cosim.core.files import writable_directory, write_text
from cosim.sim.methods import Fused, Method, build_methods, lidar_sensor, without_own_box
from cosim.sim.weights import check_fits, load_model, method_models, uses_maps
from cosim.scene.capture import oldest_s
from cosim.scene.localisation import localise
from cosim.scene.perception import FramePerception, Perception
from cosim.sim.agent import spawn
from cosim.sim.exchange import (NO_OFFER, AgentProcesses, Exchange, InProcess, Traffic,
                                medium_report, vehicle_number)
from cosim.link.transport import build_bus, transport_frame

log = logging.getLogger(__name__)

STAGES = ("sumo_s", "lidar_s", "camera_s", "stage1_s", "cache_s", "codec_s", "channel_s",
          "zenoh_s", "fusion_s", "scoring_s")   # camera_s: camera agents' renders (0 without)


@dataclass(frozen=True)
class RunResult:
    directory: Path
    summary: dict
    frames: pd.DataFrame      # one row per (frame, method): deterministic
    links: pd.DataFrame       # one row per (frame, method, CAV slot): deterministic
    timings: pd.DataFrame     # one row per frame: wall-clock seconds per stage
    bev: dict                 # the frame kept for the bird's-eye plot
    accumulators: dict        # method name -> APAccumulator at the top budget: runs over
                              # several seeds pool these
    ladder: dict              # budget bits -> method name -> APAccumulator, every budget


def run(scenario: Scenario, *, out: Path, budget_bits: float | None = None,
        frames: int | None = None, seed: int | None = None, model: CoCMT | None = None,
        checkpoint_hash: str | None = None, progress: bool = False,
        use_cache: bool = True, agents: str = "inline",
        invocation: dict | None = None, figures: bool = True) -> RunResult:
    """Simulate, communicate, fuse and score; writes the run directory ``out``.

    ``agents``: ``"inline"`` simulates the CAVs in this process; ``"spawn"`` starts one
    ``cosim agent`` process per CAV slot; ``"external"`` waits for agents started
    elsewhere (``cosim agent``) on the scenario's transport endpoints. ``invocation``
    (e.g. the command's ``--set`` overrides) is recorded in ``config.yaml`` beside the
    seed, budget, frames and agents mode that ran. ``out`` is checked (created and
    written to) before any frame is computed. ``figures``: the run's PNG figures too.
    """
    if agents not in ("inline", "spawn", "external"):
        raise ValueError(f"agents must be inline, spawn or external, got {agents!r}")
    writable_directory(Path(out))
    seed = scenario.seed if seed is None else seed
    budget = scenario.run.budget_bits if budget_bits is None else budget_bits
    count = scenario.run.frames if frames is None else frames
    if model is None:
        model, checkpoint_hash = load_model(scenario)
    else:
        check_fits(scenario, model.config)
    range_m = scenario.evaluation.range_m
    others = method_models(scenario, model)
    methods = build_methods(scenario.run.methods, model, scenario.channel.codec,
                            k_max=scenario.model.k_max, range_m=range_m, **others,
                            sensor=lidar_sensor(scenario.lidar))
    perception = Perception(scenario, model, seed=seed, checkpoint_hash=checkpoint_hash or "none",
                            use_cache=use_cache,
                            stage1_slots=None if agents == "inline" else {0},
                            maps=uses_maps(scenario.run.methods))
    channel = build_channel(scenario.channel, seed, scenario.channel_environment, scenario.dt_s)
    thresholds = scenario.evaluation.iou_thresholds
    budgets = scenario.run.ladder_bits(budget)
    # the agents' order too; a method whose fusion keeps state across frames gets an
    # instance per budget, so that each rung's state sees that rung's messages alone
    rungs = {b: methods if not any(_stateful(m) for m in methods) or b == budgets[-1]
             else build_methods(scenario.run.methods, model, scenario.channel.codec,
                                k_max=scenario.model.k_max, range_m=range_m, **others,
                                sensor=lidar_sensor(scenario.lidar))
             for b in budgets}
    variants = [(b, m) for b in budgets for m in rungs[b]]
    ladder = {b: {m.name: APAccumulator(thresholds) for m in methods} for b in budgets}
    sizings = [build_sizing(scenario.channel, channel.medium, scenario.dt_s) for _ in variants]
    queue = scenario.channel.queue
    backlogs = [Backlog(queue.policy, queue.limit, scenario.dt_s) for _ in variants]
    reports = agents != "inline" and scenario.channel.sizing.policy != "fixed"
    frame_rows, link_rows, timing_rows = [], [], []
    bev: dict = {}
    slots = list(range(1, scenario.agents.cav_slots + 1))
    max_age = oldest_s(scenario.agents, scenario.dt_s)
    bar = _progress(count, progress)
    processes = []
    with build_bus(scenario.transport) as bus:
        exchange: Exchange
        if agents == "inline":
            exchange = InProcess(bus, slots, channel, scenario.channel.background)
        else:
            exchange = AgentProcesses(bus, slots, channel, scenario.channel.background)
            if agents == "spawn":
                processes = spawn(scenario, slots, bus.spec, seed=seed, frames=count,
                                  budget_bits=budget, model=model)
            alive = bus.receiver.wait_alive(slots, scenario.transport.sender_timeout_s + 60.0)
            if alive != set(slots):
                log.warning("agents %s did not join", sorted(set(slots) - alive))
        try:
            for fp in perception.frames(count):
                fp = localise(fp, scenario.agents.pose_noise, seed)
                timings = {k: 0.0 for k in STAGES}
                timings.update(fp.timings_s)
                fused_boxes, seen = {}, {}
                stations = {slot: vehicle_number(fp.agents[slot].vehicle_id)
                            for slot in range(1, len(fp.agents))}
                for vi, (b, method) in enumerate(variants):
                    sizing = sizings[vi]
                    allowed = {slot: sizing.budget_bits(station, b, neighbours=len(stations))
                               for slot, station in stations.items()}
                    traffic = exchange(fp, method, allowed,
                                       transport_frame(fp.frame, vi, len(variants)), timings,
                                       backlogs[vi])
                    held = _air_held(traffic, stations, channel.medium)
                    sizing.observe(cbr=traffic.cbr, senders=held)
                    if reports:     # agent processes size their next message from it
                        bus.medium().put(transport_frame(fp.frame, vi, len(variants)),
                                         medium_report(traffic.cbr, held))
                    # A message that fits a lower budget whole is the same at a higher one:
                    # the same offers meet the same channel, so what the ego makes of them
                    # is what it made before (the channel is a pure function of the offers);
                    # a stateful method fuses every rung itself.
                    key = _signature(traffic)
                    if (method.name in seen and seen[method.name][0] == key
                            and not _stateful(method)):
                        _, fused, match, rows = seen[method.name]
                    else:
                        fused, rows = _one_method(fp, method, traffic, timings,
                                                  mtu_bytes=scenario.channel.codec.mtu_bytes,
                                                  fuse=scenario.agents.fuse,
                                                  fusable=scenario.agents.max_agents - 1,
                                                  max_age_s=max_age)
                        if scenario.evaluation.drop_self:
                            fused = without_own_box(fused, fp)
                        t0 = time.perf_counter()
                        match = match_frame(fused.boxes, fused.scores, fp.gt_boxes, thresholds)
                        timings["scoring_s"] += time.perf_counter() - t0
                        seen[method.name] = (key, fused, match, rows)
                    ladder[b][method.name].add_match(match)
                    frame_rows.append({"frame": fp.frame, "time_s": fp.time_s, "method": method.name,
                                       "agents": len(fp.agents), "budget_bits": b,
                                       **_frame_totals(rows), "cbr": round(traffic.cbr, 9),
                                       "beacons": traffic.background_frames,
                                       "queries_fused": fused.items_fused,
                                       "detections": len(fused.scores), "gt": len(fp.gt_boxes),
                                       "gt_only_cav": int(fp.gt_only_cav.sum()),
                                       **{f"tp{int(t * 100)}": int(match.tp[t].sum()) for t in thresholds}})
                    link_rows += [{**r, "budget_bits": b} for r in rows]
                    if b == budget:
                        fused_boxes[method.name] = (fused.boxes, fused.scores)
                if not bev or int(fp.gt_only_cav.sum()) > bev["gt_only_cav"]:
                    bev = {"frame": fp.frame, "gt_only_cav": int(fp.gt_only_cav.sum()),
                           "gt_boxes": fp.gt_boxes, "detections": fused_boxes,
                           "agents": [a.pose for a in fp.agents],
                           "buildings": fp.building_boxes}
                timing_rows.append({"frame": fp.frame, **timings})
                bar.update(1)
        finally:
            _stop(processes)
    bar.close()
    frames_df, links_df = pd.DataFrame(frame_rows), pd.DataFrame(link_rows)
    summary = _summary(scenario, seed, budget, methods, ladder, frames_df, links_df, perception)
    result = RunResult(Path(out), summary, frames_df, links_df, pd.DataFrame(timing_rows), bev,
                       ladder[budget], ladder)
    ran = dataclasses.replace(scenario, seed=seed,
                              run=dataclasses.replace(scenario.run, budget_bits=budget, frames=count))
    write_run(result, ran, {"seed": seed, "budget_bits": budget, "frames": count,
                            "agents": agents, **(invocation or {})}, figures=figures)
    return result


def _stateful(method: Method) -> bool:
    return getattr(method, "stateful", False)


def fused_slots(received: dict[int, list[wire.Received]], slots: int, fusable: int,
                policy: str) -> list[int]:
    """The CAV slots (1..``slots``, nearest first) whose messages the ego fuses, at most
    ``fusable``: the nearest senders that something decodable arrived from
    (``nearest_received``), or the nearest senders, whatever arrived (``nearest``)."""
    if policy == "nearest":
        return list(range(1, min(slots, fusable) + 1))
    heard = [s for s in range(1, slots + 1)
             if any(r.packet is not None for r in received.get(s, ()))]
    return heard[:fusable]


def _one_method(fp: FramePerception, method: Method, traffic: Traffic, timings: dict, *,
                mtu_bytes: int = wire.DEFAULT_MTU_BYTES, fuse: str = "nearest_received",
                fusable: int = 15, max_age_s: float = 0.0) -> tuple[Fused, list[dict]]:
    """One method on one frame: decode what arrived (once), fuse the messages of the
    senders :func:`fused_slots` picks, and the links' rows. A fragment longer than the
    MTU, or of another frame, or captured after the frame or more than ``max_age_s``
    before it, counts as malformed."""
    offered, fates, arrived = traffic.offered, traffic.fates, traffic.arrived
    t0 = time.perf_counter()
    # one reassembler per transport frame: it holds one message per sender, so message
    # ids never repeat within its lifetime (cosim.wire.format, "Message ids")
    reassembler = wire.Reassembler(mtu_bytes=mtu_bytes,
                                   expect=wire.Expected(fp.frame, fp.time_s, max_age_s=max_age_s))
    malformed = defaultdict(int)
    for slot, fragments in arrived.items():
        for data in fragments:
            try:
                reassembler.add(data, slot)
            except PacketError:
                malformed[slot] += 1
    received: dict[int, list[wire.Received]] = defaultdict(list)
    for r in reassembler.finish():
        received[r.sender].append(r)
        malformed[r.sender] += r.rejected      # headers passed, values did not
    timings["codec_s"] += time.perf_counter() - t0

    chosen = fused_slots(received, len(fp.agents) - 1, fusable, fuse)
    t0 = time.perf_counter()
    fused = method.fuse(fp, {s: received[s] for s in chosen if s in received})
    timings["fusion_s"] += time.perf_counter() - t0

    rows = []
    for slot in range(1, len(fp.agents)):
        missing = slot not in offered
        fate = fates.get(slot)
        ok = fate.fate == Fate.DELIVERED if fate is not None else np.zeros(0, bool)
        latency = (fate.arrival_s[ok] - fp.time_s) * 1e3 if ok.any() else np.array([np.nan])
        held = sum(len(r.indices) for r in received.get(slot, []) if r.packet is not None)
        n_items, precision = traffic.items.get(slot, NO_OFFER)
        fragments = offered.get(slot, [])
        rows.append({"frame": fp.frame, "method": method.name, "budget_bits": np.nan, "slot": slot,
                     "vehicle": fp.agents[slot].vehicle_id, "sensor": fp.agents[slot].modality,
                     "distance_m": round(fate.link.distance_m, 6) if fate else np.nan,
                     "condition": fate.link.condition if fate else "",
                     "items": n_items, "precision": precision,
                     "bits_sent": 8 * sum(map(len, fragments)), "fragments": len(fragments),
                     "lost": int((fate.fate == Fate.LOST).sum()) if fate else 0,
                     "collided": int(fate.collided.sum()) if fate else 0,
                     "late": int((fate.fate == Fate.LATE).sum()) if fate else 0,
                     "queued": traffic.queued.get(slot, (0, 0))[0],
                     "queue_dropped": traffic.queued.get(slot, (0, 0))[1],
                     "bits_delivered": 8 * sum(map(len, arrived.get(slot, ()))),
                     "malformed": malformed.get(slot, 0), "items_held": held,
                     "latency_ms": float(np.mean(latency)),
                     # how long before the ego's capture the sender captured: the age of
                     # what its message describes is this plus the latency
                     "capture_age_ms": round((fp.time_s - fp.agents[slot].captured(fp.time_s))
                                             * 1e3, 6),
                     "missing": missing,
                     "fused": slot in chosen,
                     "cbr": round(traffic.cbr, 9)})   # every station senses the same
    return fused, rows


def _stop(processes) -> None:
    """Agents end after their last frame; one that hangs is ended by its PID."""
    for p in processes:
        p.join(timeout=30)
        if p.is_alive():
            p.kill()
            p.join(timeout=5)


def _frame_totals(rows: list[dict]) -> dict:
    latencies = [r["latency_ms"] for r in rows if not np.isnan(r["latency_ms"])]
    totals = {k: int(sum(r[k] for r in rows))
              for k in ("bits_sent", "bits_delivered", "fragments", "lost", "late")}
    return {"cavs": len(rows), **totals,
            "latency_ms": float(np.mean(latencies)) if latencies else np.nan}


def _summary(scenario: Scenario, seed: int, budget: float, methods: list[Method],
             ladder: dict, frames: pd.DataFrame, links: pd.DataFrame,
             perception: Perception) -> dict:
    """``methods``: the figures at the top budget; ``ladder``: at every budget, ascending."""
    points = []
    for b, accumulators in ladder.items():
        at_b = {m.name: _method_summary(accumulators[m.name],
                                        _rows(links, m.name, b), _rows(frames, m.name, b))
                for m in methods}
        points.append({"budget_bits": b, "methods": at_b})
    return {"scenario": scenario.name, "seed": seed, "budget_bits": budget,
            "frames": int(frames.frame.nunique()) if len(frames) else 0,
            "perception_cache_hits": perception.cache_hits, "methods": points[-1]["methods"],
            "ladder": points}


def _rows(table: pd.DataFrame, method: str, budget: float) -> pd.DataFrame:
    if not len(table):
        return table
    return table[(table.method == method) & (table.budget_bits == budget)]


def _method_summary(accumulator: APAccumulator, links: pd.DataFrame,
                    frames: pd.DataFrame) -> dict:
    ap = accumulator.ap()
    messages = links[links.fragments > 0] if len(links) else links
    sent = int(links.fragments.sum()) if len(links) else 0
    return {
        **{f"ap{int(t * 100)}": ap[t] for t in ap},
        "mb_sent_per_message": float(messages.bits_sent.mean() / 1e6) if len(messages) else 0.0,
        "mb_delivered_per_message":
            float(messages.bits_delivered.mean() / 1e6) if len(messages) else 0.0,
        "items_per_message": float(messages["items"].mean()) if len(messages) else 0.0,
        "loss_share": float(links.lost.sum() / sent) if sent else 0.0,
        "collision_share": float(links.collided.sum() / sent) if sent else 0.0,
        "late_share": float(links.late.sum() / sent) if sent else 0.0,
        "queries_fused_per_frame": float(frames.queries_fused.mean()) if len(frames) else 0.0,
        "cbr": float(frames.cbr.mean()) if len(frames) else 0.0,
    }


def _air_held(traffic: Traffic, stations: dict[int, int], medium) -> dict[int, float]:
    """Seconds of air each sending CAV's message held, by station: what its neighbours
    heard of it."""
    return {stations[slot]: float(medium.airtime_s(8.0 * np.array([len(f) for f in parts])).sum())
            for slot, parts in traffic.offered.items() if parts}


def _signature(traffic: Traffic) -> tuple:
    """What decides the ego's result and the links' rows for one method: per sender, the
    message (items, precision, fragment sizes) and every fragment's fate; the frame's
    CBR and queues. Two variants' bytes of one message differ only in the message id,
    which no fusion reads, so equal signatures give equal results."""
    return (tuple(sorted((s, traffic.items.get(s), tuple(map(len, f)))
                         for s, f in traffic.offered.items())),
            tuple(sorted((s, o.fate.tobytes(), o.arrival_s.tobytes(), o.collided.tobytes())
                         for s, o in traffic.fates.items())),
            tuple(sorted(traffic.queued.items())), traffic.cbr)


def write_run(result: RunResult, scenario: Scenario, invocation: dict | None = None,
              figures: bool = True) -> None:
    """The run directory, every file written atomically.

    ``config.yaml`` holds ``scenario`` as it ran (seed, budget and frames included, SI
    units) and, under ``invocation``, how it was asked for (``--set`` overrides, agents).
    """
    out = result.directory
    out.mkdir(parents=True, exist_ok=True)
    record = {**to_dict(scenario), "invocation": dict(invocation or {})}
    write_text(out / "config.yaml", yaml.safe_dump(record, sort_keys=False))
    write_text(out / "frames.csv", result.frames.to_csv(index=False))
    write_text(out / "links.csv", result.links.to_csv(index=False))
    write_text(out / "timings.csv", result.timings.to_csv(index=False))
    write_text(out / "summary.json", json.dumps(result.summary, indent=2, allow_nan=True))
    if figures:  # matplotlib is imported only then (a second a process)
        from cosim.sim.plots import plot_run

        plot_run(result, scenario)


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="frame", disable=not enabled, desc="run")
