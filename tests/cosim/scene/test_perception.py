"""The perception cache: a damaged entry is noticed, recomputed with one warning, replaced."""

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from cocmt.config import ModelConfig
from cocmt.model import build_model
from cosim.core.arrayfile import read_arrays, write_arrays
from cosim.core.config import load_scenario
from cosim.scene.perception import Perception

SCENARIO = Path(__file__).resolve().parents[3] / "scenarios" / "intersection.yaml"
FAST = {"lidar.beams": 8, "traffic.warmup": "30s", "evaluation.range": "12.8m"}
FRAMES = 3


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_model(ModelConfig.tiny(max_agents=5, fusion_queries=16), 0).eval()


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(SCENARIO, FAST)


def _perception(scenario, model) -> Perception:
    return Perception(scenario, model, seed=0, checkpoint_hash="tiny")


def _same(a, b) -> bool:
    if a.frame != b.frame or a.time_s != b.time_s or len(a.agents) != len(b.agents):
        return False
    arrays = ("agent_vehicles", "gt_boxes", "gt_only_cav", "vehicle_boxes", "building_boxes")
    per_agent = ("pose", "queries", "centres", "scores", "codes", "boxes", "box_scores")
    return (all(np.array_equal(getattr(a, n), getattr(b, n)) for n in arrays)
            and all(x.vehicle_id == y.vehicle_id and x.points == y.points
                    and all(np.array_equal(getattr(x, n), getattr(y, n)) for n in per_agent)
                    for x, y in zip(a.agents, b.agents)))


