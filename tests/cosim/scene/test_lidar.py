"""The ray-cast LiDAR: geometry of hits, occlusion, ground, noise, and kernel = reference."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cosim.scene import lidar
from cosim.core.config import LidarConfig
from cosim.scene.world import pose_matrix, transform_boxes

CLEAN = LidarConfig(range_noise_m=0.0, dropout=0.0)
# One horizontal beam: the ray at azimuth index steps/2 points exactly along +x.
FLAT = dataclasses.replace(CLEAN, beams=1, fov_down_rad=0.0, fov_up_rad=0.1)
CAR = (4.5, 1.8, 1.5)
VAN = (4.5, 1.8, 2.5)   # taller than the sensor (1.8 m), so the horizontal beam meets it
BUS = (12.0, 2.5, 3.2)


def box(x: float, y: float, size: tuple[float, float, float], yaw: float = 0.0,
        z_bottom: float = 0.0) -> list[float]:
    l, w, h = size
    return [x, y, z_bottom + h / 2, l, w, h, yaw]


def sweep(boxes, pose=None, cfg=CLEAN, seed=0, **kw) -> lidar.Scan:
    pose = pose_matrix(0.0, 0.0, 1.8, 0.0) if pose is None else pose
    return lidar.scan(np.array(boxes, dtype=float).reshape(-1, 7), pose, cfg,
                      np.random.default_rng(seed), **kw)


def test_box_straight_ahead_is_hit_on_its_front_face():
    s = sweep([box(20.0, 0.0, VAN)], cfg=FLAT)
    ahead = s.ray_ids == FLAT.azimuth_steps // 2
    assert ahead.sum() == 1 and s.labels[ahead][0] == 0
    np.testing.assert_allclose(s.points[ahead, :3], [[17.75, 0.0, 0.0]], atol=1e-4)
    on_box = s.labels == 0
    assert on_box.sum() > 10
    np.testing.assert_allclose(s.points[on_box, 0], 17.75, atol=1e-4)  # all on the front face


def test_full_config_hits_front_face_at_right_range():
    s = sweep([box(20.0, 0.0, CAR)])
    pts = s.points[s.labels == 0]
    np.testing.assert_allclose(pts[:, 0].min(), 17.75, atol=1e-4)
    rng_min = np.linalg.norm(pts[:, :3], axis=1).min()
    assert 17.75 <= rng_min + 1e-4 < 17.75 / math.cos(math.radians(2.0))


@pytest.mark.parametrize("blocker", [box(10.0, 0.0, BUS), box(30.0, 0.0, (20.0, 20.0, 15.0))],
                         ids=["bus", "building"])
def test_box_behind_an_occluder_gets_no_points(blocker):
    hidden = box(42.0, 0.0, CAR)
    alone = sweep([hidden]).points_per_box(1)
    assert alone[0] > 20                                   # visible without the occluder
    counts = sweep([blocker, hidden]).points_per_box(2)
    assert counts[0] > 20 and counts[1] == 0


def test_partly_occluded_box_keeps_only_its_visible_part():
    # A car offset sideways behind a bus: its outer part still shows past the bus.
    counts = sweep([box(25.0, 0.0, BUS), box(40.0, 2.5, CAR)]).points_per_box(2)
    alone = sweep([box(40.0, 2.5, CAR)]).points_per_box(1)
    assert 0 < counts[1] < alone[0]


@pytest.mark.parametrize("ground_z", [0.0, 1.0])
def test_ground_lies_at_minus_sensor_height_and_right_range(ground_z):
    height = 2.0
    s = sweep([], pose=pose_matrix(3.0, -2.0, ground_z + height, 0.7), ground_z=ground_z)
    ground = s.labels == lidar.GROUND
    assert ground.all() and ground.sum() > 0
    np.testing.assert_allclose(s.points[:, 2], -height, atol=1e-5)
    lowest = s.ray_ids % CLEAN.beams == 0                  # fov_down beam, all azimuths
    assert lowest.sum() == CLEAN.azimuth_steps
    ranges = np.linalg.norm(s.points[lowest, :3], axis=1)
    np.testing.assert_allclose(ranges, height / math.sin(-CLEAN.fov_down_rad), rtol=1e-5)
    upward = np.sin(lidar.beam_elevations(CLEAN)) >= 0
    assert not np.isin(s.ray_ids % CLEAN.beams, np.flatnonzero(upward)).any()


def test_every_ray_returns_when_all_beams_point_down():
    cfg = dataclasses.replace(CLEAN, fov_down_rad=math.radians(-25), fov_up_rad=math.radians(-5))
    assert cfg.rays == 32 * 1800 == 57_600
    s = sweep([], cfg=cfg)
    assert len(s.points) == cfg.rays
    assert np.array_equal(s.ray_ids, np.arange(cfg.rays))
    assert lidar.ray_directions(cfg).shape == (cfg.rays, 3)

    dropped = sweep([], cfg=dataclasses.replace(cfg, dropout=0.3), seed=4)
    expected, sd = 0.7 * cfg.rays, math.sqrt(cfg.rays * 0.3 * 0.7)
    assert abs(len(dropped.points) - expected) < 5 * sd


def test_no_return_beyond_range():
    cfg = dataclasses.replace(CLEAN, range_m=60.0)
    s = sweep([box(59.0, 0.0, CAR), box(0.0, 62.0, CAR)], cfg=cfg)
    assert np.linalg.norm(s.points[:, :3], axis=1).max() < 60.0
    counts = s.points_per_box(2)
    assert counts[0] > 0 and counts[1] == 0


def test_own_body_is_not_seen():
    ego = box(5.0, 2.0, CAR, yaw=0.4)
    pose = lidar.sensor_pose(np.array(ego), 0.3)
    np.testing.assert_allclose(pose[:3, 3], [5.0, 2.0, 1.8])
    np.testing.assert_allclose(pose[:2, 0], [math.cos(0.4), math.sin(0.4)])
    assert (sweep([ego], pose=pose).labels == 0).sum() > 100      # its own roof, if not excluded
    s = sweep([ego], pose=pose, exclude=0)
    assert not (s.labels == 0).any() and len(s.points) > 0


def test_noise_and_dropout_repeat_for_a_seed_and_change_with_it():
    cfg = dataclasses.replace(CLEAN, range_noise_m=0.05, dropout=0.2)
    scene = [box(15.0, 3.0, CAR), box(-10.0, -4.0, BUS)]
    a, b, c = (sweep(scene, cfg=cfg, seed=seed) for seed in (1, 1, 2))
    for field in ("points", "labels", "ray_ids"):
        assert np.array_equal(getattr(a, field), getattr(b, field))
    assert not np.array_equal(a.ray_ids, c.ray_ids)

    clean = sweep(scene)
    common, ia, ic = np.intersect1d(a.ray_ids, clean.ray_ids, return_indices=True)
    assert len(common) == len(a.ray_ids)                   # dropout only removes rays
    assert abs(len(a.ray_ids) / len(clean.ray_ids) - 0.8) < 0.02
    err = np.linalg.norm(a.points[ia, :3], axis=1) - np.linalg.norm(clean.points[ic, :3], axis=1)
    assert abs(err.std() - 0.05) < 0.005 and abs(err.mean()) < 0.005


def test_intensity_follows_the_documented_model():
    s = sweep([box(10.0, 0.0, VAN)], cfg=FLAT, reflectivity=np.array([0.8]))
    ahead = s.ray_ids == FLAT.azimuth_steps // 2            # normal incidence at 7.75 m
    expected = 0.8 * math.exp(-2 * lidar.EXTINCTION_PER_M * 7.75)
    np.testing.assert_allclose(s.points[ahead, 3], expected, rtol=1e-5)
    full = sweep([box(10.0, 0.0, CAR), box(0.0, 30.0, (20.0, 20.0, 15.0))],
                 reflectivity=lidar.materials(1, 1))
    assert full.points[:, 3].min() >= 0.0 and full.points[:, 3].max() <= 1.0
    by_label = {lab: full.points[full.labels == lab, 3].max() for lab in (-1, 0, 1)}
    assert by_label[-1] <= lidar.GROUND_REFLECTIVITY < by_label[1] <= lidar.BUILDING_REFLECTIVITY
    assert by_label[1] < by_label[0] <= lidar.VEHICLE_REFLECTIVITY


def test_box_straddling_the_seam_behind_the_sensor_is_hit():
    s = sweep([box(-20.0, 0.0, BUS)])                        # covers azimuth +-pi
    pts = s.points[s.labels == 0]
    az = np.arctan2(pts[:, 1], pts[:, 0])
    assert (az > 3.0).any() and (az < -3.0).any()          # both sides of the seam
    np.testing.assert_allclose(pts[:, 0].max(), -14.0, atol=1e-4)   # its near (front) face
    behind = s.ray_ids // CLEAN.beams == 0                  # the ray column at exactly -pi
    assert (s.labels[behind] == 0).sum() > 0


def test_points_are_in_the_sensor_frame():
    scene = np.array([box(12.0, 1.0, CAR, 0.3), box(-8.0, -6.0, BUS, 1.2),
                      box(25.0, 25.0, (20.0, 20.0, 15.0), 0.1)])
    pose = pose_matrix(1.0, 2.0, 1.8, 0.2)
    move = pose_matrix(-40.0, 17.0, 0.0, 2.1)               # a rigid motion of the whole scene
    cfg = dataclasses.replace(CLEAN, range_noise_m=0.03, dropout=0.1)
    a = sweep(scene, pose=pose, cfg=cfg, seed=7)
    b = sweep(transform_boxes(scene, move), pose=move @ pose, cfg=cfg, seed=7)
    assert np.array_equal(a.labels, b.labels) and np.array_equal(a.ray_ids, b.ray_ids)
    np.testing.assert_allclose(a.points, b.points, atol=2e-4)


def _random_scene(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    n = 25
    size = rng.uniform([3.0, 1.5, 1.2], [14.0, 3.0, 4.0], (n, 3))
    xy = rng.uniform(-50.0, 50.0, (n, 2))
    xy[:4] = rng.uniform(-8.0, 8.0, (4, 2))                # some very near the sensor
    yaw = rng.uniform(-math.pi, math.pi, n)
    boxes = np.column_stack([xy, size[:, 2] / 2, size, yaw])
    local = np.abs(np.column_stack([xy[:, 0] * np.cos(yaw) + xy[:, 1] * np.sin(yaw),
                                    -xy[:, 0] * np.sin(yaw) + xy[:, 1] * np.cos(yaw)]))
    boxes = boxes[(local > size[:, :2] / 2).any(axis=1)]   # none around the sensor here
    boxes = np.vstack([boxes, [-20.0, 0.3, 1.5, 6.0, 2.0, 3.0, 0.2]])   # across the seam
    pose = pose_matrix(0.0, 0.0, 1.8, rng.uniform(-math.pi, math.pi))
    if seed % 2:                                           # tilt it: the cast is general
        roll, pitch = rng.uniform(-0.2, 0.2, 2)
        cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
        tilt = np.array([[cp, sp * sr, sp * cr], [0, cr, -sr], [-sp, cp * sr, cp * cr]])
        pose[:3, :3] = pose[:3, :3] @ tilt
    return boxes, pose


SMALL = dataclasses.replace(CLEAN, beams=16, azimuth_step_rad=math.radians(0.5), range_m=45.0)


def _assert_same_hits(boxes: np.ndarray, pose: np.ndarray, exclude: int | None) -> lidar.RayHits:
    fast = lidar.cast(boxes, pose, SMALL, exclude=exclude)
    ref = lidar.cast_naive(boxes, pose, SMALL, exclude=exclude)
    assert np.mean(fast.labels == ref.labels) > 0.999
    both = (fast.labels == ref.labels) & (fast.labels != lidar.MISS)
    np.testing.assert_allclose(fast.ranges[both], ref.ranges[both], atol=1e-6)
    np.testing.assert_allclose(fast.cos_incidence[both], ref.cos_incidence[both], atol=1e-6)
    return ref


@pytest.mark.parametrize("seed", range(6))
def test_kernel_equals_naive_reference(seed):
    boxes, pose = _random_scene(seed)
    ref = _assert_same_hits(boxes, pose, exclude=2)
    assert len(np.unique(ref.labels)) > 5                  # the scene is not trivial
    assert not (ref.labels == 2).any()


@pytest.mark.parametrize("scene", [
    [[0.5, 0.0, 1.0, 6.0, 3.0, 3.0, 0.4]],                 # the sensor inside a box
    [[0.0, 0.0, 3.0, 30.0, 30.0, 0.5, 0.3], box(10.0, 5.0, CAR)],   # a bridge overhead
    [box(0.0, 1.3, CAR, 0.1), box(-2.2, -1.2, BUS, 1.6)],  # boxes touching-close
], ids=["inside", "overhead", "close"])
def test_kernel_equals_naive_reference_around_the_sensor(scene):
    ref = _assert_same_hits(np.array(scene, dtype=float), pose_matrix(0.0, 0.0, 1.8, 0.0), None)
    assert (ref.labels == 0).sum() > 100                   # the awkward box is seen


def test_bad_inputs_are_rejected():
    with pytest.raises(ValueError, match="boxes"):
        lidar.scan(np.zeros((2, 6)), np.eye(4), CLEAN, np.random.default_rng(0))
    with pytest.raises(ValueError, match="sensor_pose"):
        lidar.scan(np.zeros((0, 7)), np.eye(3), CLEAN, np.random.default_rng(0))
    with pytest.raises(ValueError, match="exclude"):
        sweep([box(5.0, 0.0, CAR)], exclude=1)
    with pytest.raises(ValueError, match="reflectivity"):
        sweep([box(5.0, 0.0, CAR)], reflectivity=np.ones(2))
