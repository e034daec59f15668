"""Capture times: the scene between SUMO steps, each LiDAR's phase, and what a CAV that
captured earlier senses and reports."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cocmt.config import ModelConfig
from cocmt.model import build_model
from cosim.core.config import AgentsConfig, load_scenario
from cosim.scene import lidar
from cosim.scene.capture import ABSENT_Z_M, boxes_at, capture_offsets, oldest_s
from cosim.scene.perception import Perception, perception_key
from cosim.scene.traffic import Traffic
from cosim.scene.world import WorldState

SCENARIO = Path(__file__).resolve().parents[3] / "scenarios" / "intersection.yaml"


def world(history, now_ids, now_boxes, time_s=0.3) -> WorldState:
    boxes = np.asarray(now_boxes, float)
    return WorldState(frame=3, time_s=time_s, vehicle_ids=tuple(now_ids),
                      vehicle_classes=("car",) * len(now_ids), vehicle_boxes=boxes,
                      speeds_mps=np.zeros(len(now_ids)), is_cav=np.ones(len(now_ids), bool),
                      building_boxes=np.zeros((0, 7)), ego=0, cavs=tuple(range(1, len(now_ids))),
                      history=tuple(history))


def car(x, y, yaw):
    return [x, y, 0.75, 4.5, 1.8, 1.5, yaw]


def test_the_scene_between_two_steps_is_their_interpolation():
    a = ("a", "b")
    steps = [(0.1, a, np.array([car(0, 0, 0.0), car(10, 0, 3.1)])),
             (0.2, a, np.array([car(1, 0, 0.2), car(10, 1, -3.1)]))]
    w = world(steps, a, [car(2, 0, 0.4), car(10, 2, -3.0)])
    mid = boxes_at(w, 0.15)
    assert mid[0] == pytest.approx(car(0.5, 0, 0.1))
    # the heading turns the short way across +-pi: 3.1 -> -3.1 passes through pi
    assert mid[1][:2] == pytest.approx([10, 0.5])
    assert abs(abs(mid[1][6]) - math.pi) < 1e-9
    assert boxes_at(w, 0.2) == pytest.approx(steps[1][2])          # on a step: the step
    assert boxes_at(w, 0.3) == pytest.approx(w.vehicle_boxes)      # the frame's time
    assert boxes_at(w, 0.25)[0] == pytest.approx(car(1.5, 0, 0.3))
    assert boxes_at(w, 0.0) == pytest.approx(steps[0][2])          # before the history


def test_a_vehicle_that_entered_between_steps_joins_the_sweep_from_their_midpoint():
    steps = [(0.2, ("a",), np.array([car(0, 0, 0.0)]))]
    w = world(steps, ("a", "new"), [car(1, 0, 0.0), car(30, 0, 0.0)])
    assert boxes_at(w, 0.22)[1][2] == ABSENT_Z_M                   # not there yet: no hits
    assert boxes_at(w, 0.28)[1] == pytest.approx(car(30, 0, 0.0))
    assert boxes_at(w, 0.22)[0] == pytest.approx(car(0.2, 0, 0.0))


def test_capture_offsets_follow_the_age_and_each_lidars_phase():
    w = world([], ("ego", "c1", "c2", "c3"), [car(i, 0, 0) for i in range(4)])
    aligned = capture_offsets(w, AgentsConfig(age_s=0.2), seed=5, period_s=0.1)
    assert aligned == pytest.approx([0.0, 0.2, 0.2, 0.2])
    phased = capture_offsets(w, AgentsConfig(sync="random_phase", age_s=0.05), 5, 0.1)
    assert phased[0] == 0.0 and ((0.05 <= phased[1:]) & (phased[1:] < 0.15)).all()
    assert len(set(np.round(phased[1:], 9))) == 3                   # a phase per vehicle
    assert phased == pytest.approx(capture_offsets(w, AgentsConfig(sync="random_phase",
                                                                   age_s=0.05), 5, 0.1))
    assert not np.allclose(phased, capture_offsets(
        w, AgentsConfig(sync="random_phase", age_s=0.05), 6, 0.1))
    # phases over many vehicles cover the frame period evenly
    many = world([], tuple(f"v{i}" for i in range(400)), [car(0, 0, 0)] * 400)
    lags = capture_offsets(many, AgentsConfig(sync="random_phase"), 1, 0.1)[1:]
    assert np.histogram(lags, bins=4, range=(0, 0.1))[0] == pytest.approx([100] * 4, abs=30)
    assert oldest_s(AgentsConfig(sync="random_phase", age_s=0.05), 0.1) == pytest.approx(0.15)


def test_default_capture_settings_keep_the_perception_key():
    plain = load_scenario(SCENARIO)
    explicit = load_scenario(SCENARIO, {"agents.sync": "aligned", "agents.age": "0ms"})
    aged = load_scenario(SCENARIO, {"agents.age": "50ms"})
    assert perception_key(plain, 0, "w") == perception_key(explicit, 0, "w")
    assert perception_key(plain, 0, "w") != perception_key(aged, 0, "w")


@pytest.mark.sumo
def test_the_history_of_a_frame_is_the_frames_before_it():
    scenario = load_scenario(SCENARIO, {"traffic.warmup": "20s", "agents.age": "200ms"})
    with Traffic(scenario) as traffic:
        frames = list(traffic.frames(6))
    assert traffic.history_steps == 3
    for before, now in zip(frames[2:], frames[4:]):
        time_s, ids, boxes = now.history[-2]
        assert time_s == pytest.approx(before.time_s) and ids == before.vehicle_ids
        assert np.array_equal(boxes, before.vehicle_boxes)


@pytest.mark.sumo
@pytest.mark.parametrize("age", ["200ms", "50ms"])
def test_a_cav_that_captured_earlier_senses_and_reports_the_scene_then(age, tmp_path,
                                                                       monkeypatch):
    monkeypatch.setenv("COSIM_CACHE", str(tmp_path))
    model = build_model(ModelConfig.tiny(), 0).eval()
    scenario = load_scenario(SCENARIO, {"traffic.warmup": "40s", "lidar.beams": 8,
                                        "agents.age": age})
    frames = list(Perception(scenario, model, seed=1, checkpoint_hash="t",
                             use_cache=False).frames(5))
    lag = float(age[:-2]) / 1000.0
    mount = scenario.lidar.mount_height_m
    for fp in frames[2:]:
        earlier = frames[fp.frame - 1], frames[fp.frame - 2]
        assert fp.agents[0].capture_s is None                     # the ego: the frame's time
        for a, vehicle in zip(fp.agents[1:], fp.agent_vehicles[1:]):
            assert a.capture_s == pytest.approx(fp.time_s - lag)
            vid = fp.vehicle_ids[vehicle]
            if lag == 0.2:       # two steps back: that step's box
                then = earlier[1].vehicle_boxes[earlier[1].vehicle_ids.index(vid)]
            else:                # half a step back: halfway between the two steps
                prev = earlier[0].vehicle_boxes[earlier[0].vehicle_ids.index(vid)]
                now = fp.vehicle_boxes[vehicle]
                then = (prev + now) / 2
                then[6] = prev[6] + math.remainder(now[6] - prev[6], 2 * math.pi) / 2
            assert a.pose == pytest.approx(lidar.sensor_pose(then, mount), abs=1e-9)
    # the ego and the ground truth stay at the frame's time: as an aligned run has them
    aligned = list(Perception(load_scenario(SCENARIO, {"traffic.warmup": "40s",
                                                       "lidar.beams": 8}),
                              model, seed=1, checkpoint_hash="t", use_cache=False).frames(5))
    for a, b in zip(aligned, frames):
        assert np.array_equal(a.gt_boxes, b.gt_boxes)
        assert np.array_equal(a.agents[0].queries, b.agents[0].queries)
        assert np.array_equal(a.agents[0].pose, b.agents[0].pose)
    assert not all(np.array_equal(a.agents[1].pose, b.agents[1].pose)
                   for a, b in zip(aligned, frames))
