"""The scenario's mask switches, read by the loader and applied by ``load_model``, reach
the attention of the model they build (not only its config)."""

from pathlib import Path

import numpy as np
import pytest
import torch

from cocmt.checkpoint import save_checkpoint
from cocmt.config import ModelConfig
from cocmt.message import QueryMessage
from cocmt.model import build_model
from cosim.core.config import load_scenario
from cosim.sim.weights import load_model

SCENARIO = Path(__file__).resolve().parents[3] / "scenarios" / "intersection.yaml"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> dict:
    """A tiny checkpoint with the shipped masks (theta 0.2, tau 10 m) and residual co-heads,
    and the overrides that point the scenario at it."""
    path = tmp_path_factory.mktemp("model") / "tiny.pt"
    save_checkpoint(path, build_model(ModelConfig.tiny(max_agents=5, cohead_residual=True), 0))
    return {"model.checkpoint": str(path), "evaluation.range": "12.8m"}


def message(centres: list[list[float]], scores: list[float], agent: int,
            width: int) -> QueryMessage:
    g = torch.Generator().manual_seed(agent)
    return QueryMessage(queries=torch.randn(len(scores), width, generator=g),
                        centres=torch.tensor(centres), scores=torch.tensor(scores),
                        pose=np.eye(4), agent_id=agent, frame=0)


def pairs_blocked(overrides: dict) -> dict[str, bool]:
    """Whether the ego's first query is blocked from each of three others, each of which
    exactly one mask blocks under the checkpoint's settings (theta 0.2, tau 10 m)."""
    model, _ = load_model(load_scenario(SCENARIO, overrides))
    width = model.config.width
    ego = message([[0.0, 0.0, -1.0], [3.0, 0.0, -1.0], [11.0, 0.0, -1.0]], [0.9, 0.1, 0.9], 0,
                  width)
    cav = message([[0.0, 2.0, -1.0]], [0.9], 1, width)
    # A second, longer frame in the batch: the first is padded to its length.
    other = message([[20.0, 0.0, -1.0], [20.0, 5.0, -1.0]], [0.9, 0.9], 2, width)
    with torch.no_grad():
        fused = model.fuse_batch([[ego, cav], [ego, cav, other]])
    blocked, valid = fused.blocked[0], fused.valid[0]
    cav_slot = int(valid.nonzero()[-1])
    pad = int((~valid[cav_slot:]).nonzero()[0]) + cav_slot   # 1 m from the ego's first query
    assert not blocked[0, cav_slot]                          # near, confident, real: allowed
    return {"unconfident": bool(blocked[0, 1]), "far": bool(blocked[0, 2]),
            "padding": bool(blocked[0, pad])}


@pytest.mark.parametrize("overrides, allowed", [
    ({}, set()),
    ({"model.score_threshold": 0.05}, {"unconfident"}),
    ({"model.use_score_mask": False}, {"unconfident"}),
    ({"model.proximity": "20m"}, {"far"}),
    ({"model.use_proximity_mask": False}, {"far"}),
    ({"model.use_score_mask": False, "model.use_validity_mask": False}, {"unconfident", "padding"}),
], ids=["as-saved", "theta", "no-score-mask", "tau", "no-proximity-mask", "no-validity-mask"])
def test_each_mask_switch_reaches_the_attention_of_the_loaded_model(checkpoint, overrides, allowed):
    got = pairs_blocked({**checkpoint, **overrides})
    assert got == {pair: pair not in allowed for pair in ("unconfident", "far", "padding")}


def test_the_scenarios_sent_score_weight_reaches_the_fused_scores(checkpoint, tmp_path):
    from cocmt.fusion import blend_sent_scores
    from cosim.core.errors import ConfigError

    rescoring = build_model(ModelConfig.tiny(max_agents=5, cohead_residual=True), 0)
    g = torch.Generator().manual_seed(3)
    for head in rescoring.fusion.eqformer.heads:   # zero residuals would return the sent scores
        head.cls[-1].weight.data.copy_(torch.randn(head.cls[-1].weight.shape, generator=g))
    save_checkpoint(tmp_path / "rescoring.pt", rescoring)
    checkpoint = {**checkpoint, "model.checkpoint": str(tmp_path / "rescoring.pt")}

    def fused(overrides: dict):
        model, _ = load_model(load_scenario(SCENARIO, {**checkpoint, **overrides}))
        ego = message([[0.0, 0.0, -1.0], [3.0, 0.0, -1.0]], [0.9, 0.4], 0, model.config.width)
        cav = message([[0.0, 2.0, -1.0]], [0.7], 1, model.config.width)
        with torch.no_grad():
            out = model.fuse_batch([[ego, cav]])
        return model.config.sent_score_weight, out.scores[0, out.valid[0]]

    weight, by_default = fused({})
    assert weight == 0.1                                     # cosim's runs blend by default
    reference_weight, reference = fused({"model.sent_score_weight": 0.0})
    assert reference_weight == 0.0
    sent = torch.tensor([0.9, 0.4, 0.7])
    assert not torch.allclose(reference, sent, atol=1e-3)   # the co-heads rescore
    torch.testing.assert_close(by_default, blend_sent_scores(reference, sent, 0.1))
    with pytest.raises(ConfigError, match="sent_score_weight"):
        load_scenario(SCENARIO, {**checkpoint, "model.sent_score_weight": 2.0})


