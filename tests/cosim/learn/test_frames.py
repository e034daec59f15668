import numpy as np
import pytest

from cosim.learn.frames import MIN_PIXELS, agent_targets, camera_sample, flip_frame, stage1_sample, stage2_sample
from cosim.scene.world import pose_matrix, transform_points


def _frame():
    rng = np.random.default_rng(0)
    poses = np.stack([pose_matrix(5.0, -2.0, 1.8, 0.3), pose_matrix(30.0, 10.0, 1.8, 2.0)])
    world_boxes = np.array([[5.0, -2.0, 0.75, 4.6, 1.8, 1.5, 0.3],
                            [30.0, 10.0, 0.75, 4.6, 1.8, 1.5, 2.0],
                            [15.0, 3.0, 0.75, 4.6, 1.8, 1.5, -1.0],
                            [80.0, 3.0, 0.75, 4.6, 1.8, 1.5, 0.0]])
    pts = [rng.normal(size=(50, 4)).astype(np.float32) for _ in range(2)]
    labels = [np.array([2] * 10 + [-1] * 40, np.int32), np.array([2] * 3 + [0] * 5 + [-2] * 42, np.int32)]
    ego_inv = np.linalg.inv(poses[0])
    gt = world_boxes[1:3].copy()
    gt[:, :3] = transform_points(gt[:, :3], ego_inv)[:, :3]
    gt[:, 6] -= 0.3
    return {"points_0": pts[0], "points_1": pts[1], "labels_0": labels[0], "labels_1": labels[1],
            "poses": poses, "agent_ids": np.array(["a", "b"]), "gt_boxes": gt,
            "gt_points": np.array([[0, 0], [10, 3]], np.int32), "world_boxes": world_boxes,
            "world_ids": np.array(["a", "b", "c", "d"]), "world_classes": np.array(["car"] * 4)}


def test_agent_targets_are_the_vehicles_it_hit_in_its_frame():
    frame = _frame()
    boxes = agent_targets(frame, 1, 51.2)
    assert len(boxes) == 2  # vehicle 2 (3 points) and the ego vehicle 0 (5 points)
    world = transform_points(boxes[:, :3], frame["poses"][1])
    np.testing.assert_allclose(sorted(world[:, 0]), [5.0, 15.0], atol=1e-9)
    assert len(agent_targets(frame, 1, 51.2, min_points=4)) == 1


def test_flip_keeps_every_agent_consistent_with_the_mirrored_world():
    frame = _frame()
    flipped = flip_frame(frame)
    ego = frame["poses"][0]
    mirror = ego @ np.diag([1.0, -1, 1, 1]) @ np.linalg.inv(ego)
    for a in range(2):
        before = transform_points(frame[f"points_{a}"][:, :3].astype(np.float64), frame["poses"][a])
        after = transform_points(flipped[f"points_{a}"][:, :3].astype(np.float64), flipped["poses"][a])
        np.testing.assert_allclose(after[:, :3], transform_points(before[:, :3], mirror)[:, :3], atol=1e-4)
        assert np.linalg.det(flipped["poses"][a][:3, :3]) == pytest.approx(1.0)
    # The ego-frame ground truth equals the mirrored world boxes seen from the new ego pose.
    np.testing.assert_allclose(flipped["gt_boxes"][:, 1], -frame["gt_boxes"][:, 1])
    heading = np.array([np.cos(flipped["world_boxes"][2, 6]), np.sin(flipped["world_boxes"][2, 6])])
    original = np.array([np.cos(-1.0), np.sin(-1.0), 0.0])
    np.testing.assert_allclose(heading, (mirror[:3, :3] @ original)[:2], atol=1e-9)


def test_stage1_augmentation_moves_points_and_boxes_together():
    frame = _frame()
    plain_pts, plain_boxes = stage1_sample(frame, 0, 51.2, None)
    pts, boxes = stage1_sample(frame, 0, 51.2, np.random.default_rng(3))
    assert len(boxes) == len(plain_boxes) == 1
    # Distances from the sensor scale the same way for points and box centres.
    ratio_pts = np.linalg.norm(pts[:, :3], axis=1) / np.linalg.norm(plain_pts[:, :3], axis=1)
    ratio_box = np.linalg.norm(boxes[0, :3]) / np.linalg.norm(plain_boxes[0, :3])
    np.testing.assert_allclose(ratio_pts, ratio_box, rtol=1e-5)
    assert boxes[0, 3] / plain_boxes[0, 3] == pytest.approx(ratio_box)


def test_stage2_targets_union_of_what_agents_saw():
    frame = _frame()
    seen = stage2_sample(frame, 51.2, 5)
    assert len(seen.clouds) == 2 and len(seen.targets) == 1
    assert len(stage2_sample(frame, 51.2, 5, targets="all").targets) == 2
    assert len(stage2_sample(frame, 51.2, 1).clouds) == 1


