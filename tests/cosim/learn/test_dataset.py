from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from cosim.cli import main
from cosim.core.config import load_scenario
from cosim.learn.dataset import export, load_frame
from cosim.scene.world import invert_pose, transform_boxes

SCENARIO = Path(__file__).resolve().parents[3] / "scenarios" / "intersection.yaml"
SMALL = {"lidar.beams": 8, "traffic.warmup": "30s"}  # a fast scan; same scene


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    return export(load_scenario(SCENARIO, SMALL), out, frames=6, seed=5), out


@pytest.mark.sumo
def test_layout_and_index_agree(dataset):
    summary, out = dataset
    index = pd.read_csv(out / "index.csv")
    assert len(index) == summary.frames == 6
    for row in index.itertuples():
        arrays = load_frame(out / row.file)
        agents = len(arrays["agent_ids"])
        assert agents == row.agents >= 1
        assert arrays["poses"].shape == (agents, 4, 4)
        assert arrays["gt_boxes"].shape == (row.gt, 7)
        assert arrays["gt_points"].shape == (row.gt, agents)
        assert sum(len(arrays[f"points_{a}"]) for a in range(agents)) == row.points
        assert arrays["points_0"].dtype == np.float32 and arrays["points_0"].shape[1] == 4
        # Ground truth is the world's vehicles moved into the ego sensor frame.
        world = transform_boxes(arrays["world_boxes"], invert_pose(arrays["poses"][0]))
        ids = list(arrays["world_ids"])
        for gid, box in zip(arrays["gt_ids"], arrays["gt_boxes"]):
            np.testing.assert_allclose(box, world[ids.index(gid)], atol=1e-9)
        assert arrays["agent_ids"][0] not in set(arrays["gt_ids"])


@pytest.mark.sumo
def test_same_seed_writes_identical_arrays(dataset, tmp_path):
    _, out = dataset
    export(load_scenario(SCENARIO, SMALL), tmp_path, frames=2, seed=5)
    for name in ("frames/000000.npz", "frames/000001.npz"):
        a, b = load_frame(out / name), load_frame(tmp_path / name)
        assert a.keys() == b.keys()
        for key in a:
            assert np.array_equal(a[key], b[key]), key


@pytest.mark.sumo
def test_a_dataset_keeps_each_agents_capture_time(dataset, tmp_path):
    _, out = dataset
    export(load_scenario(SCENARIO, {**SMALL, "agents.age": "200ms"}), tmp_path, frames=4,
           seed=5)
    index = pd.read_csv(out / "index.csv")
    for row in index.head(4).itertuples():
        aligned, aged = load_frame(out / row.file), load_frame(tmp_path / row.file)
        assert aligned["capture_s"] == pytest.approx([row.time_s] * row.agents)
        assert aged["capture_s"] == pytest.approx([row.time_s] + [row.time_s - 0.2] * (row.agents - 1))
        # the ego and the truth at the frame's time; each CAV where it was 200 ms before
        assert np.array_equal(aligned["poses"][0], aged["poses"][0])
        assert np.array_equal(aligned["gt_boxes"], aged["gt_boxes"])
        if row.frame >= 2 and row.agents > 1:
            assert not np.allclose(aligned["poses"][1:], aged["poses"][1:])
            earlier = load_frame(out / f"frames/{row.frame - 2:06d}.npz")
            vid = aged["agent_ids"][1]
            ids = list(earlier["world_ids"])
            then = earlier["world_boxes"][ids.index(vid)]
            assert aged["poses"][1][:2, 3] == pytest.approx(then[:2])


@pytest.mark.sumo
def test_cli_writes_a_dataset(tmp_path, capsys):
    code = main(["dataset", str(SCENARIO), "--frames", "2", "--out", str(tmp_path), "--quiet",
                 "--set", "lidar.beams=4"])
    assert code == 0
    assert "wrote 2 frames" in capsys.readouterr().out
    assert len(pd.read_csv(tmp_path / "index.csv")) == 2


@pytest.mark.sumo
def test_cameras_are_written_with_their_calibration_and_labels_where_vehicles_project(tmp_path):
    cameras = {**SMALL, "camera.enabled": True, "camera.width": 64, "camera.height": 32}
    from cosim.sim.plots import camera_views

    export(load_scenario(SCENARIO, cameras), tmp_path, frames=2, seed=5, camera_figure=camera_views)
    again = tmp_path / "again"
    export(load_scenario(SCENARIO, cameras), again, frames=1, seed=5)
    arrays = load_frame(tmp_path / "frames/000000.npz")
    assert (tmp_path / "cameras.png").stat().st_size > 0 and not (again / "cameras.png").exists()
    np.testing.assert_array_equal(arrays["images_0"], load_frame(again / "frames/000000.npz")["images_0"])
    assert list(arrays["cam_names"]) == ["front", "left", "rear", "right"]
    k = arrays["cam_intrinsics"]
    seen_any = 0
    for a in range(len(arrays["agent_ids"])):
        images, labels, depth = arrays[f"images_{a}"], arrays[f"cam_labels_{a}"], arrays[f"depth_{a}"]
        assert images.shape == (4, 32, 64, 3) and images.dtype == np.uint8
        assert labels.shape == depth.shape == (4, 32, 64)
        for c, pose in enumerate(arrays[f"cam_poses_{a}"]):
            # Each labelled vehicle pixel back-projects (depth along the axis) inside its box.
            v, u = np.nonzero(labels[c] >= 0)
            if not len(v):
                continue
            seen_any += 1
            z = depth[c][v, u].astype(np.float64)
            cam = np.stack([(u + 0.5 - k[0, 2]) / k[0, 0] * z, (v + 0.5 - k[1, 2]) / k[1, 1] * z, z], 1)
            world = cam @ pose[:3, :3].T + pose[:3, 3]
            boxes = arrays["world_boxes"][labels[c][v, u]]
            local = world - boxes[:, :3]
            cos, sin = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
            along = local[:, 0] * cos + local[:, 1] * sin
            across = -local[:, 0] * sin + local[:, 1] * cos
            slack = 0.02 * z + 0.05    # float16 depth
            assert (np.abs(along) <= boxes[:, 3] / 2 + slack).all()
            assert (np.abs(across) <= boxes[:, 4] / 2 + slack).all()
            assert (np.abs(local[:, 2]) <= boxes[:, 5] / 2 + slack).all()
    assert seen_any > 0