def test_the_compensated_fusion_loads_onto_its_detector_with_the_scenarios_switches(
        checkpoint, tmp_path):
    from cocmt.checkpoint import load_checkpoint
    from cosim.core.errors import ModelLoadError
    from cosim.sim.weights import load_compensated

    base = load_checkpoint(checkpoint["model.checkpoint"]).model
    tuned = build_model(ModelConfig.tiny(max_agents=5, cohead_residual=True, mln_time=True), 7)
    tuned.detector.load_state_dict(base.detector.state_dict())
    ours, theirs = tmp_path / "fusion.pt", tmp_path / "other.pt"
    save_checkpoint(ours, tuned, part="fusion")
    save_checkpoint(theirs, build_model(ModelConfig.tiny(max_agents=5, cohead_residual=True,
                                                         mln_time=True), 8), part="fusion")
    scenario = load_scenario(SCENARIO, {**checkpoint, "model.compensated_checkpoint": str(ours),
                                        "model.use_score_mask": False})
    model, _ = load_model(scenario)
    compensated = load_compensated(scenario, model)
    assert compensated.config.mln_time and not compensated.config.use_score_mask
    a, b = compensated.state_dict(), tuned.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in b)
    for path, fragment in ((theirs, "trained on another detector"),
                           (tmp_path / "none.pt", "no such checkpoint")):
        bad = load_scenario(SCENARIO, {**checkpoint, "model.compensated_checkpoint": str(path)})
        with pytest.raises(ModelLoadError, match=f"model.compensated_checkpoint: .*{fragment}"):
            load_compensated(bad, model)


def test_a_camera_fleet_takes_cmt_c_from_the_camera_checkpoint(checkpoint, tmp_path):
    import dataclasses

    from cocmt.checkpoint import load_checkpoint
    from cosim.core.errors import ModelLoadError

    base = load_checkpoint(checkpoint["model.checkpoint"]).model
    cameras = build_model(dataclasses.replace(base.config, camera_detector=True), 7)
    cameras.detector.load_state_dict(base.detector.state_dict())
    path = tmp_path / "camera.pt"
    save_checkpoint(path, cameras, part="camera")
    fleet = {**checkpoint, "model.camera_checkpoint": str(path), "agents.modality.lidar": 0.5,
             "agents.modality.camera": 0.5}
    lidar_only, lidar_hash = load_model(load_scenario(SCENARIO, {**checkpoint, "model.camera_checkpoint": str(path)}))
    assert lidar_only.camera is None             # an all-LiDAR fleet never reads the file
    model, digest = load_model(load_scenario(SCENARIO, fleet))
    a, b = model.state_dict(), cameras.state_dict()
    assert model.camera is not None and all(torch.equal(a[k], b[k]) for k in b if k.startswith("camera."))
    assert digest.startswith(lidar_hash) and digest != lidar_hash   # its stage 1 caches apart
    assert model.camera.score == "decoder"           # the part's own choice
    centre, centre_digest = load_model(load_scenario(SCENARIO, {**fleet, "model.camera_score": "centre"}))
    assert centre.camera.score == "centre" and centre.config.camera_score == "centre"
    assert centre_digest != digest                   # its scores differ, so its caches do
    assert load_model(load_scenario(SCENARIO, {**fleet, "model.camera_score": "decoder"}))[0].camera.score == "decoder"
    missing = load_scenario(SCENARIO, {**fleet, "model.camera_checkpoint": str(tmp_path / "none.pt")})
    with pytest.raises(ModelLoadError, match="model.camera_checkpoint: .*no such checkpoint"):
        load_model(missing)
