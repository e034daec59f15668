import numpy as np
import torch

from cocmt.boxes import BOX_DIM
from cocmt.config import ModelConfig
from cocmt.detector import build_detector
from cocmt.heads import boxes_to_codes, codes_to_boxes
from cocmt.pillars import collate_points
from cocmt.refine import _HASH, build_refiner

CFG = ModelConfig.tiny(refine_points=16)


def clouds(n: int, points: int = 300, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    lo, hi = np.array([-12.0, -12.0, -2.5, 0.0]), np.array([12.0, 12.0, 0.5, 1.0])
    return [(rng.random((points, 4)) * (hi - lo) + lo).astype(np.float32) for _ in range(n)]


def refiner(points: int = 16):
    return build_refiner(width=32, points=points, hidden=16, num_logits=1, range_xy_m=12.8,
                         z_min_m=-3.0, z_max_m=1.0, softmax=False)


def random_boxes(q: int, seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    boxes = np.column_stack([rng.uniform(-10, 10, (q, 2)), rng.uniform(-1.5, -0.5, q),
                             rng.uniform(1.0, 6.0, q), rng.uniform(0.8, 2.5, q), rng.uniform(1.0, 3.0, q),
                             rng.uniform(-np.pi, np.pi, q)])
    assert boxes.shape == (q, BOX_DIM)
    return torch.tensor(boxes, dtype=torch.float32)


def brute_force(cloud: np.ndarray, box: np.ndarray, m: int, margin: float = 0.5,
                clearance: float = 0.2) -> set[int]:
    """The M points of smallest hash among those in the grown box, by a plain loop."""
    x, y, z, length, width, height, yaw = box
    chosen = []
    for index, (px, py, pz, _) in enumerate(cloud):
        dx, dy, dz = px - x, py - y, pz - z
        along = dx * np.cos(yaw) + dy * np.sin(yaw)
        across = -dx * np.sin(yaw) + dy * np.cos(yaw)
        if (abs(along) <= length / 2 + margin and abs(across) <= width / 2 + margin
                and clearance - height / 2 <= dz <= height / 2 + margin):
            chosen.append(((index * _HASH) % 2**32, index))
    return {index for _, index in sorted(chosen)[:m]}


def test_gather_finds_exactly_the_points_in_each_grown_box():
    r = refiner(points=16)
    cs = clouds(2, points=400, seed=5)
    boxes = torch.stack([random_boxes(10, 1), random_boxes(10, 2)])  # (B, Q, 7)
    points, batch_index, _ = collate_points(cs)
    feats, found = r.gather(boxes_to_codes(boxes), points, batch_index)
    assert feats.shape == (2, 10, 16, 6) and found.shape == (2, 10, 16)
    hits = 0
    for b, cloud in enumerate(cs):
        for q in range(10):
            box = boxes[b, q].double().numpy()
            expected = brute_force(cloud, box, 16)
            got = feats[b, q][found[b, q]]  # (n, 6): offsets x, y, z, along, across, intensity
            assert len(got) == len(expected), (b, q)
            hits += len(expected)
            want = torch.tensor(cloud[sorted(expected)][:, :3] - box[:3], dtype=torch.float32)
            order = lambda t: t[torch.argsort(t[:, 0] * 1e4 + t[:, 1])]  # noqa: E731
            torch.testing.assert_close(order(got[:, :3]), order(want), atol=1e-4, rtol=0)
            assert (got[:, 3].abs() <= box[3] / 2 + 0.5 + 1e-4).all()
    assert hits > 40  # the boxes do hold points: the test is not vacuous
    assert not feats[~found].any()  # empty slots carry zeros


def test_refined_boxes_equal_the_decoder_boxes_at_initialisation():
    det = build_detector(CFG, 0).eval()
    with torch.no_grad():  # a trained-looking last head: non-zero centre offsets
        for p in det.heads[-1].parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1)))
    det.refiner.start_from(det.heads[-1])
    with torch.no_grad():
        out = det(clouds(2))
    assert out.layer_codes.shape[0] == CFG.decoder_layers + 2
    decoder = codes_to_boxes(out.layer_codes[-3])
    for layer in (-2, -1):  # the message head on x' and the refined boxes
        torch.testing.assert_close(codes_to_boxes(out.layer_codes[layer]), decoder, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(out.layer_logits[layer], out.layer_logits[-3])
    torch.testing.assert_close(out.centres, out.layer_codes[-1, ..., :3])


def test_refinement_learns_from_points_and_leaves_the_base_untouched_when_frozen():
    det = build_detector(CFG, 0).train()
    det.frozen_base = True
    out = det(clouds(2))
    (out.layer_codes.sum() + out.layer_logits.sum() + out.heatmap.sum()).backward()
    grads = {n: p.grad for n, p in det.named_parameters()}
    for name in ("refiner.update.2.weight", "refiner.residual.4.weight"):
        assert grads[name] is not None and grads[name].abs().sum() > 0, name
    assert grads["pillars.linear.weight"] is None and grads["heads.1.size.0.weight"] is None


def test_configs_stored_before_the_refiner_load_without_one():
    stored = ModelConfig.tiny().to_dict()
    del stored["refine_points"]
    cfg = ModelConfig.from_dict(stored)
    assert cfg.refine_points == 0 and build_detector(cfg, 0).refiner is None


def test_a_residual_moves_a_box_in_its_own_frame():
    from cocmt.refine import apply_residual

    box = torch.tensor([[10.0, -4.0, -1.0, 4.0, 2.0, 1.5, np.pi / 2]], dtype=torch.float32)  # facing +y
    residual = torch.tensor([[1.0, 0.5, 0.1, np.log(1.5), 0.0, 0.0, 0.2]], dtype=torch.float32)
    moved = apply_residual(boxes_to_codes(box), residual)
    want = torch.tensor([[9.5, -3.0, -0.9, 6.0, 2.0, 1.5, np.pi / 2 + 0.2]], dtype=torch.float32)  # along +y, across -x
    torch.testing.assert_close(codes_to_boxes(moved), want, atol=1e-5, rtol=1e-5)


def crowded_choice(cloud: np.ndarray, box: np.ndarray, m: int, margin: float = 0.5,
                   clearance: float = 0.2, cell: float = 0.8, cap: int = 1024) -> set[int]:
    """A box whose bounding square holds more than ``cap`` points reads ``cap`` evenly
    spaced slots of them (cells row-major, each cell's points in cloud order); of those
    inside the grown box, the ``m`` of smallest hash. By plain loops."""
    x, y, z, length, width, height, yaw = box
    low = cloud[:, :2].min(0)
    cells = ((cloud[:, :2] - low) / cell).astype(np.int64)
    reach = min(np.hypot(length, width) / 2 + margin, 8.0)
    first = np.floor((np.array([x, y]) - reach - low) / cell).astype(int)
    last = np.floor((np.array([x, y]) + reach - low) / cell).astype(int)
    window = [i for cy in range(first[1], last[1] + 1) for cx in range(first[0], last[0] + 1)
              for i in np.flatnonzero((cells[:, 0] == cx) & (cells[:, 1] == cy))]
    total = len(window)
    assert total > cap, total  # the case under test
    chosen = []
    for index in (window[s * total // cap] for s in range(cap)):
        px, py, pz, _ = cloud[index]
        dx, dy, dz = px - x, py - y, pz - z
        along = dx * np.cos(yaw) + dy * np.sin(yaw)
        across = -dx * np.sin(yaw) + dy * np.cos(yaw)
        if (abs(along) <= length / 2 + margin and abs(across) <= width / 2 + margin
                and clearance - height / 2 <= dz <= height / 2 + margin):
            chosen.append(((int(index) * _HASH) % 2**32, int(index)))
    return {index for _, index in sorted(chosen)[:m]}


def test_a_crowded_box_reads_evenly_spaced_candidates_of_its_window():
    r = refiner(points=16)
    rng = np.random.default_rng(7)
    cs = [np.c_[rng.uniform(-6, 6, (n, 2)), rng.uniform(-2.0, 0.0, n), rng.random(n)].astype(np.float32)
          for n in (6000, 300)]  # a dense cloud and a sparse one, in one batch
    boxes = torch.tensor([[[0.3, -0.2, -1.0, 4.5, 1.9, 1.6, 0.4], [2.0, 2.0, -1.0, 4.0, 1.8, 1.5, -1.0]],
                          [[0.0, 0.0, -1.0, 4.5, 1.9, 1.6, 0.0], [9.0, 9.0, -1.0, 4.0, 1.8, 1.5, 0.0]]])
    points, batch_index, _ = collate_points(cs)
    feats, found = r.gather(boxes_to_codes(boxes), points, batch_index)
    for q in range(2):  # the dense cloud's boxes are crowded; the sparse one's are not
        box = boxes[0, q].double().numpy()
        want = crowded_choice(cs[0], box, 16)
        got = feats[0, q][found[0, q]]
        assert len(got) == len(want) == 16
        expect = torch.tensor(cs[0][sorted(want)][:, :3] - box[:3], dtype=torch.float32)
        order = lambda t: t[torch.argsort(t[:, 0] * 1e4 + t[:, 1])]  # noqa: E731
        torch.testing.assert_close(order(got[:, :3]), order(expect), atol=1e-4, rtol=0)
    assert len(feats[1, 0][found[1, 0]]) == len(brute_force(cs[1], boxes[1, 0].double().numpy(), 16))
    assert not found[1, 1].any()  # a box beyond its cloud's points finds none
