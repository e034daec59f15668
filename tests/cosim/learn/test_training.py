from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from cocmt.checkpoint import load_checkpoint
from cosim.core.config import load_scenario
from cosim.learn.dataset import export
from cosim.core.errors import ModelLoadError
from cosim.learn.training import TrainConfig, lr_factor, train

SCENARIO = Path(__file__).resolve().parents[3] / "scenarios" / "intersection.yaml"
TINY = {"preset": "tiny", "max_agents": 5, "fusion_queries": 12, "range_xy_m": 25.6}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("train-data")
    export(load_scenario(SCENARIO, {"lidar.beams": 8, "traffic.warmup": "30s"}), out, frames=6, seed=1)
    return out


def _cfg(**kw):
    base = dict(stage=1, steps=4, batch=2, warmup_steps=1, val_every=0, model=TINY, seed=3)
    if kw.get("stage") in (2, 3):
        base["model"] = {}  # stages 2, 3 take their sizes from --init; settings here add weights
    base.update(kw)
    return TrainConfig(**base)


def test_warmup_then_cosine():
    cfg = TrainConfig(steps=100, warmup_steps=10)
    assert lr_factor(0, cfg) == pytest.approx(0.1)
    assert lr_factor(9, cfg) == pytest.approx(1.0)
    assert lr_factor(55, cfg) == pytest.approx(0.5)
    assert lr_factor(100, cfg) == pytest.approx(0.0)


@pytest.mark.sumo
@pytest.mark.slow
def test_resume_continues_exactly(data, tmp_path):
    straight = train(_cfg(), [data], tmp_path / "a")
    train(_cfg(), [data], tmp_path / "b", stop_after_s=0.0)          # stops after one step
    log = pd.read_csv(tmp_path / "b" / "log.csv")
    assert list(log.step) == [1] and not (tmp_path / "b" / "model.pt").exists()
    resumed = train(_cfg(), [data], tmp_path / "b", resume=True)
    a, b = load_checkpoint(straight).model.state_dict(), load_checkpoint(resumed).model.state_dict()
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert list(pd.read_csv(tmp_path / "b" / "log.csv").step) == [1, 2, 3, 4]
    meta = load_checkpoint(resumed).metadata
    assert meta["steps"] == 4 and meta["data"]["frames"] == 6 and meta["data"]["samples_seen"] == 8
    # the data are named by what made them, never by where they lay on the machine
    (described,) = meta["data"]["datasets"]
    assert described["scenario"] == "intersection" and described["seed"] == 1
    assert described["frames"] == 6 and str(data) not in repr(meta)


@pytest.mark.sumo
@pytest.mark.slow
def test_stage2_trains_fusion_only_from_stage1(data, tmp_path):
    stage1 = train(_cfg(), [data], tmp_path / "s1")
    stage2 = train(_cfg(stage=2, steps=3, val_every=3, val_frames=2), [data], tmp_path / "s2",
                   init=stage1, val=[data])
    before, after = load_checkpoint(stage1).model, load_checkpoint(stage2).model
    det_b, det_a = before.detector.state_dict(), after.detector.state_dict()
    assert all(torch.equal(det_b[k], det_a[k]) for k in det_b)          # frozen detector
    fus_b, fus_a = before.fusion.state_dict(), after.fusion.state_dict()
    assert any(not torch.equal(fus_b[k], fus_a[k]) for k in fus_b)      # fusion learned
    log = pd.read_csv(tmp_path / "s2" / "log.csv")
    assert {"single", "val_ap50"} <= set(log.columns) and log.val_ap50.notna().sum() == 1


@pytest.mark.sumo            # the module's data fixture exports a SUMO run
def test_bad_state_and_missing_init_are_clear_errors(data, tmp_path):
    (tmp_path / "last.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ModelLoadError, match="cannot resume"):
        train(_cfg(), [data], tmp_path, resume=True)
    with pytest.raises(Exception, match="--init"):
        train(_cfg(stage=2), [data], tmp_path / "x")


def test_detector_head_warm_start_puts_fused_boxes_on_the_stage1_centres():
    import numpy as np

    from cocmt.config import ModelConfig
    from cocmt.model import build_model
    from cosim.learn.training import copy_detector_head

    model = build_model(ModelConfig.tiny(), 4).eval()
    with torch.no_grad():  # a trained-looking head: non-zero centre offsets to be dropped
        for p in model.detector.heads[-1].parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1)))
    copy_detector_head(model)
    source = model.detector.heads[-1].state_dict()
    for head in model.fusion.eqformer.heads:
        for key, value in head.state_dict().items():
            if key.startswith(("center.2", "height.2")):
                assert not value.any(), key
            else:
                assert torch.equal(value, source[key]), key
    rng = np.random.default_rng(0)
    cloud = (rng.random((400, 4)) * [20, 20, 3, 1] - [10, 10, 2.5, 0]).astype(np.float32)
    with torch.no_grad():
        det = model.detect([cloud])
        msg = model.message(det, 0, pose=np.eye(4), agent_id=0, frame=0, k=6)
        fused = model.fuse(msg)
    got = fused.layer_codes[:, 0, fused.valid[0], :3]           # (layers, 6, 3)
    assert torch.allclose(got, msg.centres.expand_as(got), atol=1e-3)


