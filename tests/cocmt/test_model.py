import numpy as np
import torch

from cocmt import CoCMT, FusionOutput, ModelConfig, QueryMessage, build_model


def pose(x, y, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 1.8], [0, 0, 0, 1]])


def test_simulator_loop_through_the_public_api():
    cfg = ModelConfig.tiny()
    model = build_model(cfg, 0).eval()
    assert isinstance(model, CoCMT)
    rng = np.random.default_rng(0)
    clouds = [(rng.random((300, 4)) * [24, 24, 3, 1] - [12, 12, 2.5, 0]).astype(np.float32) for _ in range(3)]
    poses = [pose(0, 0, 0), pose(8, 3, 0.5), pose(-6, 2, -1.0)]
    with torch.no_grad():
        det = model.detect(clouds)
        msgs = [model.message(det, i, k=5, pose=poses[i], agent_id=f"v{i}", frame=7) for i in range(3)]
        fused = model.fuse(msgs[0], msgs[1:])
    assert all(isinstance(m, QueryMessage) and m.k == 5 for m in msgs)
    assert isinstance(fused, FusionOutput) and int(fused.valid.sum()) == 15
    boxes, scores = model.boxes(fused, score_threshold=0.0)
    assert boxes.ndim == 2 and boxes.shape[1] == 7 and scores.shape == (len(boxes),)
    assert len(boxes) >= 1 and (np.diff(scores) <= 0).all()
    assert (np.abs(boxes[:, :2]) <= cfg.range_xy_m).all() and (boxes[:, 3:6] > 0).all()
    single, single_scores = model.single_boxes(det, 0, score_threshold=0.0)
    assert single.shape[1] == 7 and len(single) == len(single_scores)


def test_build_model_is_a_pure_function_of_config_and_seed():
    a, b = build_model(ModelConfig.tiny(), 5), build_model(ModelConfig.tiny(), 5)
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    state = torch.random.get_rng_state()
    build_model(ModelConfig.tiny(), 6)
    assert torch.equal(state, torch.random.get_rng_state())  # global RNG untouched


def test_post_processing_cut_is_its_own_setting_not_the_score_mask_theta():
    rng = np.random.default_rng(1)
    clouds = [(rng.random((300, 4)) * [24, 24, 3, 1] - [12, 12, 2.5, 0]).astype(np.float32) for _ in range(2)]
    base = build_model(ModelConfig.tiny(score_threshold=0.0, detection_threshold=0.0), 0).eval()
    with torch.no_grad():
        det = base.detect(clouds)
        msgs = [base.message(det, i, k=5, pose=pose(3.0 * i, 0, 0), agent_id=i, frame=0) for i in range(2)]
        fused = base.fuse(msgs[0], msgs[1:])
    _, every = base.boxes(fused)
    cut = float(np.median(every))
    strict = build_model(ModelConfig.tiny(score_threshold=0.0, detection_threshold=cut), 0).eval()
    _, kept = strict.boxes(fused)
    assert len(kept) == int((every > cut).sum()) and 0 < len(kept) < len(every)
    _, single = strict.single_boxes(det, 0)
    assert (single > cut).all()
    assert ModelConfig.paper().detection_threshold == ModelConfig.paper().score_threshold == 0.2
