"""One CAV slot in its own process: sensing, stage 1 and sending, through Zenoh only.

The process runs its own copy of the scenario's SUMO simulation (a run is a pure
function of scenario and seed, so every process sees the same world), scans every
agent for the ground truth, runs stage 1 for its slot alone, and publishes every
method's offered fragments on its own key, with a note of what the message holds on
the end-of-frame marker. The ego applies the channel to what arrived
(:class:`cosim.sim.exchange.AgentProcesses`). ``cosim run --agents spawn`` starts one per slot on this machine;
``cosim agent`` joins a run hosted elsewhere (``--agents external``).
"""

from __future__ import annotations

import logging
import multiprocessing
import os

from cocmt.model import CoCMT
from cosim.core.config import Scenario
from cosim.link.channel import build_medium
from cosim.link.sizing import build_sizing
from cosim.link.transport import AgentLink, LinkSpec, transport_frame
from cosim.scene.localisation import localise
from cosim.scene.perception import Perception
from cosim.sim.exchange import (AGENT_WAIT_S, message_id, offer_note, read_medium_report,
                                vehicle_number)
from cosim.sim.methods import build_methods, lidar_sensor
from cosim.sim.weights import method_models, uses_maps

log = logging.getLogger(__name__)


def serve(scenario: Scenario, slot: int, spec: LinkSpec, *, seed: int, frames: int,
          budget_bits: float, model: CoCMT) -> int:
    """Publish slot ``slot``'s messages for every frame, method and budget of the run's
    ladder (``budget_bits`` its top); returns the frames sent.

    Under adaptive sizing the slot sizes each message as the ego's process would: its
    policy reads the ego's report of the previous frame's medium first (what the
    station sensed), also in frames where no CAV holds the slot, so its state follows
    the ego's frame by frame.
    """
    methods = build_methods(scenario.run.methods, model, scenario.channel.codec,
                            k_max=scenario.model.k_max, range_m=scenario.evaluation.range_m,
                            **method_models(scenario, model), sensor=lidar_sensor(scenario.lidar))
    perception = Perception(scenario, model, seed=seed, checkpoint_hash="-", use_cache=False,
                            stage1_slots={slot}, maps=uses_maps(scenario.run.methods))
    variants = [(b, m) for b in scenario.run.ladder_bits(budget_bits) for m in methods]
    medium = build_medium(scenario.channel)
    sizings = [build_sizing(scenario.channel, medium, scenario.dt_s) for _ in variants]
    adaptive = scenario.channel.sizing.policy != "fixed"
    wait_s = max(spec.receiver_timeout_s, AGENT_WAIT_S)
    sent, previous = 0, None
    with AgentLink(spec) as link:
        reports = link.medium() if adaptive else None       # subscribed before any send
        with link.publisher(slot) as sender:
            sender.wait_for_receiver()
            for fp in perception.frames(frames):
                fp = localise(fp, scenario.agents.pose_noise, seed)
                stations = {s: vehicle_number(fp.agents[s].vehicle_id)
                            for s in range(1, len(fp.agents))}
                for vi, (budget, method) in enumerate(variants):   # the ego's order
                    frame = transport_frame(fp.frame, vi, len(variants))
                    if reports is not None and previous is not None:
                        cbr, held = read_medium_report(reports.wait(
                            transport_frame(previous, vi, len(variants)), wait_s))
                        sizings[vi].observe(cbr=cbr, senders=held)
                    if slot < len(fp.agents):   # else no CAV holds this slot now: close the frame
                        allowed = sizings[vi].budget_bits(stations[slot], budget,
                                                          neighbours=len(stations))
                        agent = fp.agents[slot]
                        offer = method.offer(agent, slot, fp.frame, agent.captured(fp.time_s),
                                             allowed, message_id=message_id(frame))
                        sender.send(frame, offer.fragments, note=offer_note(offer))
                    else:
                        sender.send(frame, [])
                previous = fp.frame
                sent += 1
    log.info("slot %d sent %d frames", slot, sent)
    return sent


def spawn(scenario: Scenario, slots: list[int], spec: LinkSpec, *, seed: int, frames: int,
          budget_bits: float, model: CoCMT) -> list[multiprocessing.Process]:
    """One process per slot (spawn: Zenoh does not survive fork)."""
    context = multiprocessing.get_context("spawn")
    processes = []
    for slot in slots:
        p = context.Process(target=_entry, name=f"cosim-agent-{slot}", daemon=True,
                            args=(scenario, slot, spec, seed, frames, budget_bits, model,
                                  os.getpid()))
        p.start()
        processes.append(p)
    return processes


def _entry(scenario, slot, spec, seed, frames, budget_bits, model, parent: int) -> None:
    import torch

    from cosim.core.runtime import end_with_parent, flush_denormals

    end_with_parent(parent)       # a run killed outright takes its agents with it
    flush_denormals()
    torch.set_num_threads(1)  # L-1 of these share the machine with the ego
    serve(scenario, slot, spec, seed=seed, frames=frames, budget_bits=budget_bits, model=model)