def test_an_unknown_cohead_init_and_quality_assign_in_stage_1_are_clear_errors():
    from cosim.core.errors import ConfigError

    with pytest.raises(ConfigError, match="cohead_init"):
        TrainConfig(cohead_init="ego")
    with pytest.raises(ConfigError, match="quality_assign: only stage 2"):
        TrainConfig(stage=1, quality_assign=True)
    with pytest.raises(ConfigError, match="bag_assign: only stage 2"):
        TrainConfig(stage=1, bag_assign=True)
    with pytest.raises(ConfigError, match="exclude each other"):
        TrainConfig(stage=2, bag_assign=True, quality_assign=True)


@pytest.mark.sumo
@pytest.mark.slow
def test_log_keeps_one_header_when_validation_rows_come_later(data, tmp_path):
    cfg = _cfg(steps=3, val_every=3, val_frames=1)
    train(cfg, [data], tmp_path, val=[data], stop_after_s=0.0)      # step 1: no validation yet
    train(cfg, [data], tmp_path, val=[data], resume=True)           # steps 2-3, validation at 3
    log = pd.read_csv(tmp_path / "log.csv")
    assert list(log.step) == [1, 2, 3]
    assert log.val_ap30.isna().tolist() == [True, True, False]
    assert log.loss.notna().all()


@pytest.mark.sumo
@pytest.mark.slow
def test_stage2_detector_cache_changes_nothing_but_time(data, tmp_path):
    stage1 = train(_cfg(), [data], tmp_path / "s1")
    runs = {flag: train(_cfg(stage=2, steps=9, cache_detector=flag), [data], tmp_path / f"s2-{flag}",
                        init=stage1) for flag in (True, False)}   # 3 passes over 6 frames
    a, b = (load_checkpoint(runs[f]).model.state_dict() for f in (True, False))
    assert all(torch.equal(a[k], b[k]) for k in a)
    logs = [pd.read_csv(tmp_path / f"s2-{f}" / "log.csv") for f in (True, False)]
    assert logs[0].loss.tolist() == logs[1].loss.tolist()


@pytest.mark.sumo            # the module's data fixture exports a SUMO run
def test_cav_messages_carry_cav_k_queries_and_the_ego_keeps_all_its_slots(data):
    from cocmt.config import ModelConfig
    from cocmt.model import build_model
    from cosim.learn.frames import FrameStore
    from cosim.learn.training import _stage2_detections

    model = build_model(ModelConfig.tiny(max_agents=5, fusion_queries=12, range_xy_m=25.6), 0).eval()
    store = FrameStore([data])
    for cav_k, want in ((0, 12), (5, 5), (40, 12)):
        sample = _stage2_detections(model, store, (0, False), _cfg(stage=2, cav_k=cav_k))
        assert len(sample.messages) >= 2
        assert [m.k for m in sample.messages] == [12] + [want] * (len(sample.messages) - 1)
        # every message carries its queries' boxes, as the wire format sends them
        assert all(m.codes is not None and m.codes.shape == (m.k, 8) for m in sample.messages)
    paper = _stage2_detections(model, store, (0, False), _cfg(stage=2, cav_boxes=False))
    assert paper.messages[0].codes is not None                 # the ego knows its own boxes
    assert all(m.codes is None for m in paper.messages[1:])     # the paper's message: centres


@pytest.mark.sumo
@pytest.mark.slow
def test_refine_only_extends_a_trained_detector_and_trains_the_refiner_alone(data, tmp_path):
    from cosim.core.errors import ConfigError

    stage1 = train(_cfg(), [data], tmp_path / "s1")
    refined = train(_cfg(refine_only=True, steps=3, model={"refine_points": 8}), [data], tmp_path / "r",
                    init=stage1)
    before, after = load_checkpoint(stage1).model, load_checkpoint(refined).model
    assert before.detector.refiner is None and after.config.refine_points == 8
    old, new = before.state_dict(), after.state_dict()
    assert all(torch.equal(old[k], new[k]) for k in old)                 # every trained weight kept
    added = {k: v for k, v in new.items() if k not in old}
    assert added and all(k.startswith("detector.refiner.") for k in added)
    start = train(_cfg(refine_only=True, steps=1, lr=0.0, model={"refine_points": 8}), [data],
                  tmp_path / "r0", init=stage1)                         # lr 0: the starting weights
    start_state = load_checkpoint(start).model.state_dict()
    assert any(not torch.equal(start_state[k], added[k]) for k in added)  # the refiner learned
    with pytest.raises(ConfigError, match="change trained weights"):
        train(_cfg(refine_only=True, model={"refine_points": 8, "head_hidden": 8}), [data],
              tmp_path / "bad", init=stage1)
    with pytest.raises(ConfigError, match="point refiner"):
        train(_cfg(refine_only=True), [data], tmp_path / "none")


