"""The feature-map baselines as methods: what a CAV sends of its map, what the ego fuses."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from cocmt.checkpoint import save_checkpoint
from cocmt.config import ModelConfig
from cocmt.mapfusion import map_transform
from cocmt.model import build_model
from cosim import wire
from cosim.core.config import CodecConfig, is_method, load_scenario, map_method
from cosim.scene.perception import AgentPerception, FramePerception
from cosim.scene.world import pose_matrix
from cosim.sim.methods import build_methods
from cosim.sim.runner import run
from cosim.wire.maps import map_bits


@pytest.fixture(scope="module")
def maps_model():
    torch.manual_seed(0)
    return build_model(ModelConfig.tiny(query_init="heatmap", map_fusion=True, map_ratios=(4,),
                                        detection_threshold=0.0), 0).eval()


def agent(model, pose, seed):
    rng = np.random.default_rng(seed)
    side, width = model.config.token_grid_size, model.config.width
    return AgentPerception(
        vehicle_id=f"v{seed}", pose=pose, position_m=pose[:3, 3].copy(),
        queries=np.zeros((0, width), np.float32), centres=np.zeros((0, 3), np.float32),
        scores=np.zeros(0, np.float32), codes=np.zeros((0, 8), np.float32),
        boxes=np.zeros((0, 7)), box_scores=np.zeros(0), points=100,
        bev=np.maximum(rng.standard_normal((width, side, side)), 0).astype(np.float32),
        heat=rng.standard_normal((side, side)).astype(np.float32))


def scene(model):
    ego = agent(model, pose_matrix(100.0, 50.0, 1.9, 0.3), 0)
    cav = agent(model, pose_matrix(104.0, 47.0, 1.9, 1.9), 1)
    points = np.c_[np.random.default_rng(2).uniform(-10, 10, (500, 2)),
                   np.full(500, -1.0), np.ones(500)].astype(np.float32)
    frame = FramePerception(frame=0, time_s=0.0, agents=[ego, cav], agent_vehicles=np.zeros(2, int),
                            gt_boxes=np.zeros((0, 7)), gt_only_cav=np.zeros(0, bool),
                            vehicle_boxes=np.zeros((0, 7)), building_boxes=np.zeros((0, 7)),
                            ego_points=points)
    return frame, ego, cav


def methods(model, *names):
    return build_methods(names, model, CodecConfig(), k_max=8, range_m=model.config.range_xy_m,
                         maps=model)


def test_method_names_parse_into_kind_ratio_and_precision():
    assert map_method("attfuse") == ("attfuse", None, "fp32")
    assert map_method("where2comm_x16_int8") == ("where2comm", 16, "int8")
    assert map_method("attfuse_fp16") == ("attfuse", None, "fp16")
    assert not is_method("attfuse_x0") and not is_method("where2comm_fp8") and is_method("late")


def test_where2comm_never_exceeds_the_budget_and_sends_the_likeliest_cells(maps_model):
    (method,) = methods(maps_model, "where2comm")
    _, _, cav = scene(maps_model)
    cells = cav.heat.size
    for budget in (0.0, 3e3, 2e4, 1e5, 1e9):
        offered = method.offer(cav, 1, 0, 0.0, budget, 7)
        assert offered.bits <= budget
        if offered.items < cells:                  # one cell more would not have fitted
            assert map_bits(offered.items + 1, maps_model.config.width, "fp32", 1398) > budget
        if offered.items:
            (got,), _ = wire.reassemble(offered.fragments, sender=1)
            best = np.argsort(-cav.heat.reshape(-1), kind="stable")[:offered.items]
            assert set(got.indices.tolist()) == set(best.tolist())


def test_attfuse_sends_the_whole_map_whatever_the_budget(maps_model):
    full, x4 = methods(maps_model, "attfuse", "attfuse_x4_fp16")
    _, _, cav = scene(maps_model)
    cells, width = cav.heat.size, maps_model.config.width
    offered = full.offer(cav, 1, 0, 0.0, 1.0, 7)
    assert offered.items == cells and offered.bits == map_bits(cells, width, "fp32", 1398)
    small = x4.offer(cav, 1, 0, 0.0, 1.0, 7)
    assert small.bits == map_bits(cells, width // 4, "fp16", 1398) < offered.bits


def test_the_ego_fuses_the_cells_that_arrived_and_a_lost_map_is_no_fusion(maps_model):
    (method,) = methods(maps_model, "attfuse")
    frame, ego, cav = scene(maps_model)
    offered = method.offer(cav, 1, 0, 0.0, 1e9, 7)
    kept = offered.fragments[::2]                        # every other fragment lost
    (received,), _ = wire.reassemble(kept, sender=1)
    fused = method.fuse(frame, {1: [received]})
    side, width = ego.heat.shape[0], maps_model.config.width
    held = torch.zeros(side * side, dtype=torch.bool)
    held[torch.from_numpy(received.indices)] = True
    cav_map = torch.where(held[None].view(1, side, side), torch.from_numpy(cav.bev), 0.0)
    with torch.no_grad():
        out = maps_model.maps(torch.stack([torch.from_numpy(ego.bev), cav_map])[None],
                              torch.stack([torch.ones(side, side, dtype=torch.bool),
                                           held.view(side, side)])[None],
                              torch.from_numpy(np.stack([np.eye(4), map_transform(received.packet.pose, ego.pose)])
                                               ).float()[None],
                              torch.from_numpy(frame.ego_points),
                              torch.zeros(len(frame.ego_points), dtype=torch.long))
    boxes, scores = maps_model.single_boxes(out, 0)
    np.testing.assert_allclose(fused.boxes, boxes, atol=1e-5)
    np.testing.assert_allclose(fused.scores, scores, atol=1e-6)
    assert fused.items_fused == len(received.indices) < side * side
    alone = method.fuse(frame, {})
    with torch.no_grad():
        own = maps_model.maps.detection.decode(torch.from_numpy(ego.bev)[None],
                                               torch.from_numpy(frame.ego_points),
                                               torch.zeros(len(frame.ego_points), dtype=torch.long))
    np.testing.assert_allclose(alone.boxes, maps_model.single_boxes(own, 0)[0], atol=1e-5)
    assert alone.items_fused == 0


SCENARIO = Path(__file__).resolve().parents[3] / "scenarios" / "intersection.yaml"
FAST = {"seed": 1, "lidar.beams": 8, "traffic.warmup": "40s", "evaluation.range": "12.8m",
        "channel.medium.rate": "27Mbps", "channel.loss.model": "bernoulli",
        "channel.loss.probability": 0.2, "channel.deadline": "1s", "run.ladder": [0.5, 1.0],
        "agents.max_senders": 4, "channel.sizing.policy": "fixed",
        "run.methods": ["no_fusion", "attfuse", "where2comm", "attfuse_x4_int8"]}


@pytest.fixture
def shipped_maps(model, tmp_path):
    """A maps checkpoint on the end-to-end tests' tiny model (its detector's digest)."""
    extended = build_model(replace(model.config, map_fusion=True, map_ratios=(4,)), 0)
    extended.load_state_dict(model.state_dict(), strict=False)
    extended.maps.start_from(extended.detector)
    path = tmp_path / "maps.pt"
    save_checkpoint(path, extended, part="maps")
    return path


@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(300)
def test_maps_cross_the_channel_as_cells_and_agent_processes_agree(model, cache, shipped_maps,
                                                                   tmp_path):
    scenario = load_scenario(SCENARIO, {**FAST, "model.maps_checkpoint": str(shipped_maps)})
    kwargs = dict(model=model, checkpoint_hash="tiny", frames=3, budget_bits=40e3)
    inline = run(scenario, out=tmp_path / "a", **kwargs)
    links = inline.links
    cells = model.config.token_grid_size ** 2
    full = links[links.method == "attfuse"]
    assert (full["items"] == cells).all()                    # the whole map, whatever the budget
    assert (full.bits_sent > 40e3).all()
    sparse = links[links.method == "where2comm"]
    assert (sparse.bits_sent <= sparse.budget_bits).all() and (sparse["items"] < cells).all()
    assert set(sparse.budget_bits) == {20e3, 40e3}
    assert (sparse.groupby("budget_bits")["items"].mean().diff().dropna() > 0).all()
    # a lost fragment is lost cells: what arrived is held, the rest is not, never a lost map
    delivered = links[links.method != "no_fusion"]
    assert (delivered.items_held <= delivered["items"]).all() and delivered.lost.sum() > 0
    assert (delivered[delivered.bits_delivered > 0].items_held > 0).all()
    assert all(np.isfinite(inline.summary["methods"][m]["ap50"]) for m in FAST["run.methods"])
    spawned = run(scenario, out=tmp_path / "b", agents="spawn", **kwargs)
    columns = ["frame", "method", "budget_bits", "slot", "items", "bits_sent", "lost",
               "bits_delivered", "items_held"]
    pd.testing.assert_frame_equal(inline.links[columns], spawned.links[columns])
    pd.testing.assert_frame_equal(inline.frames[["frame", "method", "budget_bits", "tp50"]],
                                  spawned.frames[["frame", "method", "budget_bits", "tp50"]])


def test_the_shipped_map_weights_load_on_the_shipped_detector_and_name_a_missing_ratio():
    from cosim.core.errors import ConfigError, ModelLoadError
    from cosim.sim.weights import load_maps, load_model

    scenario = load_scenario(SCENARIO, {"run.methods": ["attfuse", "where2comm_x64_int8"]})
    model, _ = load_model(scenario)
    maps = load_maps(scenario, model)
    assert maps.maps.ratios == (4, 16, 64)
    shared = maps.state_dict()
    assert all(torch.equal(v, shared[k]) for k, v in model.detector.state_dict(prefix="detector.").items())
    wrong = load_scenario(SCENARIO, {"run.methods": ["late", "attfuse_x8"]})
    with pytest.raises(ConfigError, match=r"run.methods\[1\].*no x8 compressor"):
        load_maps(wrong, model)
    other = build_model(model.config, 1)               # another detector: refused
    with pytest.raises(ModelLoadError, match="another detector"):
        load_maps(scenario, other)