@pytest.fixture(scope="module")
def fresh(scenario, model, tmp_path_factory):
    """A computed run of FRAMES frames and the cache directory it filled."""
    cache = tmp_path_factory.mktemp("cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("COSIM_CACHE", str(cache))
        p = _perception(scenario, model)
        frames = list(p.frames(FRAMES))
    assert p.cache_hits == 0 and len(frames) == FRAMES
    return frames, p.directory


def _truncate(path: Path, other: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _random_bytes(path: Path, other: Path) -> None:
    path.write_bytes(np.random.default_rng(0).bytes(path.stat().st_size))


def _zero_length(path: Path, other: Path) -> None:
    path.write_bytes(b"")


def _another_frames_file(path: Path, other: Path) -> None:
    shutil.copyfile(other, path)


def _altered_content(path: Path, other: Path) -> None:
    """A valid array file, check value and key kept, the vehicles moved by a metre."""
    arrays = {k: np.array(v) for k, v in read_arrays(path).items()}
    arrays["vehicle_boxes"] = arrays["vehicle_boxes"] + 1.0
    write_arrays(path, arrays)


def _no_key(path: Path, other: Path) -> None:
    """A valid array file without key and check value (as an earlier format wrote it)."""
    arrays = {k: np.array(v) for k, v in read_arrays(path).items() if k not in ("entry_key", "check")}
    write_arrays(path, arrays)


@pytest.mark.sumo
@pytest.mark.timeout(600)
@pytest.mark.parametrize("damage", [_truncate, _random_bytes, _zero_length, _another_frames_file,
                                    _altered_content, _no_key])
def test_a_damaged_entry_is_recomputed_with_one_warning(damage, fresh, scenario, model,
                                                        tmp_path, monkeypatch, caplog):
    frames, directory = fresh
    cache = tmp_path / "cache"
    shutil.copytree(directory.parents[1], cache)
    monkeypatch.setenv("COSIM_CACHE", str(cache))
    p = _perception(scenario, model)
    bad = p._path(1)
    damage(bad, p._path(2))
    with caplog.at_level(logging.WARNING, logger="cosim.scene.perception"):
        again = list(p.frames(FRAMES))
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and str(bad) in warnings[0].getMessage()
    assert p.cache_hits == 1    # frame 0 from the cache, frames 1 and 2 recomputed
    assert len(again) == FRAMES and all(_same(a, b) for a, b in zip(again, frames))
    caplog.clear()
    third = _perception(scenario, model)     # the recomputed entry replaced the bad one
    assert all(_same(a, b) for a, b in zip(third.frames(FRAMES), frames))
    assert third.cache_hits == FRAMES and not caplog.records


def test_maps_sit_beside_the_entries_and_come_back_as_computed(fresh, scenario, model, tmp_path,
                                                               monkeypatch):
    frames, directory = fresh
    cache = tmp_path / "cache"
    monkeypatch.setenv("COSIM_CACHE", str(cache))
    shutil.copytree(directory, cache / "perception" / directory.name)
    entries = {p.name: p.read_bytes() for p in (cache / "perception" / directory.name).glob("*.arrays")}
    with_maps = Perception(scenario, model, seed=0, checkpoint_hash="tiny", maps=True)
    computed = list(with_maps.frames(FRAMES))
    assert with_maps.cache_hits == 0            # no maps yet: the frames are computed again
    assert all(_same(a, b) for a, b in zip(computed, frames))
    side = model.config.token_grid_size
    for f in computed:
        assert f.ego_points.shape[1] == 4 and len(f.ego_points) == f.agents[0].points
        for a in f.agents:
            assert a.bev.shape == (model.config.width, side, side) and a.heat.shape == (side, side)
    # the entries themselves are what they were; the maps lie beside them
    assert {p.name: p.read_bytes() for p in (cache / "perception" / directory.name).glob(
        "[0-9][0-9][0-9][0-9][0-9][0-9].arrays")} == entries
    again = Perception(scenario, model, seed=0, checkpoint_hash="tiny", maps=True)
    loaded = list(again.frames(FRAMES))
    assert again.cache_hits == FRAMES
    for a, b in zip(loaded, computed):
        assert np.array_equal(a.ego_points, b.ego_points)
        assert all(np.array_equal(x.bev, y.bev) and np.array_equal(x.heat, y.heat)
                   for x, y in zip(a.agents, b.agents))
    # a run without maps reads the same entries and carries none
    plain = Perception(scenario, model, seed=0, checkpoint_hash="tiny")
    assert all(f.ego_points is None and f.agents[0].bev is None for f in plain.frames(FRAMES))
    assert plain.cache_hits == FRAMES


@pytest.mark.sumo
def test_camera_agents_send_cmt_c_queries_from_their_cameras(scenario, tmp_path, monkeypatch):
    from cosim.core.errors import ConfigError
    from cosim.scene.perception import perception_key

    monkeypatch.setenv("COSIM_CACHE", str(tmp_path))
    mixed = load_scenario(SCENARIO, {**FAST, "agents.modality.lidar": 0.0, "agents.modality.camera": 1.0,
                                     "camera.width": 64, "camera.height": 32})
    lidar_only = build_model(ModelConfig.tiny(max_agents=5, fusion_queries=16), 0).eval()
    with pytest.raises(ConfigError, match="camera detector"):
        Perception(mixed, lidar_only, seed=0, checkpoint_hash="tiny")
    model = build_model(ModelConfig.tiny(max_agents=5, fusion_queries=16, camera_detector=True), 0).eval()
    p = Perception(mixed, model, seed=0, checkpoint_hash="tiny")
    assert p.key != perception_key(scenario, 0, "tiny")
    assert perception_key(load_scenario(SCENARIO, {**FAST, "camera.width": 64}), 0, "tiny") == \
        perception_key(scenario, 0, "tiny")          # cameras off: the LiDAR keys stay
    frames = list(p.frames(2))
    ego, *cavs = frames[0].agents
    assert ego.modality == "lidar" and ego.points > 0
    assert cavs and all(a.modality == "camera" and a.points == 0 for a in cavs)
    # A CAV's queries are CMT-C's on its own cameras, sorted by score.
    assert all(len(a.queries) == model.config.num_queries and (np.diff(a.scores) <= 0).all() for a in cavs)
    lidar_run = list(Perception(scenario, model, seed=0, checkpoint_hash="tiny").frames(1))[0]
    assert not np.array_equal(lidar_run.agents[1].queries, cavs[0].queries)
    # The ego's LiDAR as before, to the rounding of a smaller batch.
    np.testing.assert_allclose(lidar_run.agents[0].queries, ego.queries, atol=1e-4)
    again = Perception(mixed, model, seed=0, checkpoint_hash="tiny")
    cached = list(again.frames(2))
    assert again.cache_hits == 2 and [a.modality for a in cached[0].agents] == [a.modality for a in frames[0].agents]
    assert _same(cached[0], frames[0])


@pytest.mark.sumo
def test_an_agent_with_both_sensors_ranks_cmt_l_and_cmt_c_queries_together(scenario, tmp_path, monkeypatch):
    monkeypatch.setenv("COSIM_CACHE", str(tmp_path))
    model = build_model(ModelConfig.tiny(max_agents=5, fusion_queries=16, camera_detector=True), 0).eval()
    fleets = {name: load_scenario(SCENARIO, {**FAST, "agents.modality.lidar": 0.0,
                                             f"agents.modality.{name}": 1.0, "agents.modality.ego": name,
                                             "camera.width": 64, "camera.height": 32})
              for name in ("camera", "both")}
    cameras = list(Perception(fleets["camera"], model, seed=0, checkpoint_hash="tiny").frames(1))[0]
    both = list(Perception(fleets["both"], model, seed=0, checkpoint_hash="tiny").frames(1))[0]
    lidar = list(Perception(scenario, model, seed=0, checkpoint_hash="tiny").frames(1))[0]
    n = model.config.num_queries
    for a, (l, c, b) in enumerate(zip(lidar.agents, cameras.agents, both.agents, strict=True)):
        assert b.modality == "both" and b.points == l.points > 0
        assert len(b.queries) == 2 * n and (np.diff(b.scores) <= 0).all()
        # the union of the agent's two query sets, each as its own detector gives it
        np.testing.assert_allclose(np.sort(b.scores), np.sort(np.concatenate([l.scores, c.scores])), atol=1e-4)
        top = b.queries[0]
        assert min(np.abs(np.concatenate([l.queries, c.queries]) - top).max(1)) < 1e-3