@pytest.mark.sumo
@pytest.mark.slow
def test_stage2_with_residual_coheads_extends_a_model_and_keeps_the_prior_head_fixed(data, tmp_path):
    from cosim.core.errors import ConfigError

    stage1 = train(_cfg(), [data], tmp_path / "s1")
    stage2 = train(_cfg(stage=2, steps=3, model={"cohead_residual": True}), [data], tmp_path / "s2",
                   init=stage1)
    before, after = load_checkpoint(stage1).model, load_checkpoint(stage2).model
    assert after.config.cohead_residual and not before.config.cohead_residual
    head = after.detector.last_head.state_dict()
    prior = after.fusion.prior.state_dict()
    assert all(torch.equal(head[k], prior[k]) for k in head)           # the sender's head, fixed
    det_b, det_a = before.detector.state_dict(), after.detector.state_dict()
    assert all(torch.equal(det_b[k], det_a[k]) for k in det_b)
    size = after.fusion.eqformer.heads[-1].size[-1].weight
    assert size.abs().sum() > 0                                          # residuals learned from 0
    with pytest.raises(ConfigError, match="change trained weights"):
        train(_cfg(stage=2, model={"cohead_residual": True, "head_hidden": 8}), [data],
              tmp_path / "bad", init=stage1)


@pytest.mark.sumo
@pytest.mark.slow
def test_reg_weight_scales_the_box_term_of_the_logged_loss(data, tmp_path):
    logs = {}
    for w in (0.25, 1.0):
        train(_cfg(steps=1, lr=0.0, reg_weight=w), [data], tmp_path / str(w))
        logs[w] = pd.read_csv(tmp_path / str(w) / "log.csv").iloc[0]
    a, b = logs[0.25], logs[1.0]
    assert a.reg == pytest.approx(b.reg) and a.cls == pytest.approx(b.cls)   # same step
    assert b.loss > a.loss


@pytest.mark.sumo            # the module's data fixture exports a SUMO run
def test_own_box_target_adds_the_ego_to_the_fused_targets_only(data):
    import numpy as np

    from cocmt.config import ModelConfig
    from cocmt.losses import SetLoss
    from cocmt.model import build_model
    from cosim.core.errors import ConfigError
    from cosim.learn.frames import FrameStore
    from cosim.learn.training import _stage2_detections, _step

    with pytest.raises(ConfigError, match="own_box_target: only stage 2"):
        TrainConfig(stage=1, own_box_target=True)
    model = build_model(ModelConfig.tiny(max_agents=5, fusion_queries=12, range_xy_m=25.6), 0).eval()
    store = FrameStore([data])
    own = _stage2_detections(model, store, (0, False), _cfg(stage=2)).own_box
    assert own[:2].abs().max() < 1.0 and own[3] > 3.0    # the roof's vehicle, under the sensor
    parts = {}
    for flag in (False, True):
        cfg = _cfg(stage=2, own_box_target=flag)
        loss = SetLoss(classification=model.config.classification)
        _, parts[flag], _ = _step(model, loss, store, np.array([0, 1]), cfg,
                                  torch.Generator().manual_seed(0))
    assert parts[True]["single"] == pytest.approx(parts[False]["single"])   # the ego's decoder
    assert parts[True]["cls"] != pytest.approx(parts[False]["cls"])         # the fused slots


@pytest.mark.parametrize("options, path, fragment", [
    ({"batch": 0}, "batch", "minimum"), ({"lr": 0}, "lr", "minimum"),
    ({"val_frames": 0}, "val_frames", "minimum"), ({"batchsize": 2}, "batchsize", "unknown key"),
    ({"augment": "yes"}, "augment", "true or false"), ({"steps": 2.5}, "steps", "integer"),
    ({"cohead_init": "ego"}, "cohead_init", "one of"), ({"model": {}}, "model", "--model"),
    ({"precision": "fp16"}, "precision", "one of"),
])
def test_training_options_are_validated_as_a_scenario_is(options, path, fragment):
    from cosim.core.errors import ConfigError
    from cosim.learn.training import load_train_config

    with pytest.raises(ConfigError) as info:
        load_train_config(options)
    assert info.value.path == path and fragment in str(info.value)