def test_stage2_own_box_is_the_ego_vehicle_in_its_frame_flipped_or_not():
    frame = _frame()
    own = stage2_sample(frame, 51.2, 5).own_box
    np.testing.assert_allclose(own[:2], [0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(own[3:6], [4.6, 1.8, 1.5])
    assert own[6] == pytest.approx(0.0, abs=1e-9)
    assert own[2] == pytest.approx(0.75 - 1.8)        # the box centre below the sensor
    frame["world_ids"] = np.array(["c", "b", "a", "d"])  # the ego is now vehicle 2
    assert stage2_sample(frame, 51.2, 5).own_box[0] == pytest.approx(
        transform_points(frame["world_boxes"][2:3, :3], np.linalg.inv(frame["poses"][0]))[0, 0])
    frame = _frame()
    frame["world_boxes"][0, 6] += 0.2                  # the body yawed against the sensor
    flipped = stage2_sample(flip_frame(frame), 51.2, 5).own_box
    assert stage2_sample(frame, 51.2, 5).own_box[6] == pytest.approx(0.2)
    assert flipped[6] == pytest.approx(-0.2) and flipped[1] == pytest.approx(0.0, abs=1e-9)


def test_flip_mirrors_each_cameras_image_and_pose_so_a_world_point_keeps_its_pixel():
    frame = _frame()
    rng = np.random.default_rng(1)
    width, height = 16, 8
    cam_from = np.eye(4)
    cam_from[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]   # camera (right, down, forward) -> sensor
    cam_from[:3, 3] = [0.5, 0.2, 0.3]
    k = np.array([[8.0, 0, 7.0], [0, 8.0, 4.0], [0, 0, 1]])  # cx off centre: the flip moves it
    for a in range(2):
        frame[f"images_{a}"] = rng.integers(0, 255, (1, height, width, 3), dtype=np.uint8)
        frame[f"cam_labels_{a}"] = rng.integers(-3, 4, (1, height, width)).astype(np.int16)
        frame[f"cam_poses_{a}"] = (frame["poses"][a] @ cam_from)[None]
    frame["cam_intrinsics"] = k
    flipped = flip_frame(frame)
    ego = frame["poses"][0]
    mirror = ego @ np.diag([1.0, -1, 1, 1]) @ np.linalg.inv(ego)
    world = np.array([[12.0, 1.0, 1.0], [9.0, -3.0, 0.5]])
    for a in range(2):
        def pixels(f, points):
            cam = transform_points(points, np.linalg.inv(f[f"cam_poses_{a}"][0]))[:, :3]
            uv = (f["cam_intrinsics"] @ (cam / cam[:, 2:]).T).T[:, :2]
            return uv, cam[:, 2]
        uv, depth = pixels(frame, world)
        uv_f, depth_f = pixels(flipped, transform_points(world, mirror)[:, :3])
        np.testing.assert_allclose(uv_f[:, 0], width - uv[:, 0], atol=1e-9)   # mirrored left-right
        np.testing.assert_allclose(uv_f[:, 1], uv[:, 1], atol=1e-9)
        np.testing.assert_allclose(depth_f, depth, atol=1e-9)
        assert np.linalg.det(flipped[f"cam_poses_{a}"][0][:3, :3]) == pytest.approx(1.0)   # a rotation still
        for u, v in ((0, 0), (3, 5), (15, 7)):   # pixel (u, v) is pixel (W-1-u, v) of the flip
            assert (flipped[f"images_{a}"][0, v, width - 1 - u] == frame[f"images_{a}"][0, v, u]).all()
            assert flipped[f"cam_labels_{a}"][0, v, width - 1 - u] == frame[f"cam_labels_{a}"][0, v, u]
    assert frame["cam_intrinsics"][0, 2] == 7.0      # the input is not modified


def test_each_pixel_of_a_camera_sample_names_the_target_it_shows():
    frame = _frame()
    labels = np.full((1, 8, 16), -1, np.int16)      # ground
    labels[0, :2] = -3                              # sky
    labels[0, 2:5, 2:6] = 2                         # vehicle 2: 12 pixels, a target
    labels[0, 5:7, 9:14] = 1                        # vehicle 1: 10 pixels, a target
    labels[0, 7, 0:MIN_PIXELS - 1] = 0              # vehicle 0: too few pixels to be seen
    labels[0, 3:6, 14:16] = 3                       # vehicle 3: seen but out of range
    cam_from = np.eye(4)
    cam_from[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    frame.update({"images_0": np.zeros((1, 8, 16, 3), np.uint8), "cam_labels_0": labels,
                  "cam_poses_0": (frame["poses"][0] @ cam_from)[None],
                  "cam_intrinsics": np.array([[8.0, 0, 8.0], [0, 8.0, 4.0], [0, 0, 1]])})
    sample = camera_sample(frame, 0, 51.2)
    assert len(sample.targets) == 2 and sample.owners.shape == labels.shape
    boxes = transform_points(frame["world_boxes"][:, :3], np.linalg.inv(frame["poses"][0]))[:, :3]
    for vehicle in (1, 2):
        owner = np.unique(sample.owners[labels == vehicle])
        assert len(owner) == 1 and owner[0] >= 0
        np.testing.assert_allclose(sample.targets[owner[0], :3], boxes[vehicle], atol=1e-9)
    assert (sample.owners[(labels != 1) & (labels != 2)] == -1).all()
