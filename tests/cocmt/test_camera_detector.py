"""CMT-C: image tokens with ray positions, lifted queries, and camera queries in the LiDAR's fusion."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from cocmt import ModelConfig, build_model
from cocmt.camera_detector import DEPTH_PRIOR_M
from cocmt.camera_position import lid_depths, lift, pixel_rays, token_pixels
from cocmt.image_backbone import STRIDE, ImageBackbone

CFG = ModelConfig.tiny(camera_detector=True, range_xy_m=25.6)   # holds the 20 m depth prior
K = torch.tensor([[32.0, 0.0, 32.0], [0.0, 32.0, 16.0], [0.0, 0.0, 1.0]])   # 64 x 32, 90 degrees


def optical_to_sensor(yaw: float, height: float = 0.1) -> torch.Tensor:
    """A camera looking along ``yaw`` (counter-clockwise from the sensor's x), ``height`` above it."""
    # optical (x right, y down, z forward) -> body (x forward, y left, z up), then the yaw.
    optical = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    c, s = math.cos(yaw), math.sin(yaw)
    turn = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = torch.eye(4)
    out[:3, :3] = turn @ optical
    out[2, 3] = height
    return out


def four_cameras(batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    poses = torch.stack([optical_to_sensor(y) for y in (0.0, math.pi / 2, math.pi, -math.pi / 2)])
    return K.expand(batch, 4, 3, 3).clone(), poses.expand(batch, 4, 4, 4).clone()


@given(st.floats(-30.0, 30.0), st.floats(-30.0, 30.0), st.floats(-2.0, 1.0), st.floats(-math.pi, math.pi))
@settings(max_examples=50)
def test_lift_inverts_the_projection(x, y, z, yaw):
    t = optical_to_sensor(yaw)
    point = torch.tensor([x, y, z], dtype=torch.float32)
    cam = t[:3, :3].T @ (point - t[:3, 3])            # sensor -> camera
    if cam[2] < 0.5:
        return                                          # behind or at the camera
    pixel = (K @ (cam / cam[2]))[:2]
    back = lift(pixel, cam[2], K, t)
    torch.testing.assert_close(back, point, atol=1e-3, rtol=1e-4)


def test_token_rays_pass_through_their_pixels_at_lid_depths():
    d = lid_depths(8, 1.0, 75.0)
    assert d[0] == 1.0 and (d.diff() > 0).all() and (d.diff().diff() > 0).all()   # denser near
    pixels = token_pixels(4, 8, STRIDE)
    assert pixels.shape == (4, 8, 2) and pixels[0, 0].tolist() == [4.0, 4.0] and pixels[3, 7].tolist() == [60.0, 28.0]
    rays = pixel_rays(pixels, K)
    assert torch.allclose(rays[..., 2], torch.ones(4, 8))
    model = build_model(CFG, 0)
    intrinsics, poses = four_cameras(1)
    pts = model.camera.key_position.points(pixels, intrinsics, poses)     # (1, 4, 4, 8, K, 3) normalised
    assert pts.shape == (1, 4, 4, 8, len(model.camera.key_position.depths), 3)
    assert pts.min() >= 0.0 and pts.max() <= 1.0
    # Unclamped, the points of the front camera's centre-right token run straight out along +x.
    span = 2 * CFG.range_xy_m
    near = pts[0, 0, 2, 4, 0] * torch.tensor([span, span, CFG.z_max_m - CFG.z_min_m]) + \
        torch.tensor([-CFG.range_xy_m, -CFG.range_xy_m, CFG.z_min_m])
    assert near[0] == pytest.approx(1.0, abs=1e-4)                           # depth 1 m ahead
    assert near[1] == pytest.approx(-(36.0 - 32.0) / 32.0, abs=1e-4)         # right of the axis


def test_image_backbone_keeps_stride_8():
    net = ImageBackbone(channels=(8, 8, 16, 16), layers=(0, 1, 1), out_channels=24)
    out = net(torch.zeros(3, 3, 32, 64))
    assert out.shape == (3, 24, 4, 8)
    with pytest.raises(AssertionError):
        net(torch.zeros(1, 3, 40, 64))


def test_camera_detector_outputs_the_lidar_detectors_shapes_with_lifted_queries():
    model = build_model(CFG, 0).eval()
    intrinsics, poses = four_cameras(2)
    images = torch.randint(0, 256, (2, 4, 32, 64, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        out = model.detect_images(images, intrinsics, poses)
    q, layers = CFG.num_queries, CFG.decoder_layers
    assert out.layer_codes.shape == (layers, 2, q, 8) and out.layer_logits.shape == (layers, 2, q, CFG.num_logits)
    assert out.queries.shape == (2, q, CFG.width) and out.centres.shape == (2, q, 3)
    assert out.image_heat.shape == (2, 4, 4, 8) and out.image_place.shape == (2, 4, 4, 8, 3)
    # At initialisation every token places its centre on its pixel centre at the depth
    # prior, so every query's box starts on such a point (where the range holds it).
    pixels = token_pixels(4, 8, STRIDE).view(-1, 2)
    starts = torch.stack([lift(pixels, torch.full((32,), DEPTH_PRIOR_M), K, p) for p in poses[0]])   # (4, 32, 3)
    inside = starts[..., :2].abs().amax(-1) < CFG.range_xy_m
    reachable = starts[inside]
    dist = torch.cdist(out.centres[0, :, :2], reachable[:, :2]).min(1).values
    assert (dist < 2.0).float().mean() > 0.5       # the first layer's deltas move them a little


def test_gradients_reach_the_image_backbone():
    model = build_model(CFG, 0).train()
    intrinsics, poses = four_cameras(1)
    images = torch.rand(1, 4, 32, 64, 3, generator=torch.Generator().manual_seed(1))
    out = model.detect_images(images, intrinsics, poses)
    (out.layer_codes.square().mean() + out.layer_logits.mean() + out.image_heat.mean()
     + out.image_place.mean()).backward()
    for name in ("backbone.stem.0.weight", "key_position.mlp.0.weight", "centre.heat.0.weight",
                 "decoder.layers.0.cross_attn.k_proj.weight"):
        grad = dict(model.camera.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name


def test_a_camera_query_is_scored_by_its_class_head_or_by_the_token_that_seeded_it():
    from cocmt.heads import foreground_scores

    intrinsics, poses = four_cameras(1)
    images = torch.rand(1, 4, 32, 64, 3, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        outs = {s: build_model(ModelConfig.tiny(camera_detector=True, range_xy_m=25.6, camera_score=s), 0)
                .eval().detect_images(images, intrinsics, poses) for s in ("decoder", "centre")}
    decoder, centre = outs["decoder"], outs["centre"]
    torch.testing.assert_close(decoder.layer_codes, centre.layer_codes)     # the same queries and boxes
    torch.testing.assert_close(decoder.scores, foreground_scores(decoder.layer_logits[-1], "focal"))
    q = centre.scores.shape[1]
    torch.testing.assert_close(centre.scores, centre.image_heat.flatten(1).topk(q).values.sigmoid())
    assert not torch.allclose(centre.scores, decoder.scores)


def test_a_camera_agents_queries_fuse_with_a_lidar_agents():
    # Untrained scores sit below the score mask's theta: without it the slots attend.
    model = build_model(ModelConfig.tiny(camera_detector=True, range_xy_m=25.6, use_score_mask=False), 0).eval()
    rng = np.random.default_rng(0)
    clouds = [(rng.random((300, 4)) * [24, 24, 3, 1] - [12, 12, 2.5, 0]).astype(np.float32)]
    intrinsics, poses = four_cameras(1)
    images = torch.randint(0, 256, (1, 4, 32, 64, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(2))
    ego_pose, cam_pose = np.eye(4), np.eye(4)
    cam_pose[:3, 3] = [6.0, 2.0, 0.0]
    with torch.no_grad():
        lidar = model.detect(clouds)
        camera = model.detect_images(images, intrinsics, poses)
        ego = model.message(lidar, 0, pose=ego_pose, agent_id="ego", frame=3)
        sent = model.message(camera, 0, pose=cam_pose, agent_id="cam", frame=3, k=5)
        fused = model.fuse(ego, [sent])
        alone = model.fuse(ego)
    assert sent.queries.shape == (5, CFG.width) and sent.centres.shape == (5, 3)
    assert int(fused.valid.sum()) == ego.k + 5 and int(alone.valid.sum()) == ego.k
    assert not torch.equal(fused.scores[0][: ego.k], alone.scores[0][: ego.k])   # the ego's slots read the camera's


def test_a_model_without_a_camera_detector_says_so():
    model = build_model(ModelConfig.tiny(), 0)
    intrinsics, poses = four_cameras(1)
    with pytest.raises(ValueError, match="camera detector"):
        model.detect_images(torch.zeros(1, 4, 32, 64, 3), intrinsics, poses)
    # Adding the camera detector draws the same LiDAR detector and fusion.
    with_camera = build_model(CFG, 0).state_dict()
    for key, value in model.state_dict().items():
        assert torch.equal(value, with_camera[key]), key


def test_image_centre_targets_lift_back_to_the_vehicles_the_cameras_see():
    from cocmt.image_centres import image_centre_loss, image_centre_targets

    intrinsics, poses = four_cameras(1)
    intrinsics, poses = intrinsics[0], poses[0]
    centres = torch.tensor([[12.0, 1.5, -1.0],     # ahead, seen by the front camera
                            [-9.0, -0.5, -1.0],    # behind, seen by the rear camera
                            [14.0, -2.0, -1.0],    # ahead but hidden
                            [0.0, 11.0, -1.0]])    # to the left; the front camera's image plane
    visible = torch.tensor([[True, False, False, False], [False, False, True, False],
                            [False, False, False, False], [True, True, False, False]])
    t = image_centre_targets(centres, visible, intrinsics, poses, height=4, width=8, stride=STRIDE)
    pairs = sorted(zip(t.camera.tolist(), range(len(t.camera))))
    assert [c for c, _ in pairs] == [0, 1, 2]     # front sees #0, left sees #3, rear sees #1
    assert t.heat.shape == (4, 4, 8) and int((t.heat == 1.0).sum()) == 3
    assert float(t.heat[3].max()) == 0.0            # the right camera sees nothing
    pixels = token_pixels(4, 8, STRIDE)
    expected = {0: centres[0], 1: centres[3], 2: centres[1]}
    for p in range(3):
        cam = int(t.camera[p])
        px = pixels[t.row[p], t.col[p]] + t.offset[p] * STRIDE
        back = lift(px, t.log_depth[p].exp(), intrinsics[cam], poses[cam])   # the detector's lift
        torch.testing.assert_close(back, expected[cam], atol=1e-4, rtol=1e-4)
    # A head that predicts the targets pays no placement loss and a small heat loss.
    logits = torch.where(t.heat == 1.0, torch.tensor(8.0), torch.tensor(-8.0))
    place = torch.zeros(4, 4, 8, 3)
    place[t.camera, t.row, t.col] = torch.cat([t.offset, t.log_depth[:, None]], -1)
    heat_loss, place_loss = image_centre_loss(logits, place, t)
    assert float(place_loss) == 0.0 and float(heat_loss) < 0.05
    worse, _ = image_centre_loss(torch.zeros_like(logits), place, t)
    assert float(worse) > 10 * float(heat_loss)


def test_every_token_a_vehicle_covers_points_to_its_centre():
    from cocmt.image_centres import image_centre_loss, image_centre_targets

    intrinsics, poses = four_cameras(1)
    intrinsics, poses = intrinsics[0], poses[0]
    centres = torch.tensor([[12.0, 1.5, -1.0], [20.0, -3.0, -1.0]])   # both ahead, in the front camera
    visible = torch.tensor([[True, False, False, False], [True, False, False, False]])
    owners = torch.full((4, 32, 64), -1)
    owners[0, 8:24, 8:24] = 0          # vehicle 0 covers 2 x 2 tokens whole
    owners[0, 8:10, 40:47] = 1         # vehicle 1: 14 of token (1, 5)'s 64 pixels, under a quarter
    owners[0, 16:32, 48:56] = 1        # and tokens (2, 6), (3, 6) whole
    t = image_centre_targets(centres, visible, intrinsics, poses, height=4, width=8, stride=STRIDE,
                             owners=owners)
    assert sorted(map(tuple, t.dense.tolist())) == [(0, 1, 1), (0, 1, 2), (0, 2, 1), (0, 2, 2),
                                                     (0, 2, 6), (0, 3, 6)]
    pixels = token_pixels(4, 8, STRIDE)
    d = t.dense
    back = lift(pixels[d[:, 1], d[:, 2]] + t.dense_place[:, :2] * STRIDE, t.dense_place[:, 2].exp(),
                intrinsics[d[:, 0]], poses[d[:, 0]])
    owner = (d[:, 2] > 4).long()       # vehicle 1's tokens lie right of column 4
    torch.testing.assert_close(back, centres[owner], atol=1e-4, rtol=1e-4)
    # Each vehicle weighs half, however many tokens it covers.
    torch.testing.assert_close(t.dense_weight[owner == 0].sum(), torch.tensor(0.5))
    torch.testing.assert_close(t.dense_weight[owner == 1].sum(), torch.tensor(0.5))
    # The dense tokens add their error to the placement loss; the centres alone pay none.
    logits = torch.where(t.heat == 1.0, torch.tensor(8.0), torch.tensor(-8.0))
    place = torch.zeros(4, 4, 8, 3)
    place[t.camera, t.row, t.col] = torch.cat([t.offset, t.log_depth[:, None]], -1)
    _, loss = image_centre_loss(logits, place, t)
    expected = ((place[d[:, 0], d[:, 1], d[:, 2]] - t.dense_place).abs().sum(-1) * t.dense_weight).sum()
    assert float(expected) > 0.1
    torch.testing.assert_close(loss, expected)
    place[d[:, 0], d[:, 1], d[:, 2]] = t.dense_place
    assert float(image_centre_loss(logits, place, t)[1]) == 0.0
