import numpy as np
import pytest
import torch

from cocmt import CheckpointError, ModelConfig, build_model, load_checkpoint, save_checkpoint
from cocmt.checkpoint import FORMAT


def cloud():
    rng = np.random.default_rng(0)
    return [(rng.random((200, 4)) * [20, 20, 3, 1] - [10, 10, 2.5, 0]).astype(np.float32)]


def test_round_trip_restores_config_weights_and_metadata(tmp_path):
    cfg = ModelConfig.tiny(num_queries=16, classification="focal")
    model = build_model(cfg, 3).eval()
    path = tmp_path / "m.pt"
    save_checkpoint(path, model, {"epoch": 4, "note": "x", "ap": [0.1, 0.2]})
    ck = load_checkpoint(path)
    assert ck.config == cfg and ck.metadata == {"epoch": 4, "note": "x", "ap": [0.1, 0.2]}
    assert not ck.model.training
    with torch.no_grad():
        torch.testing.assert_close(ck.model.detect(cloud()).layer_codes, model.detect(cloud()).layer_codes)
    other = build_model(cfg, 4)
    assert not torch.equal(other.detector.pillars.linear.weight, ck.model.detector.pillars.linear.weight)


def test_missing_truncated_and_foreign_files(tmp_path):
    with pytest.raises(CheckpointError, match="no such"):
        load_checkpoint(tmp_path / "none.pt")
    path = tmp_path / "m.pt"
    save_checkpoint(path, build_model(ModelConfig.tiny(), 0))
    data = path.read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "cut.pt")
    (tmp_path / "text.pt").write_bytes(b"hello, not a checkpoint")
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "text.pt")
    torch.save({"model": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match=FORMAT):
        load_checkpoint(tmp_path / "foreign.pt")


def test_wrong_version_and_inconsistent_weights(tmp_path):
    model = build_model(ModelConfig.tiny(), 0)
    payload = {"format": FORMAT, "version": 99, "config": model.config.to_dict(),
               "state_dict": model.state_dict(), "metadata": {}}
    torch.save(payload, tmp_path / "v99.pt")
    with pytest.raises(CheckpointError, match="version"):
        load_checkpoint(tmp_path / "v99.pt")
    payload["version"] = 1
    payload["config"] = ModelConfig.tiny(head_hidden=16).to_dict()  # weights of another size
    torch.save(payload, tmp_path / "mismatch.pt")
    with pytest.raises(CheckpointError, match="inconsistent"):
        load_checkpoint(tmp_path / "mismatch.pt")
    payload["config"] = {**model.config.to_dict(), "bogus": 1}
    torch.save(payload, tmp_path / "badcfg.pt")
    with pytest.raises(CheckpointError, match="bogus"):
        load_checkpoint(tmp_path / "badcfg.pt")


def test_checkpoint_error_is_cocmt_own_type():
    assert CheckpointError.__module__ == "cocmt.checkpoint"


def test_half_storage_halves_the_file_and_loads_as_float32(tmp_path):
    from cocmt.checkpoint import load_checkpoint, save_checkpoint
    from cocmt.config import ModelConfig
    from cocmt.model import build_model

    model = build_model(ModelConfig.tiny(), 1)
    save_checkpoint(tmp_path / "full.pt", model)
    save_checkpoint(tmp_path / "half.pt", model, half=True)
    full, half = (tmp_path / "full.pt").stat().st_size, (tmp_path / "half.pt").stat().st_size
    assert half < 0.6 * full
    loaded = load_checkpoint(tmp_path / "half.pt").model.state_dict()
    for key, value in model.state_dict().items():
        assert loaded[key].dtype == value.dtype
        if value.is_floating_point():
            assert torch.allclose(loaded[key], value, rtol=1e-3, atol=1e-3)


def test_a_fusion_checkpoint_loads_onto_its_detector_and_no_other(tmp_path):
    cfg = ModelConfig.tiny(num_queries=16, classification="focal")
    base = build_model(cfg, 3).eval()
    tuned = build_model(cfg.__class__(**{**cfg.to_dict(), "mln_time": True}), 9).eval()
    tuned.detector.load_state_dict(base.detector.state_dict())
    path = tmp_path / "fusion.pt"
    save_checkpoint(path, tuned, {"stage": "tune"}, part="fusion")
    whole = tmp_path / "whole.pt"
    save_checkpoint(whole, tuned)
    assert path.stat().st_size < 0.75 * whole.stat().st_size            # no detector inside
    ck = load_checkpoint(path, base=base)
    assert ck.config.mln_time and ck.metadata == {"stage": "tune"}
    state, want = ck.model.state_dict(), tuned.state_dict()
    assert state.keys() == want.keys() and all(torch.equal(state[k], want[k]) for k in want)
    with pytest.raises(CheckpointError, match="loads only onto the model"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="trained on another detector"):
        load_checkpoint(path, base=build_model(cfg, 4))
    with pytest.raises(ValueError, match="part must be"):
        save_checkpoint(tmp_path / "x.pt", tuned, part="detector")


def test_a_maps_checkpoint_takes_the_bases_fusion_whatever_fusion_it_was_saved_beside(tmp_path):
    import dataclasses

    cfg = ModelConfig.tiny(cohead_residual=True)
    old = build_model(dataclasses.replace(cfg, map_fusion=True, map_ratios=(4,)), 3).eval()
    path = tmp_path / "maps.pt"
    save_checkpoint(path, old, part="maps")
    base = build_model(dataclasses.replace(cfg, quality_head=True), 5).eval()   # a newer fusion
    base.detector.load_state_dict(old.detector.state_dict())
    ck = load_checkpoint(path, base=base)
    assert ck.model.config.quality_head and ck.model.config.map_ratios == (4,)
    state = ck.model.state_dict()
    assert all(torch.equal(state[k], v) for k, v in base.state_dict().items())   # its fusion too
    assert all(torch.equal(state[k], v) for k, v in old.state_dict().items() if k.startswith("maps."))


def test_a_camera_checkpoint_adds_cmt_c_to_the_bases_detector_and_fusion(tmp_path):
    import dataclasses

    cfg = ModelConfig.tiny(cohead_residual=True)
    trained = build_model(dataclasses.replace(cfg, camera_detector=True, depth_bins=8), 3).eval()
    path = tmp_path / "camera.pt"
    save_checkpoint(path, trained, {"stage": "camera"}, part="camera")
    base = build_model(dataclasses.replace(cfg, quality_head=True), 5).eval()   # a newer fusion
    base.detector.load_state_dict(trained.detector.state_dict())
    ck = load_checkpoint(path, base=base)
    assert ck.config.camera_detector and ck.config.depth_bins == 8 and ck.config.quality_head
    state = ck.model.state_dict()
    assert all(torch.equal(state[k], v) for k, v in base.state_dict().items())   # its fusion too
    camera = {k: v for k, v in trained.state_dict().items() if k.startswith("camera.")}
    assert camera and all(torch.equal(state[k], v) for k, v in camera.items())
    with pytest.raises(CheckpointError, match="trained on another detector"):
        load_checkpoint(path, base=build_model(cfg, 4))


def test_a_file_from_before_a_parameter_existed_loads_only_where_it_may_start_as_built(tmp_path):
    model = build_model(ModelConfig.tiny(camera_detector=True), 3).eval()
    path = tmp_path / "old.pt"
    save_checkpoint(path, model)
    payload = torch.load(path, weights_only=True)
    for name in ("camera.centre.ray.weight", "camera.centre.ray.bias"):   # as a file from before they existed
        del payload["state_dict"][name]
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="camera.centre.ray"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="camera.centre.ray"):
        load_checkpoint(path, fresh=("detector.",))
    checkpoint = load_checkpoint(path, fresh=("camera.",))
    assert checkpoint.started == ("camera.centre.ray.weight", "camera.centre.ray.bias")
    loaded = checkpoint.model
    assert not loaded.camera.centre.ray.weight.any()         # as built: zero
    torch.testing.assert_close(loaded.camera.backbone.stem[0].weight, model.camera.backbone.stem[0].weight)