def test_training_options_from_the_command_line_keep_their_types():
    from cosim.learn.training import load_train_config

    cfg = load_train_config({"stage": 2, "lr": "3e-4", "batch": 3, "augment": False},
                            {"num_queries": 8})
    assert (cfg.stage, cfg.lr, cfg.batch, cfg.augment) == (2, 3e-4, 3, False)
    assert cfg.model == {"num_queries": 8}


@pytest.mark.sumo            # the module's data fixture exports a SUMO run
@pytest.mark.parametrize("stage", [1, 2])
def test_bf16_runs_the_forward_in_bfloat16_and_keeps_weights_and_losses_fp32(data, stage):
    import numpy as np

    from cocmt.config import ModelConfig
    from cocmt.losses import SetLoss
    from cocmt.model import build_model
    from cosim.learn.frames import FrameStore
    from cosim.learn.training import _step

    store = FrameStore([data])
    products = {}
    results = {}
    for precision in ("fp32", "bf16"):
        model = build_model(ModelConfig.tiny(max_agents=5, fusion_queries=12, range_xy_m=25.6), 0)
        model.train() if stage == 1 else model.fusion.train()
        seen = []
        handles = [m.register_forward_hook(lambda mod, inp, out: seen.append(out.dtype))
                   for m in model.modules() if isinstance(m, torch.nn.Linear)]
        cfg = _cfg(stage=stage, precision=precision)
        loss, parts, _ = _step(model, SetLoss(classification=model.config.classification), store,
                               np.array([0, 1]), cfg, torch.Generator().manual_seed(0))
        for h in handles:
            h.remove()
        loss.backward()
        products[precision] = set(seen)
        results[precision] = (loss, parts, model)
    assert products["fp32"] == {torch.float32} and torch.bfloat16 in products["bf16"]
    loss, parts, model = results["bf16"]
    assert loss.dtype == torch.float32 and torch.isfinite(loss)
    assert all(p.dtype == torch.float32 and (p.grad is None or p.grad.dtype == torch.float32)
               for p in model.parameters())
    # The same step in reduced precision: near the fp32 loss, not equal to it.
    reduced, full = float(loss.detach()), float(results["fp32"][0].detach())
    assert reduced == pytest.approx(full, rel=0.05) and reduced != full


@pytest.fixture(scope="module")
def stale_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("stale-data")
    export(load_scenario(SCENARIO, {"lidar.beams": 8, "traffic.warmup": "30s",
                                    "agents.sync": "random_phase", "agents.age": "100ms"}),
           out, frames=2, seed=1)
    return out


@pytest.mark.sumo
def test_stage2_messages_carry_the_age_of_their_senders_capture(stale_data):
    import numpy as np

    from cocmt.config import ModelConfig
    from cocmt.model import build_model
    from cosim.learn.frames import FrameStore
    from cosim.learn.training import _stage2_detections

    model = build_model(ModelConfig.tiny(max_agents=5, fusion_queries=12, range_xy_m=25.6), 0).eval()
    store = FrameStore([stale_data])
    capture = store.frame(0)["capture_s"]
    sample = _stage2_detections(model, store, (0, False), _cfg(stage=2))
    ages = [m.age_s for m in sample.messages]
    assert ages[0] == 0.0 and len(ages) >= 2
    np.testing.assert_allclose(ages, capture[0] - capture[:len(ages)])
    assert all(0.1 <= a < 0.2 for a in ages[1:])                     # 100 ms + a phase < 100 ms


@pytest.mark.sumo            # the module's data fixture exports a SUMO run
def test_pose_noise_moves_every_reported_pose_at_the_drawn_sigmas_only(data):
    import numpy as np

    from cocmt.config import ModelConfig
    from cocmt.model import build_model
    from cosim.core.errors import ConfigError
    from cosim.learn.frames import FrameStore
    from cosim.learn.training import _misplaced, _stage2_detections

    with pytest.raises(ConfigError, match="pose_noise_xy: only stage 2"):
        TrainConfig(stage=1, pose_noise_xy=0.2)
    model = build_model(ModelConfig.tiny(max_agents=5, fusion_queries=12, range_xy_m=25.6), 0).eval()
    messages = _stage2_detections(model, FrameStore([data]), (0, False), _cfg(stage=2)).messages
    cfg = _cfg(stage=2, pose_noise_xy=0.5, pose_noise_yaw_deg=2.0)
    moves, turns = [], []
    rng = np.random.default_rng(0)
    for _ in range(400):
        for m, moved in zip(messages, _misplaced(messages, cfg, rng)):
            before, after = m.pose_matrix(), moved.pose_matrix()
            moves.append(after[:2, 3] - before[:2, 3])
            turns.append(np.arctan2(after[1, 0], after[0, 0]) - np.arctan2(before[1, 0], before[0, 0]))
            assert after[2, 3] == before[2, 3] and moved.queries is m.queries
    moves, turns = np.array(moves), np.degrees(np.angle(np.exp(1j * np.array(turns))))
    # sigma = u * 0.5 m with u uniform in [0, 1]: the error's variance is 0.5^2 / 3
    assert np.std(moves) == pytest.approx(0.5 / np.sqrt(3), rel=0.1)
    assert np.std(turns) == pytest.approx(2.0 / np.sqrt(3), rel=0.1)
    assert np.abs(moves).max() < 0.5 * 5


