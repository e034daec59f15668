import numpy as np
import pytest

from cosim.core.config import EvaluationConfig, LidarConfig
from cosim.scene.sensing import BUILDING, GROUND, sense
from cosim.scene.truth import ground_truth
from cosim.scene.world import WorldState


def _world() -> WorldState:
    # Ego at the origin heading +x; a CAV 30 m ahead on the other side of a building
    # corner; a car hidden from the ego behind the building but in the CAV's view;
    # one car far outside the evaluation range.
    car = [4.6, 1.8, 1.5]
    boxes = np.array([
        [0.0, 0.0, 0.75, *car, 0.0],          # 0 ego
        [30.0, 20.0, 0.75, *car, -np.pi / 2],  # 1 CAV, north-east of the building
        [10.0, 30.0, 0.75, *car, 0.0],        # 2 hidden from the ego by the building
        [200.0, 0.0, 0.75, *car, 0.0],        # 3 outside the range
        [12.0, -1.0, 0.75, *car, 0.0],        # 4 in plain sight of the ego
    ])
    building = np.array([[10.0, 15.0, 7.5, 16.0, 16.0, 15.0, 0.0]])
    return WorldState(frame=0, time_s=0.0, vehicle_ids=("ego", "cav", "hid", "far", "open"),
                      vehicle_classes=("car",) * 5, vehicle_boxes=boxes,
                      speeds_mps=np.zeros(5), is_cav=np.array([1, 1, 0, 0, 0], bool),
                      building_boxes=building, ego=0, cavs=(1,))


def test_union_in_ego_frame_with_point_counts():
    world = _world()
    views = sense(world, LidarConfig(beams=16, dropout=0.0, range_noise_m=0.0), seed=0)
    assert [v.vehicle_id for v in views] == ["ego", "cav"]
    truth = ground_truth(world, views[0].pose, [v.labels for v in views], EvaluationConfig())
    assert truth.ids == ("cav", "hid", "open")  # not the ego, not the far car
    hid = truth.ids.index("hid")
    assert truth.points[hid, 0] == 0 and truth.points[hid, 1] > 0
    assert truth.only_cav_sees.tolist() == [False, True, False]
    # Boxes are in the ego sensor frame: the sensor sits above the ego's centre.
    np.testing.assert_allclose(truth.boxes[truth.ids.index("open"), :2], [12.0, -1.0], atol=1e-9)
    assert truth.boxes[0, 2] < 0  # box centres lie below the roof-top sensor
    assert set(np.unique(views[0].labels)) <= {GROUND, BUILDING, 1, 2, 4}


def test_visible_only_drops_objects_no_agent_sees():
    world = _world()
    views = sense(world, LidarConfig(beams=16, dropout=0.0), seed=0)
    labels = [v.labels for v in views]
    labels[1] = labels[1][labels[1] != 2]  # pretend the CAV missed the hidden car too
    truth = ground_truth(world, views[0].pose, labels, EvaluationConfig(visible_only=True))
    assert "hid" not in truth.ids and "open" in truth.ids


def test_sensing_noise_is_seeded_per_frame_and_agent():
    world = _world()
    cfg = LidarConfig(beams=8)
    a, b = sense(world, cfg, seed=1), sense(world, cfg, seed=1)
    c = sense(world, cfg, seed=2)
    assert np.array_equal(a[0].points, b[0].points)
    assert not np.array_equal(a[0].points, c[0].points)
    assert not np.array_equal(a[0].points[:100], a[1].points[:100])


@pytest.mark.parametrize("range_m", [5.0, 15.0])
def test_evaluation_range_is_a_square_around_the_ego(range_m):
    world = _world()
    views = sense(world, LidarConfig(beams=8), seed=0)
    truth = ground_truth(world, views[0].pose, [v.labels for v in views],
                         EvaluationConfig(range_m=range_m))
    assert np.all(np.abs(truth.boxes[:, :2]) <= range_m)
    assert ("open" in truth.ids) == (range_m >= 12.0)
