from pathlib import Path

import numpy as np
import pytest

from cosim.cli import main
from cosim.core.config import load_scenario

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"


@pytest.mark.parametrize("name", ["intersection", "highway", "urban_grid"])
def test_validate_prints_a_summary(name, capsys):
    assert main(["validate", str(SCENARIOS / f"{name}.yaml")]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{name}:") and "57600 rays" in out and "70 m" in out


@pytest.mark.parametrize("text, fragment", [
    ("name: x\nagents: {comm_range: 70}\n", "agents.comm_range: 70 has no unit"),
    ("name: x\nlidar: {beamz: 3}\n", "lidar.beamz: unknown key"),
    ("name: x\ntraffic: {cav_share: 2}\n", "traffic.cav_share: 2 is above"),
    ("name: [x\n", "not valid YAML"),
])
def test_bad_file_gives_one_line_and_exit_2(tmp_path, capsys, text, fragment):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(path) in err and fragment in err


def test_bad_override_gives_exit_2(capsys):
    assert main(["validate", str(SCENARIOS / "intersection.yaml"), "--set", "seed=-1"]) == 2
    assert "seed" in capsys.readouterr().err


# ---------------------------------------------------------------- runs, files, arguments

FAST = ["--set=lidar.beams=8", "--set=traffic.warmup=30s", "--set=evaluation.range=12.8m"]


@pytest.fixture
def tiny(tmp_path, monkeypatch):
    """A tiny real checkpoint, and a perception cache of the test's own."""
    from cocmt.checkpoint import save_checkpoint
    from cocmt.config import ModelConfig
    from cocmt.model import build_model

    monkeypatch.setenv("COSIM_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "tiny.pt"
    save_checkpoint(path, build_model(ModelConfig.tiny(max_agents=5, fusion_queries=16), 0))
    return [f"--set=model.checkpoint={path}", *FAST]


def _one_line(err: str) -> bool:
    return err.count("\n") == 1 and err.startswith("cosim")


@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(300)
def test_a_run_records_what_ran_and_takes_a_rate_budget(tiny, tmp_path, capsys):
    import json

    import yaml

    out = tmp_path / "run"
    assert main(["run", str(SCENARIOS / "intersection.yaml"), *tiny, "--set", "lidar.dropout=0.1",
                 "--bw", "5Mbps", "--seed", "1", "--frames", "2", "--out", str(out),
                 "--quiet"]) == 0
    assert json.loads((out / "summary.json").read_text())["budget_bits"] == 0.5e6  # at 10 Hz
    record = yaml.safe_load((out / "config.yaml").read_text())
    assert record["seed"] == 1 and record["run"]["frames"] == 2
    assert record["run"]["budget_bits"] == 0.5e6 and record["lidar"]["dropout"] == 0.1
    ran = record["invocation"]
    assert ran["seed"] == 1 and ran["frames"] == 2 and ran["agents"] == "inline"
    assert ran["overrides"]["lidar.dropout"] == 0.1 and ran["overrides"]["run.budget"] == "5Mbps"
    # the default ladder: five budgets up to the one asked for, each in the summary
    ladder = json.loads((out / "summary.json").read_text())["ladder"]
    assert [p["budget_bits"] for p in ladder] == [0.5e6 / 16, 0.5e6 / 8, 0.5e6 / 4, 0.5e6 / 2,
                                                   0.5e6]
    assert "AP@0.7 by budget (the ladder):" in capsys.readouterr().out
    single = tmp_path / "single"
    assert main(["run", str(SCENARIOS / "intersection.yaml"), *tiny, "--bw", "0.2Mb",
                 "--frames", "1", "--out", str(single), "--quiet", "--no-ladder"]) == 0
    summary = json.loads((single / "summary.json").read_text())
    assert [p["budget_bits"] for p in summary["ladder"]] == [0.2e6]
    assert yaml.safe_load((single / "config.yaml").read_text())["run"]["ladder"] == [1.0]


def _not_a_directory(tmp_path: Path) -> Path:
    (tmp_path / "file").write_text("x")
    return tmp_path / "file"


def _below_a_file(tmp_path: Path) -> Path:
    return _not_a_directory(tmp_path) / "run"


def _read_only(tmp_path: Path) -> Path:
    return Path("/proc/cosim-out")     # a file system that takes no new files, root or not


@pytest.mark.parametrize("where", [_not_a_directory, _below_a_file, _read_only])
@pytest.mark.parametrize("command", ["run", "dataset", "sweep"])
def test_an_unwritable_out_is_one_line_before_any_work(command, where, tiny, tmp_path, capsys):
    out = where(tmp_path)
    extra = {"run": ["--frames", "1"], "dataset": ["--frames", "1"],
             "sweep": ["--bw", "0.1Mb", "--frames", "1"]}[command]
    code = main([command, str(SCENARIOS / "intersection.yaml"), *tiny, *extra, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and _one_line(err) and str(out) in err
    assert not (tmp_path / "cache").exists()    # no frame was simulated


def test_train_refuses_missing_or_empty_data_in_one_line(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    headed = tmp_path / "headed"
    headed.mkdir()
    (headed / "index.csv").write_text("file,seed,frame,agents\n")
    out = str(tmp_path / "train")
    for flags, named in [(["--data", str(tmp_path / "nowhere")], "--data"),
                         (["--data", str(empty)], "--data"),
                         (["--data", str(headed)], "--data"),
                         ]:
        assert main(["train", *flags, "--stage", "1", "--out", out]) == 2
        err = capsys.readouterr().err
        assert _one_line(err) and named in err
    assert not (tmp_path / "train").exists()


def test_train_refuses_a_missing_validation_set_in_one_line(tmp_path, capsys):
    data = tmp_path / "data"
    data.mkdir()
    (data / "index.csv").write_text("file,seed,frame,agents\nframes/000000.npz,0,0,2\n")
    assert main(["train", "--data", str(data), "--val", str(tmp_path / "nowhere"),
                 "--stage", "1", "--out", str(tmp_path / "train")]) == 2
    err = capsys.readouterr().err
    assert _one_line(err) and "--val" in err and "nowhere" in err


def test_a_bad_training_option_names_its_key(tmp_path, capsys):
    assert main(["train", "--data", str(tmp_path), "--stage", "1", "--out", str(tmp_path / "t"),
                 "--option", "batch=0"]) == 2
    err = capsys.readouterr().err
    assert _one_line(err) and "batch" in err and "minimum" in err


def test_a_usage_error_is_one_line(capsys):
    assert main(["run", str(SCENARIOS / "intersection.yaml"), "--bw", "-1Mb"]) == 2
    err = capsys.readouterr().err
    assert _one_line(err) and "--bw" in err


def test_a_negative_budget_written_with_equals_is_refused_in_one_line(tmp_path, capsys):
    assert main(["run", str(SCENARIOS / "intersection.yaml"), "--bw=-1Mb",
                 "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert _one_line(err) and "run.budget" in err and "minimum" in err


def test_a_random_bytes_checkpoint_is_one_line_naming_the_file(tmp_path, capsys):
    path = tmp_path / "noise.pt"
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    assert main(["run", str(SCENARIOS / "intersection.yaml"), f"--set=model.checkpoint={path}",
                 "--frames", "1", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert _one_line(err) and str(path) in err and "checkpoint" in err


def test_sweep_refuses_a_bad_budget_before_any_point(tmp_path, capsys):
    for budgets, bad in [("5Mbps,bad", "bad"), ("0.1Mb,-1Mb", "-1Mb")]:
        out = tmp_path / f"sweep-{bad}"
        # A missing checkpoint fails any point that runs at once, not after a simulation.
        assert main(["sweep", str(SCENARIOS / "intersection.yaml"), "--bw", budgets,
                     f"--set=model.checkpoint={tmp_path / 'none.pt'}", "--frames", "1",
                     "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert _one_line(err) and f"--bw {bad}" in err
        assert not out.exists()


@pytest.mark.parametrize("command", ["validate", "run"])
def test_an_mtu_that_carries_no_query_is_one_line(command, tiny, tmp_path, capsys):
    # the scenario loader no longer knows byte sizes: the wire checks the MTU for
    # `validate` and when a run builds its methods, before any frame
    args = [command, str(SCENARIOS / "intersection.yaml"), "--set", "channel.codec.mtu_bytes=300"]
    if command == "run":
        args += [*tiny, "--frames", "1", "--out", str(tmp_path / "run")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert _one_line(err) and "channel.codec.mtu_bytes" in err
    assert not (tmp_path / "cache").exists()


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="this machine has a GPU")
def test_cuda_without_a_gpu_is_one_line_and_exit_2(tiny, tmp_path, capsys):
    code = main(["run", str(SCENARIOS / "intersection.yaml"), *tiny, "--frames", "1",
                 "--device", "cuda", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2 and _one_line(err) and "model.device" in err and "CUDA" in err
    assert not (tmp_path / "cache").exists()    # refused before any frame


def test_an_unknown_device_is_refused_by_the_scenario_loader():
    from cosim.core.errors import ConfigError

    with pytest.raises(ConfigError, match="model.device"):
        load_scenario(SCENARIOS / "intersection.yaml", {"model.device": "tpu"})
