from pathlib import Path

import pytest
import torch

from cocmt.checkpoint import load_checkpoint
from cosim.cli import main
from cosim.core.config import load_scenario
from cosim.learn.dataset import export
from cosim.learn.training import TrainConfig, train

SCENARIO = Path(__file__).resolve().parents[3] / "scenarios" / "intersection.yaml"
TINY = {"preset": "tiny", "max_agents": 5, "fusion_queries": 12, "range_xy_m": 25.6}


@pytest.mark.sumo
@pytest.mark.slow
def test_ship_keeps_the_last_stage_in_float16_and_every_stage_record(tmp_path):
    data = tmp_path / "data"
    export(load_scenario(SCENARIO, {"lidar.beams": 8, "traffic.warmup": "30s"}), data, frames=4,
           seed=2)
    cfg = dict(steps=2, batch=2, warmup_steps=1, val_every=0, seed=3)
    first = train(TrainConfig(stage=1, model=TINY, **cfg), [data], tmp_path / "s1")
    second = train(TrainConfig(stage=2, **cfg), [data], tmp_path / "s2", init=first)
    out = tmp_path / "ship" / "model.pt"
    assert main(["ship", f"detector={first}", f"fusion={second}", "--out", str(out)]) == 0

    shipped, last = load_checkpoint(out), load_checkpoint(second)
    assert list(shipped.metadata) == ["detector", "fusion"]
    assert shipped.metadata["fusion"]["stage"] == 2 and shipped.metadata["detector"]["stage"] == 1
    assert shipped.metadata["fusion"]["data"]["datasets"][0]["seed"] == 2
    assert str(tmp_path) not in repr(shipped.metadata)       # data by scenario and seed
    a, b = shipped.model.state_dict(), last.model.state_dict()
    assert a.keys() == b.keys()
    for key in a:                       # float16 storage: the last stage's weights, rounded
        if b[key].is_floating_point():
            assert torch.equal(a[key], b[key].half().float()), key
    assert out.stat().st_size < second.stat().st_size

    # a fusion fine-tuned on the shipped detector ships alone and loads onto it
    tuned = train(TrainConfig(stage=2, model={"mln_time": True}, cohead_init="random", **cfg),
                  [data], tmp_path / "s3", init=out)
    part = tmp_path / "ship" / "fusion.pt"
    assert main(["ship", f"tuned={tuned}", "--out", str(part), "--part", "fusion"]) == 0
    assert part.stat().st_size < out.stat().st_size
    loaded = load_checkpoint(part, base=shipped.model)
    assert loaded.config.mln_time and list(loaded.metadata) == ["tuned"]
    c, d = loaded.model.state_dict(), load_checkpoint(tuned).model.state_dict()
    assert c.keys() == d.keys()
    for k in d:                         # its fusion rounded to float16, the base's detector
        want = d[k].half().float() if k.startswith("fusion.") and d[k].is_floating_point() else \
            d[k] if k.startswith("fusion.") else a[k]
        assert torch.equal(c[k], want), k


def test_ship_refuses_a_stage_without_a_name_and_a_foreign_file(tmp_path, capsys):
    foreign = tmp_path / "x.pt"
    foreign.write_bytes(b"not a checkpoint")
    assert main(["ship", str(foreign), "--out", str(tmp_path / "o.pt")]) == 2
    assert main(["ship", f"a={foreign}", "--out", str(tmp_path / "o.pt")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2 and "NAME=MODEL.pt" in lines[0] and "stage a" in lines[1]
    assert not (tmp_path / "o.pt").exists()


def test_an_earlier_stage_from_before_a_parameter_existed_still_ships_its_record(tmp_path, capsys):
    from cocmt import ModelConfig, build_model, save_checkpoint

    cfg = ModelConfig.tiny(camera_detector=True)
    old, new = tmp_path / "old.pt", tmp_path / "new.pt"
    save_checkpoint(old, build_model(cfg, 1), {"stage": 1, "steps": 5})
    save_checkpoint(new, build_model(cfg, 2), {"stage": 1, "steps": 7})
    payload = torch.load(old, weights_only=True)
    del payload["state_dict"]["camera.centre.ray.weight"]    # written before the ray input existed
    torch.save(payload, old)
    out = tmp_path / "camera.pt"
    assert main(["ship", f"first={old}", f"second={new}", "--part", "camera", "--out", str(out)]) == 0
    shipped = load_checkpoint(out, base=build_model(cfg, 2))
    assert shipped.metadata == {"first": {"stage": 1, "steps": 5}, "second": {"stage": 1, "steps": 7}}
    # The weights that ship are the last stage's: that one must be whole.
    assert main(["ship", f"second={new}", f"first={old}", "--part", "camera", "--out",
                 str(tmp_path / "bad.pt")]) == 2
    assert "stage first" in capsys.readouterr().err and not (tmp_path / "bad.pt").exists()
