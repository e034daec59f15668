import numpy as np
import pytest
import torch

from cocmt.pillars import PillarEncoder, collate_points


def encoder(**kw):
    torch.manual_seed(0)
    return PillarEncoder(range_xy_m=3.2, z_min_m=-3.0, z_max_m=1.0, pillar_m=0.8, channels=8, **kw)


def test_collate_keeps_explicit_batch_size_with_empty_last_cloud():
    points, index, b = collate_points([np.ones((3, 4), np.float32), np.zeros((0, 4), np.float32)])
    assert b == 2 and points.shape == (3, 4) and index.tolist() == [0, 0, 0]


def test_collate_rejects_wrong_width():
    with pytest.raises(ValueError):
        collate_points([np.ones((3, 3))])


def test_point_lands_in_its_cell_and_empty_clouds_give_zero_grid():
    enc = encoder().eval()
    # x = 1.0 -> column (1.0 + 3.2) / 0.8 = 5; y = -2.0 -> row (-2.0 + 3.2) / 0.8 = 1
    pts = torch.tensor([[1.0, -2.0, -1.0, 0.5]])
    bev = enc(pts, torch.tensor([1]), 3)
    assert bev.shape == (3, 8, 8, 8)
    occupied = (bev.abs().sum(1) > 0).nonzero().tolist()
    assert occupied == [[1, 1, 5]]
    assert bev[0].abs().sum() == 0 and bev[2].abs().sum() == 0


def test_points_outside_range_are_dropped():
    enc = encoder().eval()
    pts = torch.tensor([[5.0, 0.0, -1.0, 0.5], [0.0, 0.0, 2.0, 0.5], [0.0, 0.0, -3.5, 0.5]])
    assert enc(pts, torch.zeros(3, dtype=torch.long), 1).abs().sum() == 0
    assert enc(torch.zeros(0, 4), torch.zeros(0, dtype=torch.long), 2).shape == (2, 8, 8, 8)


def test_result_does_not_depend_on_point_order():
    enc = encoder().eval()
    g = torch.Generator().manual_seed(1)
    pts = torch.rand(200, 4, generator=g) * torch.tensor([6.0, 6.0, 3.0, 1.0]) - torch.tensor([3.0, 3.0, 2.5, 0.0])
    idx = torch.randint(0, 2, (200,), generator=g)
    perm = torch.randperm(200, generator=g)
    torch.testing.assert_close(enc(pts, idx, 2), enc(pts[perm], idx[perm], 2))


def test_forward_backward():
    enc = encoder().train()
    pts = torch.rand(100, 4) * 4 - 2
    bev = enc(pts, torch.zeros(100, dtype=torch.long), 1)
    bev.sum().backward()
    assert enc.linear.weight.grad is not None and enc.linear.weight.grad.abs().sum() > 0


def test_eval_folds_batch_norm_without_changing_the_result():
    enc = encoder().train()
    pts = torch.rand(500, 4) * 6 - 3
    idx = torch.zeros(500, dtype=torch.long)
    for _ in range(3):  # move the running statistics away from their start
        enc(pts * 1.5 + 0.2, idx, 1)
    with torch.no_grad():
        torch.nn.init.uniform_(enc.norm.weight, 0.5, 2.0)
        torch.nn.init.uniform_(enc.norm.bias, -0.5, 0.5)
    enc.eval()
    folded = enc(pts, idx, 1)
    # the same pillar net, unfolded: train-mode code path with eval statistics
    enc.norm.eval()
    enc.train()
    enc.norm.eval()
    unfolded = enc(pts, idx, 1)
    torch.testing.assert_close(folded, unfolded, atol=1e-5, rtol=1e-5)
