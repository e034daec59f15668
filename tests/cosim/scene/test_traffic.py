import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, strategies as st

from cosim.core.config import AgentsConfig, load_scenario
from cosim.scene.traffic import Traffic, is_cav, select_cavs, sumo_to_box

SCENARIOS = Path(__file__).resolve().parents[3] / "scenarios"


def test_east_bound_vehicle_has_yaw_zero_and_centre_behind_bumper():
    x, y, z, l, w, h, yaw = sumo_to_box(10.0, -1.6, 0.0, 90.0, 4.6, 1.8, 1.5)
    assert yaw == pytest.approx(0.0)
    assert (x, y, z) == pytest.approx((10.0 - 2.3, -1.6, 0.75))
    assert (l, w, h) == (4.6, 1.8, 1.5)


@pytest.mark.parametrize("angle, yaw", [(0.0, math.pi / 2), (180.0, -math.pi / 2),
                                        (270.0, -math.pi), (45.0, math.pi / 4)])
def test_compass_to_yaw(angle, yaw):
    assert sumo_to_box(0, 0, 0, angle, 4, 2, 1.5)[6] == pytest.approx(yaw)


@given(st.floats(0, 360, exclude_max=True), st.floats(1, 20), st.floats(-500, 500),
       st.floats(-500, 500))
@example(270.0, 4.5, 0.0, 0.0)                            # yaw -pi, where the wrap starts
@example(math.nextafter(270.0, 360.0), 4.5, 0.0, 0.0)     # just past it: yaw stays below pi
@example(math.nextafter(360.0, 0.0), 4.5, 0.0, 0.0)
def test_front_bumper_is_half_a_length_ahead(angle, length, fx, fy):
    x, y, _, _, _, _, yaw = sumo_to_box(fx, fy, 0.0, angle, length, 2.0, 1.5)
    assert -math.pi <= yaw < math.pi
    assert x + 0.5 * length * math.cos(yaw) == pytest.approx(fx, abs=1e-6)
    assert y + 0.5 * length * math.sin(yaw) == pytest.approx(fy, abs=1e-6)
    # The compass heading (clockwise from north) and the yaw name the same direction.
    assert math.sin(math.radians(angle)) == pytest.approx(math.cos(yaw), abs=1e-9)


def test_cav_draw_is_stable_and_respects_share_and_class():
    ids = [f"v{i}" for i in range(4000)]
    flags = [is_cav(v, "car", 7, 0.3, ("car",)) for v in ids]
    assert flags == [is_cav(v, "car", 7, 0.3, ("car",)) for v in ids]
    assert abs(np.mean(flags) - 0.3) < 0.03
    assert flags != [is_cav(v, "car", 8, 0.3, ("car",)) for v in ids]
    assert not any(is_cav(v, "bus", 7, 1.0, ("car",)) for v in ids)


def test_select_cavs_nearest_first_within_range_capped():
    boxes = np.zeros((6, 7))
    boxes[:, 0] = [0.0, 50.0, 10.0, 69.9, 70.1, 30.0]
    flags = np.array([True, True, True, True, True, False])
    cavs = select_cavs(boxes, flags, 0, AgentsConfig(max_agents=5))
    assert cavs == (2, 1, 3)  # 70.1 m out of range, index 5 is no CAV
    # every CAV in range is on the air, however few the ego fuses; max_senders caps them
    assert select_cavs(boxes, flags, 0, AgentsConfig(max_agents=3)) == (2, 1, 3)
    assert select_cavs(boxes, flags, 0, AgentsConfig(max_agents=5, max_senders=2)) == (2, 1)
    assert select_cavs(boxes, flags, 0, AgentsConfig(max_agents=3, senders="fused")) == (2, 1)


def _run(name: str, frames: int, seed: int | None = None):
    scenario = load_scenario(SCENARIOS / f"{name}.yaml",
                             {"traffic.warmup": "20s"} if name != "urban_grid" else None)
    with Traffic(scenario, seed=seed) as traffic:
        return scenario, list(traffic.frames(frames))


@pytest.mark.sumo
@pytest.mark.parametrize("name", ["intersection", "highway", "urban_grid"])
def test_fifty_frames_move_along_lanes_and_respect_comm_range(name):
    scenario, frames = _run(name, 50)
    assert len(frames) == 50
    assert [f.frame for f in frames] == list(range(50))
    assert all(f.ego_id == frames[0].ego_id for f in frames)
    moved = 0
    for a, b in zip(frames, frames[1:]):
        assert b.time_s == pytest.approx(a.time_s + 0.1)
        for i, vid in enumerate(b.vehicle_ids):
            if vid not in a.vehicle_ids:
                continue
            j = a.vehicle_ids.index(vid)
            step = b.vehicle_boxes[i, :2] - a.vehicle_boxes[j, :2]
            dist = np.hypot(*step)
            if dist > 0.2 and abs(b.vehicle_boxes[i, 6] - a.vehicle_boxes[j, 6]) < 1e-3:
                yaw = b.vehicle_boxes[i, 6]
                along = step @ np.array([math.cos(yaw), math.sin(yaw)])
                across = step @ np.array([-math.sin(yaw), math.cos(yaw)])
                if abs(across) > 1.0:
                    # SUMO changes lanes in one step: a sideways jump of one lane width.
                    assert abs(across) == pytest.approx(3.2, abs=0.05)
                    continue
                # On straight stretches the vehicle moves along its heading by the
                # reported speed over 0.1 s (SUMO's Euler update).
                assert abs(across) < 1e-3
                assert along == pytest.approx(b.speeds_mps[i] * 0.1, abs=0.02)
                moved += 1
    assert moved > 50
    for f in frames:
        ego = f.vehicle_boxes[f.ego]
        assert f.is_cav[f.ego]
        assert len(f.cavs) <= scenario.agents.max_senders
        for c in f.cavs:
            assert f.is_cav[c]
            assert np.hypot(*(f.vehicle_boxes[c, :2] - ego[:2])) <= 70.0
        d = [np.hypot(*(f.vehicle_boxes[c, :2] - ego[:2])) for c in f.cavs]
        assert d == sorted(d)


@pytest.mark.sumo
def test_right_hand_traffic_on_the_west_arm():
    _, frames = _run("intersection", 30)
    seen = 0
    for f in frames:
        for box in f.vehicle_boxes:
            if box[0] < -40 and abs(box[6]) < 1e-3:  # east-bound on the west arm
                assert box[1] == pytest.approx(-1.6, abs=0.01) or box[1] == pytest.approx(-4.8, abs=0.01)
                seen += 1
    assert seen > 0


@pytest.mark.sumo
def test_same_seed_same_traffic_other_seed_differs():
    _, a = _run("intersection", 20, seed=3)
    _, b = _run("intersection", 20, seed=3)
    _, c = _run("intersection", 20, seed=4)
    assert [f.vehicle_ids for f in a] == [f.vehicle_ids for f in b]
    assert all(np.array_equal(x.vehicle_boxes, y.vehicle_boxes) for x, y in zip(a, b))
    assert [f.vehicle_ids for f in a] != [f.vehicle_ids for f in c]
