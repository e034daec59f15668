"""Pinhole cameras: projection, labels where boxes project, occlusion, depth, lamps, noise."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from cosim.core.config import CameraConfig, CameraMount
from cosim.scene import camera
from cosim.scene.ground import ASPHALT, MARKING, GroundMap

CFG = CameraConfig(enabled=True, width=96, height=48, noise_sigma=0.0)
FRONT = CameraMount("front", 0.0, z_m=0.0)
ASPHALT_MAP = GroundMap(materials=np.full((10, 10), ASPHALT, np.uint8), origin_xy=(-500.0, -500.0),
                        cell_m=100.0)
CAR = (4.6, 1.8, 1.5)


def box(x, y, size=CAR, yaw=0.0):
    l, w, h = size
    return [x, y, h / 2, l, w, h, yaw]


def ego_pose(mount=FRONT, yaw=0.0):
    """The camera of ``mount`` on a car at the origin heading ``yaw`` (camera 1.5 m up)."""
    return camera.camera_pose(np.array(box(0.0, 0.0, yaw=yaw)), mount)


def shoot(boxes, pose=None, cfg=CFG, vehicles=None, ground=ASPHALT_MAP, seed=0, **kw):
    boxes = np.array(boxes, dtype=float).reshape(-1, 7)
    colours = np.tile([0.5, 0.5, 0.5], (len(boxes), 1))
    return camera.render(boxes, colours, len(boxes) if vehicles is None else vehicles,
                         ego_pose() if pose is None else pose, cfg, ground,
                         np.random.default_rng(seed), **kw)


def test_intrinsics_are_those_of_the_field_of_view():
    k = camera.intrinsics(CFG)
    assert k[0, 0] == pytest.approx(48.0)   # (96 / 2) / tan(45 deg)
    assert k[1, 1] == k[0, 0] and (k[0, 2], k[1, 2]) == (48.0, 24.0)


@given(st.floats(2.0, 80.0), st.floats(-1.0, 1.0), st.floats(-0.5, 0.5))
def test_a_point_ahead_projects_where_the_intrinsics_say(forward, right, down):
    pose = ego_pose()
    eye = pose[:3, 3]
    world = eye + np.array([forward, -right * forward, -down * forward])   # body x fwd, y left, z up
    uv, depth = camera.project(world[None], pose, camera.intrinsics(CFG))
    f = camera.intrinsics(CFG)[0, 0]
    np.testing.assert_allclose(uv[0], [f * right + 48.0, f * down + 24.0], atol=1e-9)
    assert depth[0] == pytest.approx(forward)


def test_the_mounts_look_a_quarter_turn_apart():
    k = camera.intrinsics(CFG)
    target = np.array([[0.0, 10.0, 1.6]])   # 10 m to the left of the car
    seen = {}
    for mount in (FRONT, CameraMount("left", math.pi / 2, z_m=0.0), CameraMount("rear", math.pi, z_m=0.0)):
        uv, depth = camera.project(target, ego_pose(mount), k)
        seen[mount.name] = (uv[0], depth[0])
    assert seen["left"][1] == pytest.approx(10.0)
    np.testing.assert_allclose(seen["left"][0], [48.0, 24.0 - k[1, 1] * 0.1 / 10.0], atol=1e-9)
    assert seen["front"][1] == pytest.approx(0.0, abs=1e-9)   # on the front camera's image plane
    assert seen["rear"][1] == pytest.approx(0.0, abs=1e-9)


def test_a_box_ahead_is_labelled_where_its_corners_project():
    target = box(15.0, 2.0, yaw=0.4)
    r = shoot([target])
    corners = _corners(np.array(target))
    uv, depth = camera.project(corners, ego_pose(), camera.intrinsics(CFG))
    assert (depth > 0).all()
    u0, v0 = np.floor(uv.min(0)).astype(int)
    u1, v1 = np.ceil(uv.max(0)).astype(int)
    hit = np.argwhere(r.labels == 0)     # (pixels, 2) rows v, cols u
    assert len(hit) > 20
    assert hit[:, 1].min() >= u0 and hit[:, 1].max() <= u1
    assert hit[:, 0].min() >= v0 and hit[:, 0].max() <= v1
    # The centre's projection is the box, whatever the face.
    centre, _ = camera.project(np.array([target[:3]]), ego_pose(), camera.intrinsics(CFG))
    assert r.labels[int(centre[0, 1]), int(centre[0, 0])] == 0


def test_depth_is_the_distance_along_the_optical_axis_to_the_face():
    wall = [20.0, 0.0, 5.0, 2.0, 40.0, 10.0, 0.0]     # a face at x = 19 m across the view
    r = shoot([wall], vehicles=0)
    seen = r.labels == 0
    assert seen.mean() > 0.3
    np.testing.assert_allclose(r.depth[seen], 19.0, rtol=1e-5)


def test_the_nearer_box_hides_the_farther_one():
    r = shoot([box(12.0, 0.0), box(24.0, 0.0, size=(4.6, 1.8, 1.2))])
    centre = r.labels[:, 40:56]
    assert (centre == 0).any() and not (centre == 1).any()   # the lower car behind is hidden
    r_alone = shoot([box(24.0, 0.0, size=(4.6, 1.8, 1.2))])
    assert (r_alone.labels == 0).any()


def test_behind_the_camera_is_not_seen_and_the_own_box_is_excluded():
    r = shoot([box(-15.0, 0.0)])
    assert not (r.labels == 0).any()
    own = box(0.0, 0.0)
    r = shoot([own, box(15.0, 0.0)], exclude=0)
    assert not (r.labels == 0).any() and (r.labels == 1).any()


def test_sky_above_ground_below_with_the_markings_of_the_map():
    r = shoot([])
    assert (r.labels[: 24 - 2] == camera.SKY).all() and np.isinf(r.depth[:22]).all()
    assert (r.labels[26:] == camera.GROUND).all()
    ground = np.full((200, 200), ASPHALT, np.uint8)
    ground[:, 100:101] = MARKING             # a line along x at y in [0, 0.1)
    striped = GroundMap(materials=ground, origin_xy=(-10.0, -10.0), cell_m=0.1)
    painted = shoot([], pose=camera.camera_pose(np.array(box(0.0, 0.0, yaw=math.pi / 2)), FRONT),
                    ground=striped)
    bright = painted.image[40].astype(int).sum(1)        # a row below the horizon
    assert bright.max() > 2 * np.median(bright)            # the line crosses it


def test_headlights_face_forward_and_tail_lights_back():
    towards = shoot([box(10.0, 0.0, yaw=math.pi)])   # a car facing the camera
    away = shoot([box(10.0, 0.0)])
    def lamps(r, rgb):
        return int((np.abs(r.image.astype(int) - rgb).max(-1) < 30).sum())
    head, tail = np.array(camera.HEADLIGHT) * 255, np.array(camera.TAIL_LIGHT) * 255
    assert lamps(towards, head) > 0 and lamps(towards, tail) == 0
    assert lamps(away, tail) > 0 and lamps(away, head) == 0


def test_noise_is_seeded_and_keyed():
    cfg = dataclasses.replace(CFG, noise_sigma=0.05)
    a, b, c = (shoot([box(15.0, 0.0)], cfg=cfg, seed=s) for s in (1, 1, 2))
    np.testing.assert_array_equal(a.image, b.image)
    assert (a.image != c.image).any()
    np.testing.assert_array_equal(a.labels, c.labels)      # noise never moves a label


def test_bad_arguments_name_what_is_wrong():
    with pytest.raises(ValueError, match="colours"):
        camera.render(np.zeros((2, 7)), np.zeros((1, 3)), 2, ego_pose(), CFG, ASPHALT_MAP,
                      np.random.default_rng(0))
    with pytest.raises(ValueError, match="exclude"):
        shoot([box(10.0, 0.0)], exclude=3)


def _corners(b: np.ndarray) -> np.ndarray:
    x, y, z, l, w, h, yaw = b
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            for sz in (-1, 1):
                dx, dy = sx * l / 2, sy * w / 2
                out.append([x + c * dx - s * dy, y + s * dx + c * dy, z + sz * h / 2])
    return np.array(out)


def test_pose_is_that_of_the_vehicle_roof():
    pose = camera.camera_pose(np.array([3.0, 4.0, 0.75, 4.6, 1.8, 1.5, 0.0]), FRONT)
    np.testing.assert_allclose(pose[:3, 3], [3.0, 4.0, 1.5])
    np.testing.assert_allclose(pose[:3, 2], [1.0, 0.0, 0.0], atol=1e-12)   # optical axis forward
    np.testing.assert_allclose(pose[:3, 0], [0.0, -1.0, 0.0], atol=1e-12)  # image x to the right