@pytest.mark.sumo
@pytest.mark.slow
def test_stage2_with_an_age_input_extends_a_model_that_starts_unchanged(data, tmp_path):
    import numpy as np

    from cosim.learn.frames import FrameStore
    from cosim.learn.training import _stage2_detections

    stage1 = train(_cfg(), [data], tmp_path / "s1")
    stage2 = train(_cfg(stage=2, steps=2), [data], tmp_path / "s2", init=stage1)
    start = train(_cfg(stage=2, steps=1, lr=0.0, model={"mln_time": True}, cohead_init="random"),
                  [data], tmp_path / "t0", init=stage2)
    before, after = load_checkpoint(stage2).model, load_checkpoint(start).model
    assert after.config.mln_time and after.fusion.mln.time.weight.abs().sum() == 0
    old, new = before.state_dict(), after.state_dict()
    assert all(torch.equal(old[k], new[k]) for k in old)                 # every trained weight kept
    assert {k for k in new if k not in old} == {"fusion.mln.time.weight", "fusion.mln.time.bias"}
    messages = _stage2_detections(before, FrameStore([data]), (0, False), _cfg(stage=2)).messages
    stale = [messages[0]] + [m.__class__(**{**m.__dict__, "age_s": 0.2}) for m in messages[1:]]
    with torch.no_grad():
        torch.testing.assert_close(after.fuse(stale[0], stale[1:]).layer_codes,
                                   before.fuse(messages[0], messages[1:]).layer_codes)
    tuned = train(_cfg(stage=2, steps=2, model={"mln_time": True}, cohead_init="random"),
                  [data], tmp_path / "t", init=stage2)
    assert np.abs(load_checkpoint(tuned).model.fusion.mln.time.weight.detach().numpy()).sum() > 0


@pytest.mark.sumo            # the module's data fixture exports a SUMO run
def test_stage3_trains_the_map_layers_then_the_compressors_and_nothing_else(data, tmp_path):
    stage1 = train(_cfg(), [data], tmp_path / "s1")
    maps = train(_cfg(stage=3, steps=2, model={"map_fusion": True}), [data], tmp_path / "m",
                 init=stage1)
    base, tuned = load_checkpoint(stage1).model.state_dict(), load_checkpoint(maps).model
    new = tuned.state_dict()
    assert all(torch.equal(base[k], new[k]) for k in base)        # detector and fusion frozen
    moved = [k for k in new if k.startswith("maps.detection.")
             and not torch.equal(new[k], base[k.replace("maps.detection.", "detector.")])]
    assert moved                                                   # started as the detector's
    packed = train(_cfg(stage=3, steps=3, lr=1e-2, map_part="compressors",
                        model={"map_ratios": [4, 16]}), [data], tmp_path / "c", init=maps)
    after = load_checkpoint(packed).model
    assert after.maps.ratios == (4, 16)
    kept = after.state_dict()
    # the map layers are the ones stage 3 tuned (not the detector's again); only the
    # compressors trained
    assert all(torch.equal(new[k], kept[k]) for k in new)
    log = pd.read_csv(tmp_path / "c" / "log.csv")
    assert log.mse_x4.iloc[-1] < log.mse_x4.iloc[0] and log.mse_x16.iloc[-1] < log.mse_x16.iloc[0]
    with pytest.raises(Exception, match="map_fusion"):
        train(_cfg(stage=3, steps=1), [data], tmp_path / "x", init=stage1)


