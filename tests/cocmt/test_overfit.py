"""A tiny CoCMT learns a handful of synthetic two-agent frames: loss falls, AP rises.

Synthetic scenes: cars as boxes standing on the ground, points sampled on their
surfaces and on the ground, seen by an ego and one CAV in their own sensor frames
(1.8 m above ground). Targets are the union of the cars in the ego frame.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cocmt import ModelConfig, SetLoss, build_model, deep_supervision_loss
from cocmt.losses import heatmap_loss
from cocmt.evaluate import APAccumulator

SENSOR_HEIGHT_M = 1.8
STEPS = 300


def pose(x: float, y: float, yaw: float, z: float = SENSOR_HEIGHT_M) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, z], [0, 0, 0, 1]])


def surface_points(box: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n world points on the sides and roof of a box (x, y, z-centre, l, w, h, yaw)."""
    x, y, z, l, w, h, yaw = box
    local = (rng.random((n, 3)) - 0.5) * [l, w, h]
    face = rng.integers(0, 3, n)  # 0: front/back, 1: left/right, 2: roof
    half = np.array([l, w, h]) / 2
    sign = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    sign[face == 2] = 1.0
    local[np.arange(n), face] = sign[np.arange(n)] * half[face]
    c, s = np.cos(yaw), np.sin(yaw)
    return local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + [x, y, z]


def synthetic_frame(rng: np.random.Generator, range_m: float):
    cars = []
    while len(cars) < 3:
        cx, cy = rng.uniform(-range_m + 3, range_m - 3, 2)
        if all(np.hypot(cx - b[0], cy - b[1]) > 6 for b in cars) and np.hypot(cx, cy) > 4:
            cars.append(np.array([cx, cy, 0.75, 4.5, 1.9, 1.5, rng.uniform(-np.pi, np.pi)]))
    cars = np.stack(cars)  # world frame, box centre at half height
    poses = [pose(0.0, 0.0, 0.0), pose(*rng.uniform(-4, 4, 2), rng.uniform(-0.5, 0.5))]
    clouds = []
    for p in poses:
        ground = np.c_[rng.uniform(-range_m, range_m, (800, 2)) + p[:2, 3], np.zeros(800)]
        world = np.concatenate([ground] + [surface_points(b, 150, rng) for b in cars])
        local = (world - p[:3, 3]) @ p[:3, :3]  # world -> sensor frame
        clouds.append(np.c_[local, rng.random(len(local))].astype(np.float32))
    ego_boxes = cars.copy()
    ego_boxes[:, 2] -= SENSOR_HEIGHT_M  # ego sensor frame (ego pose has no yaw or offset in x, y)
    return clouds, poses, ego_boxes


@pytest.fixture
def one_thread():
    """Tiny tensors gain nothing from threads, and a second thread on a shared 2-core box
    that is already busy costs a factor 10-50 in spin waits."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.slow
def test_tiny_model_overfits_synthetic_frames(one_thread):
    torch.manual_seed(0)  # dropout is 0; this only pins anything else torch draws
    cfg = ModelConfig.tiny(dropout=0.0, num_queries=32)
    model = build_model(cfg, 0)
    rng = np.random.default_rng(0)
    frames = [synthetic_frame(rng, cfg.range_xy_m) for _ in range(4)]
    clouds = [c for f in frames for c in f[0]]  # (ego, cav) per frame
    targets = [torch.as_tensor(f[2], dtype=torch.float32) for f in frames]
    loss_fn = SetLoss(classification=cfg.classification)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-2)

    def step() -> float:
        det = model.detect(clouds)
        msgs = [[model.message(det, 2 * i + a, k=cfg.fusion_queries, pose=frames[i][1][a], agent_id=a, frame=i)
                 for a in range(2)] for i in range(len(frames))]
        fused = model.fuse_batch(msgs)
        ego = torch.arange(0, len(clouds), 2)
        terms = deep_supervision_loss(loss_fn, det.layer_codes[:, ego], det.layer_logits[:, ego],
                                      fused.layer_codes, fused.layer_logits, fused.valid, targets)
        total = terms.total + heatmap_loss(det.heatmap[ego], targets, range_xy_m=cfg.range_xy_m)
        opt.zero_grad()
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
        opt.step()
        return float(total.detach())

    def ap() -> dict[float, float]:
        model.eval()
        acc = APAccumulator()
        with torch.no_grad():
            det = model.detect(clouds)
            for i, f in enumerate(frames):
                msgs = [model.message(det, 2 * i + a, k=cfg.fusion_queries, pose=f[1][a], agent_id=a, frame=i)
                        for a in range(2)]
                boxes, scores = model.boxes(model.fuse(msgs[0], msgs[1:]))
                acc.add(boxes, scores, f[2])
        model.train()
        return acc.ap()

    ap_before = ap()
    losses = [step() for _ in range(STEPS)]
    ap_after = ap()
    first, last = np.mean(losses[:5]), np.mean(losses[-5:])
    assert last < first / 5, (first, last)
    assert ap_after[0.3] > max(ap_before[0.3], 0.0) + 0.3, (ap_before, ap_after)
    assert ap_after[0.5] > ap_before[0.5] + 0.25, (ap_before, ap_after)
