"""Feature-map fusion: warping by poses, AttFuse per cell, one agent alone, compression."""

import math

import numpy as np
import torch

from cocmt.config import ModelConfig
from cocmt.mapfusion import attention_fuse, cell_centres, confident_cells, warp_maps
from cocmt.model import build_model

RANGE_M, SIDE = 51.2, 32
CELL_M = 2 * RANGE_M / SIDE


def transform(dx: float, dy: float, yaw: float) -> torch.Tensor:
    t = torch.eye(4)
    t[:2, :2] = torch.tensor([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    t[:2, 3] = torch.tensor([dx, dy])
    return t


def one_hot(row: int, col: int, channels: int = 3) -> torch.Tensor:
    m = torch.zeros(1, channels, SIDE, SIDE)
    m[0, :, row, col] = torch.arange(1.0, channels + 1)
    return m


def test_a_translation_of_two_cells_moves_a_cell_two_columns_and_leaves_the_edge_unheld():
    maps, held = warp_maps(one_hot(10, 7), torch.ones(1, SIDE, SIDE, dtype=torch.bool),
                           transform(2 * CELL_M, 0.0, 0.0)[None], RANGE_M)
    hot = (maps[0].abs().sum(0) > 0).nonzero().tolist()
    assert hot == [[10, 9]]
    torch.testing.assert_close(maps[0, :, 10, 9], torch.tensor([1.0, 2.0, 3.0]))
    assert not held[0, :, :2].any() and held[0, :, 2:].all()   # the sender's grid ends there


def test_a_quarter_turn_moves_a_cell_where_the_rotation_puts_its_centre():
    row, col = 5, 20
    x, y = cell_centres(SIDE, RANGE_M)[row, col].tolist()
    maps, held = warp_maps(one_hot(row, col), torch.ones(1, SIDE, SIDE, dtype=torch.bool),
                           transform(0.0, 0.0, math.pi / 2)[None], RANGE_M)
    # (x, y) in the sender's frame is (-y, x) in the ego's
    want_col = round((-y + RANGE_M) / CELL_M - 0.5)
    want_row = round((x + RANGE_M) / CELL_M - 0.5)
    hot = (maps[0].abs().sum(0) > 1e-6).nonzero().tolist()
    assert hot == [[want_row, want_col]]
    torch.testing.assert_close(maps[0, :, want_row, want_col], torch.tensor([1.0, 2.0, 3.0]))
    assert held.all()


def test_cells_the_sender_did_not_send_stay_unheld_after_the_warp():
    present = torch.zeros(1, SIDE, SIDE, dtype=torch.bool)
    present[0, 4:9, 4:9] = True
    _, held = warp_maps(torch.rand(1, 3, SIDE, SIDE), present, torch.eye(4)[None], RANGE_M)
    assert torch.equal(held, present)


def test_attfuse_weights_each_holder_by_its_dot_product_with_the_ego():
    c = 4
    maps = torch.zeros(1, 3, c, SIDE, SIDE)
    ego, cav, other = torch.tensor([1.0, 0, 2, 0]), torch.tensor([0.5, 1, 0, 0]), torch.tensor([3.0, 0, 0, 1])
    maps[0, 0, :, 2, 3], maps[0, 1, :, 2, 3], maps[0, 2, :, 2, 3] = ego, cav, other
    present = torch.ones(1, 3, SIDE, SIDE, dtype=torch.bool)
    present[0, 2, 2, 3] = False                    # the third agent does not hold the cell
    fused = attention_fuse(maps, present)
    scores = torch.stack([ego @ ego, ego @ cav]) / math.sqrt(c)
    w = torch.softmax(scores, 0)
    torch.testing.assert_close(fused[0, :, 2, 3], w[0] * ego + w[1] * cav)


def test_confident_cells_are_the_top_of_the_heatmap():
    heat = torch.randn(SIDE, SIDE, generator=torch.Generator().manual_seed(0))
    top = confident_cells(heat, 10)
    assert len(top) == 10 and set(top.tolist()) == set(heat.flatten().topk(10).indices.tolist())
    assert len(confident_cells(heat, 5000)) == SIDE * SIDE and len(confident_cells(heat, 0)) == 0


def test_one_agent_alone_is_its_own_map_through_the_same_layers():
    cfg = ModelConfig.tiny(query_init="heatmap", map_fusion=True, map_ratios=(4,), refine_points=8)
    model = build_model(cfg, generator=3).eval()
    rng = np.random.default_rng(0)
    cloud = np.c_[rng.uniform(-12, 12, (2000, 2)), rng.uniform(-2.5, 0.5, 2000),
                  rng.uniform(0, 1, 2000)].astype(np.float32)
    with torch.no_grad():
        own = model.detect([torch.from_numpy(cloud)])
        side = own.tokens.shape[-1]
        points = torch.from_numpy(cloud)
        batch_index = torch.zeros(len(cloud), dtype=torch.long)
        alone = model.maps(own.tokens[:, None], torch.ones(1, 1, side, side, dtype=torch.bool),
                           torch.eye(4)[None, None], points, batch_index)
        # a CAV whose map never arrived changes nothing either
        silent = model.maps(torch.cat([own.tokens[:, None], torch.rand_like(own.tokens)[:, None]], 1),
                            torch.cat([torch.ones(1, 1, side, side, dtype=torch.bool),
                                       torch.zeros(1, 1, side, side, dtype=torch.bool)], 1),
                            torch.stack([torch.eye(4), transform(3.0, 1.0, 0.4)])[None],
                            points, batch_index)
    # the map layers start as the detector's own: the same boxes as stage 1 alone
    torch.testing.assert_close(alone.layer_codes, own.layer_codes)
    torch.testing.assert_close(alone.scores, own.scores)
    torch.testing.assert_close(silent.layer_codes, own.layer_codes)
    code = model.maps.compressor(4).encode(own.tokens)
    assert code.shape == (1, cfg.width // 4, side, side)
    assert model.maps.compressor(4).decode(code).shape == own.tokens.shape


def test_a_cavs_cloud_turned_to_the_egos_heading_and_shifted_lands_where_the_poses_put_it():
    from cocmt.boxes import relative_pose
    from cocmt.mapfusion import map_transform, turned_to

    def pose(x, y, yaw):
        p = np.eye(4)
        p[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        p[:2, 3] = x, y
        return p

    ego, cav = pose(100.0, 50.0, 0.3), pose(104.0, 47.0, 1.9)
    points = torch.tensor([[5.0, 2.0, -1.0, 0.5], [-3.0, 7.0, 0.2, 0.1]])
    turned = turned_to(points, cav, ego)
    moved = turned.numpy()[:, :2] + map_transform(cav, ego)[:2, 3]
    exact = (relative_pose(cav, ego) @ np.c_[points[:, :3].numpy(), np.ones(2)].T).T[:, :2]
    np.testing.assert_allclose(moved, exact, atol=1e-5)
    torch.testing.assert_close(turned[:, 2:], points[:, 2:])       # height and intensity kept
    assert turned_to(points, ego, ego) is points