@pytest.mark.sumo            # the module's data fixture exports a SUMO run
def test_stored_detections_are_the_computed_ones_and_name_their_detector_frame_and_flip(data, tmp_path):
    from cocmt.checkpoint import detector_digest
    from cocmt.config import ModelConfig
    from cocmt.model import build_model
    from cosim.learn.frames import FrameStore
    from cosim.learn.stagecache import DetectionStore
    from cosim.learn.training import _stage2_detections, stored_detections

    model = build_model(ModelConfig.tiny(max_agents=5, fusion_queries=12, range_xy_m=25.6), 0).eval()
    store, cfg = FrameStore([data]), _cfg(stage=2, cav_k=5)
    disk = DetectionStore(tmp_path, detector_digest(model))
    computed = _stage2_detections(model, store, (1, True), cfg)
    first = stored_detections(model, store, (1, True), cfg, disk)     # computed, then kept
    path = disk.path(store.files[1], True, 5, True)
    assert path.is_file()
    again = stored_detections(model, store, (1, True), cfg, disk)     # read back
    for got in (first, again):
        assert torch.equal(got.targets, computed.targets) and torch.equal(got.seen, computed.seen)
        assert torch.equal(got.ego_logits, computed.ego_logits)
        for m, want in zip(got.messages, computed.messages, strict=True):
            assert torch.equal(m.queries, want.queries) and torch.equal(m.codes, want.codes)
            assert (m.pose_matrix() == want.pose_matrix()).all() and m.agent_id == want.agent_id
    # another flip, frame, k, or detector is another entry; a torn file is recomputed
    others = {disk.path(store.files[1], False, 5, True), disk.path(store.files[2], True, 5, True),
              disk.path(store.files[1], True, 6, True)}
    other_model = build_model(ModelConfig.tiny(max_agents=5, fusion_queries=12, range_xy_m=25.6), 1)
    others.add(DetectionStore(tmp_path, detector_digest(other_model)).path(store.files[1], True, 5, True))
    assert path not in others and len(others) == 4
    path.write_bytes(b"torn")
    assert disk.load(path) is None
    assert torch.equal(stored_detections(model, store, (1, True), cfg, disk).targets, computed.targets)


@pytest.mark.sumo            # the module's data fixture exports a SUMO run
def test_thinned_messages_keep_the_ego_and_the_targets_some_kept_agent_saw(data):
    import numpy as np

    from cocmt.config import ModelConfig
    from cocmt.model import build_model
    from cosim.learn.frames import FrameStore
    from cosim.learn.training import _stage2_detections, _thinned

    model = build_model(ModelConfig.tiny(max_agents=5, fusion_queries=12, range_xy_m=25.6), 0).eval()
    store = FrameStore([data])
    sample = max((_stage2_detections(model, store, (i, False), _cfg(stage=2, cav_k=8))
                  for i in range(len(store))), key=lambda s: len(s.messages))
    assert len(sample.messages) >= 3
    rng = np.random.default_rng(0)
    sizes, dropped = [], 0
    for _ in range(200):
        thin = _thinned(sample, _cfg(stage=2, cav_dropout=0.5, cav_k_min=3), rng)
        assert thin.messages[0] is sample.messages[0]                   # the ego always fuses
        kept = [int(m.agent_id) for m in thin.messages]   # training names agents by index
        for m, a in zip(thin.messages[1:], kept[1:]):
            full = sample.messages[a]
            assert 3 <= m.k <= full.k and torch.equal(m.queries, full.queries[:m.k])
            assert torch.equal(m.scores, full.scores[:m.k]) and torch.equal(m.codes, full.codes[:m.k])
            sizes.append(m.k)
        dropped += len(sample.messages) - len(thin.messages)
        want = sample.seen[:, kept].any(dim=1)
        assert torch.equal(thin.targets, sample.targets[want])
    cavs = 200 * (len(sample.messages) - 1)
    assert 0.4 < dropped / cavs < 0.6 and min(sizes) == 3 and max(sizes) == 8
    unchanged = _thinned(sample, _cfg(stage=2, cav_dropout=0.0, cav_k_min=0), rng)
    assert [m.k for m in unchanged.messages] == [m.k for m in sample.messages]


@pytest.mark.sumo            # the module's data fixture exports a SUMO run
def test_a_fresh_fusion_keeps_the_detector_starts_at_the_senders_boxes_and_can_drop_deep_supervision(
        data, tmp_path):
    import numpy as np

    from cocmt.config import ModelConfig
    from cocmt.losses import SetLoss
    from cocmt.model import build_model
    from cosim.learn.frames import FrameStore
    from cosim.learn.training import _initial_model, _stage2_detections, _step

    trained = build_model(ModelConfig.tiny(max_agents=5, fusion_queries=12, range_xy_m=25.6,
                                           cohead_residual=True), 0)
    for p in trained.fusion.parameters():   # a fusion that has moved far from any start
        p.data.add_(0.5)
    from cocmt.checkpoint import save_checkpoint
    save_checkpoint(tmp_path / "init.pt", trained)
    model = _initial_model(_cfg(stage=2, fresh_fusion=True, model={"use_score_mask": False}),
                           tmp_path / "init.pt").eval()
    a, b = trained.detector.state_dict(), model.detector.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not model.config.use_score_mask and model.fusion.eqformer.theta is None
    store = FrameStore([data])
    messages = _stage2_detections(model, store, (0, False), _cfg(stage=2)).messages
    with torch.no_grad():
        fused = model.fuse(messages[0], messages[1:])
        prior = model.fusion.pack([messages]).prior_codes
    valid = fused.valid[0]   # zero residuals: every slot is its sender's box
    assert torch.allclose(fused.layer_codes[-1, 0][valid, 3:], prior[0][valid, 3:], atol=1e-5)
    # without deep supervision only the last layer's co-head learns
    model.train()
    loss = SetLoss(classification=model.config.classification)
    for deep in (True, False):
        model.zero_grad()
        total, _, _ = _step(model, loss, store, np.array([0, 1]), _cfg(stage=2, deep_supervision=deep),
                            torch.Generator().manual_seed(0))
        total.backward()
        first = model.fusion.eqformer.heads[0].cls[-1].weight.grad
        last = model.fusion.eqformer.heads[-1].cls[-1].weight.grad
        assert last is not None and last.abs().sum() > 0
        assert (first is not None and first.abs().sum() > 0) == deep


@pytest.mark.sumo            # the module's data fixture exports a SUMO run
def test_quality_only_trains_the_quality_head_and_leaves_every_other_weight_as_init(data, tmp_path):
    from cocmt.checkpoint import save_checkpoint
    from cocmt.config import ModelConfig
    from cocmt.model import build_model
    from cosim.core.errors import ConfigError

    trained = build_model(ModelConfig.tiny(max_agents=5, fusion_queries=12, range_xy_m=25.6,
                                           cohead_residual=True), 0)
    save_checkpoint(tmp_path / "init.pt", trained)
    with pytest.raises(ConfigError, match="quality head"):
        train(_cfg(stage=2, quality_only=True), [data], tmp_path / "none", init=tmp_path / "init.pt")
    out = train(_cfg(stage=2, steps=3, quality_only=True, lr=1e-2, model={"quality_head": True}),
                [data], tmp_path / "q", init=tmp_path / "init.pt")
    before, after = trained.state_dict(), load_checkpoint(out).model.state_dict()
    added = {k for k in after if k not in before}
    assert added and all(k.startswith("fusion.quality.") for k in added)
    assert all(torch.equal(before[k], after[k]) for k in before)   # the co-heads too (no head copy)
    fresh = build_model(load_checkpoint(out).model.config, 3).state_dict()
    assert any(not torch.equal(fresh[k], after[k]) for k in added)  # the head learned
    log = pd.read_csv(tmp_path / "q" / "log.csv")
    assert list(log.columns[:3]) == ["step", "loss", "quality"] and (log.loss == log.quality).all()


@pytest.mark.sumo            # the module's data fixture exports a SUMO run
def test_view_merging_extends_a_trained_fusion_and_the_view_box_loss_trains_it(data, tmp_path):
    from cocmt.checkpoint import save_checkpoint
    from cocmt.config import ModelConfig
    from cocmt.model import build_model

    trained = build_model(ModelConfig.tiny(max_agents=5, fusion_queries=12, range_xy_m=25.6,
                                           cohead_residual=True), 0)
    save_checkpoint(tmp_path / "init.pt", trained)
    # an untrained detector's boxes lie anywhere: a radius that makes every slot a candidate
    merging = {"view_merge": True, "view_merge_radius_m": 100.0}
    out = train(_cfg(stage=2, steps=3, lr=1e-2, view_box_weight=1.0, model=merging),
                [data], tmp_path / "m", init=tmp_path / "init.pt")
    before, after = trained.state_dict(), load_checkpoint(out).model.state_dict()
    added = {k for k in after if k not in before}
    assert added and all(k.startswith("fusion.merge.") for k in added)
    assert after["fusion.merge.out.weight"].abs().sum() > 0   # built at zero: the weights learned
    log = pd.read_csv(tmp_path / "m" / "log.csv")
    assert "views" in log.columns and (log.views >= 0).all()


@pytest.fixture(scope="module")
def camera_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("camera-data")
    export(load_scenario(SCENARIO, {"lidar.beams": 8, "traffic.warmup": "30s", "camera.enabled": True,
                                    "camera.width": 64, "camera.height": 32}), out, frames=3, seed=1)
    return out


@pytest.mark.sumo            # the fixture exports a SUMO run with cameras
def test_the_camera_detector_trains_alone_on_camera_frames_and_learns(camera_data, data, tmp_path):
    cfg = _cfg(modality="camera", model={**TINY, "camera_detector": True}, steps=40, batch=3,
               lr=2e-3, augment=False, val_every=40, val_frames=2)
    model_path = train(cfg, [camera_data], tmp_path / "cam", val=[camera_data])
    built = train(_cfg(modality="camera", model={**TINY, "camera_detector": True}, steps=0),
                  [camera_data], tmp_path / "none")
    before, after = load_checkpoint(built).model, load_checkpoint(model_path).model
    lidar_b, lidar_a = before.detector.state_dict(), after.detector.state_dict()
    assert all(torch.equal(lidar_b[k], lidar_a[k]) for k in lidar_b)     # the LiDAR's untouched
    cam_b, cam_a = before.camera.state_dict(), after.camera.state_dict()
    assert any(not torch.equal(cam_b[k], cam_a[k]) for k in cam_b)
    log = pd.read_csv(tmp_path / "cam" / "log.csv")
    first, last = log.loss.iloc[:5].mean(), log.loss.iloc[-5:].mean()
    assert last < 0.8 * first, (first, last)                           # it fits the three frames
    assert {"heatmap", "dense", "val_ap50"} <= set(log.columns) and log.val_ap50.notna().sum() == 1
    with pytest.raises(Exception, match="no camera images"):
        train(cfg, [data], tmp_path / "lidar-only")
    with pytest.raises(Exception, match="camera detector"):
        train(_cfg(modality="camera"), [camera_data], tmp_path / "no-camera")


@pytest.mark.sumo            # the fixture exports a SUMO run with cameras
def test_a_mixed_fleet_fine_tune_sends_the_camera_agents_cmt_c_queries(camera_data, tmp_path):
    from cocmt.checkpoint import detector_digest
    from cosim.learn.frames import FrameStore, camera_sample
    from cocmt.losses import SetLoss
    from cosim.learn.training import (_camera_batch, _stage2_detections, _step, camera_agents,
                                      detections_digest)

    # a point refiner, as the shipped CMT-L has: its decoder outputs more layers than CMT-C's
    init = train(_cfg(modality="camera", model={**TINY, "camera_detector": True, "refine_points": 8},
                      steps=0), [camera_data], tmp_path / "init")
    model, store = load_checkpoint(init).model, FrameStore([camera_data])
    lidar = _stage2_detections(model, store, (1, False), _cfg(stage=2))
    cameras = _stage2_detections(model, store, (1, False), _cfg(stage=2, camera_share=1.0))
    agents = len(lidar.messages)
    assert agents >= 2 and camera_agents(_cfg(stage=2, camera_share=1.0), 1, agents).all()
    with torch.no_grad():
        own = model.detect_images(*_camera_batch([camera_sample(store.frame(1), 1, 25.6)]))
    want = model.message(own, 0, k=len(cameras.messages[1].queries), pose=lidar.messages[1].pose_matrix(),
                         agent_id=1, frame=0)
    assert torch.allclose(cameras.messages[1].queries, want.queries, atol=1e-5)   # CMT-C's, not CMT-L's
    assert not torch.allclose(cameras.messages[1].queries, lidar.messages[1].queries)
    assert all((c.pose_matrix() == l.pose_matrix()).all() for c, l in zip(cameras.messages, lidar.messages))
    assert torch.equal(cameras.targets, lidar.targets)
    half = _cfg(stage=2, camera_share=0.5)
    draws = [camera_agents(half, i, 5) for i in range(40)]
    assert all((d == camera_agents(half, i, 5)).all() for i, d in enumerate(draws))   # the same each pass
    assert 0.35 < np.mean(draws) < 0.65
    assert detections_digest(model, half) != detections_digest(model, _cfg(stage=2)) == detector_digest(model)
    # one batch, one ego on cameras and one on LiDAR: the single-agent half takes the layers both have
    def egos_on_cameras(cfg):
        return [bool(camera_agents(cfg, i, 1)[0]) for i in range(len(store))]
    mixed = next(c for c in (_cfg(stage=2, camera_share=0.5, seed=s) for s in range(100))
                 if len(set(egos_on_cameras(c))) == 2)
    egos = egos_on_cameras(mixed)
    pair = np.array([egos.index(True), egos.index(False)])
    assert len(lidar.ego_codes) > len(cameras.ego_codes)
    loss, _, samples = _step(model, SetLoss(classification=model.config.classification), store, pair,
                             mixed, torch.Generator().manual_seed(0))
    assert samples == 2 and torch.isfinite(loss)
    tuned = train(_cfg(stage=2, steps=2, camera_share=0.5, augment=True, val_every=2, val_frames=2),
                  [camera_data], tmp_path / "mixed", init=init, val=[camera_data])
    before, after = model.state_dict(), load_checkpoint(tuned).model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before if not k.startswith("fusion."))
    assert any(not torch.equal(before[k], after[k]) for k in before if k.startswith("fusion."))
    with pytest.raises(Exception, match="camera_share.*frozen"):
        _cfg(stage=2, camera_share=0.5, freeze_detector=False)
