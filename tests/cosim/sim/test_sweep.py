"""A real sweep: each point a `cosim run` subprocess with a tiny real checkpoint."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from cocmt.config import ModelConfig
from cocmt.checkpoint import save_checkpoint
from cocmt.model import build_model
from cosim.cli import main
from cosim.sim.sweep import done_points, sweep

SCENARIO = Path(__file__).resolve().parents[3] / "scenarios" / "intersection.yaml"


@pytest.fixture
def setup(tmp_path, monkeypatch):
    monkeypatch.setenv("COSIM_CACHE", str(tmp_path / "cache"))
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, build_model(ModelConfig.tiny(max_agents=5, fusion_queries=16), 0))
    extra = [f"--set=model.checkpoint={ckpt}", "--set=lidar.beams=8", "--set=traffic.warmup=30s",
             "--set=evaluation.range=12.8m", "--frames", "2"]
    return tmp_path, extra


@pytest.mark.slow
@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(600)
def test_sweep_runs_every_point_once_and_resumes(setup):
    tmp_path, extra = setup
    out = tmp_path / "sweep"
    seen = []
    results = sweep(str(SCENARIO), ["0.02Mb", "0.1Mb"], [0.0, 0.5], out, workers=2, extra=extra,
                    on_point=seen.append)
    assert len(seen) == 4 and len(done_points(out)) == 4
    assert len(results) == 4 * 4  # 4 points x 4 methods
    cocmt = results[results.method == "cocmt"].set_index(["budget_bits", "loss"])
    assert cocmt.loc[(0.1e6, 0.0), "mb_sent_per_message"] > cocmt.loc[(0.02e6, 0.0), "mb_sent_per_message"]
    # --loss is the links' Bernoulli errors; the EDCA medium's collisions come on top, so
    # at 0 every lost fragment is one that collided
    clean = cocmt.loc[(0.1e6, 0.0)]
    assert cocmt.loc[(0.1e6, 0.5), "loss_share"] > 0.2 + clean.loss_share
    assert clean.loss_share == clean.collision_share < 0.5
    for name in ("sweep_ap_vs_bandwidth_ap50.png", "sweep_ap_vs_loss.png"):
        assert (out / name).stat().st_size > 0
    point = out / "points" / "bw0.1Mb-loss0"
    assert (point / "summary.json").exists() and not list(point.glob("*.png"))  # tables only
    # A sweep that was stopped: drop one finished point from the table, run again.
    table = pd.read_csv(out / "results.csv")
    table[table.point != "bw0.1Mb-loss0.5"].to_csv(out / "results.csv", index=False)
    again = []
    resumed = sweep(str(SCENARIO), ["0.02Mb", "0.1Mb"], [0.0, 0.5], out, extra=extra,
                    on_point=again.append)
    assert [p.name for p in again] == ["bw0.1Mb-loss0.5"]
    assert sorted(resumed.point.unique()) == sorted(results.point.unique())
    assert len(resumed) == len(results)


@pytest.mark.slow
@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(600)
def test_pose_error_and_age_are_axes_of_a_sweep(setup):
    tmp_path, extra = setup
    extra = [*extra, "--set=traffic.warmup=40s", "--set=seed=1"]   # objects near the ego
    out = tmp_path / "sweep"
    results = sweep(str(SCENARIO), ["0.1Mb"], [0.0], out, poses=[(0.0, 0.0), (1.0, 2.0)],
                    ages_ms=[0.0, 200.0], workers=2, extra=extra)
    assert sorted(results.point.unique()) == [
        "bw0.1Mb-loss0", "bw0.1Mb-loss0-age200ms", "bw0.1Mb-loss0-pose1m2deg",
        "bw0.1Mb-loss0-pose1m2deg-age200ms"]
    # the ego captures at the frame's time and aligns nothing alone: no fusion is the same
    # at every point, while what the CAVs' boxes become moves
    alone = results[results.method == "no_fusion"]
    assert alone.ap30.notna().all() and alone.ap30.nunique() == 1 and alone.ap50.nunique() == 1
    late = results[results.method == "late"].set_index(["pose_xy_m", "age_ms"])
    assert late.loc[(0.0, 0.0), "mb_sent_per_message"] > 0
    for name in ("sweep_ap_vs_age.png", "sweep_ap_vs_pose_noise.png",
                 "sweep_ap_vs_bandwidth_ap70.png"):
        assert (out / name).stat().st_size > 0


def test_bad_pose_noise_or_age_is_rejected_before_any_point(tmp_path, capsys):
    assert main(["sweep", str(SCENARIO), "--bw", "0.1Mb", "--pose-noise", "none,0.2",
                 "--out", str(tmp_path)]) == 2
    assert "0.2" in capsys.readouterr().err
    assert main(["sweep", str(SCENARIO), "--bw", "0.1Mb", "--age", "0ms,3s",
                 "--out", str(tmp_path)]) == 2
    assert "--age 3000ms" in capsys.readouterr().err
    assert not (tmp_path / "results.csv").exists()


def test_bad_budget_is_rejected_before_any_point(tmp_path, capsys):
    assert main(["sweep", str(SCENARIO), "--bw", "0.1Mb,3 parsecs", "--out", str(tmp_path)]) == 2
    assert "3 parsecs" in capsys.readouterr().err
    assert not (tmp_path / "results.csv").exists()


@pytest.mark.slow
@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(300)
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_killed_sweep_takes_its_workers_runs_and_sockets_with_it(setup, processes):
    tmp_path, extra = setup
    argv = [sys.executable, "-m", "cosim.cli", "sweep", str(SCENARIO), "--workers", "2",
            "--bw", "0.01Mb,0.02Mb,0.05Mb,0.1Mb,0.2Mb,0.5Mb", "--out", str(tmp_path / "s"), *extra]
    sweep_process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    seen: set[int] = set()
    try:
        # Kill when a pool worker's `cosim run` holds its socket: the deepest the tree gets.
        deadline = time.monotonic() + 200
        while time.monotonic() < deadline and sweep_process.poll() is None:
            below = processes.descendants(sweep_process.pid)
            seen |= below
            tree = processes.children()
            if any(tree.get(pid) in below and processes.sockets([pid]) for pid in below):
                break
            time.sleep(0.02)
        else:
            pytest.fail(f"no point of the sweep was seen running ({sweep_process.poll()})")
        sweep_process.kill()
        # Every process still holding the sweep's stdout must end for it to reach EOF.
        sweep_process.communicate(timeout=60)
        deadline = time.monotonic() + 30
        while (processes.alive(seen) or processes.sockets(seen)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not processes.alive(seen), f"left running: {sorted(processes.alive(seen))}"
        assert not processes.sockets(seen), f"left behind: {processes.sockets(seen)}"
    finally:
        for pid in processes.alive(seen | {sweep_process.pid}):
            os.kill(pid, signal.SIGKILL)
        sweep_process.kill()
        sweep_process.wait()


@pytest.mark.slow
@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(600)
def test_a_dask_sweep_on_two_local_workers_gives_the_local_sweeps_results(setup):
    """The same points through a two-worker LocalCluster (127.0.0.1, in a subprocess as a
    user runs it) and through the local pool: the same results table, and the Dask run
    prints no more than the local one does."""
    pytest.importorskip("dask.distributed")
    tmp_path, extra = setup
    outputs = {}
    for executor in ("local", "dask"):
        out = tmp_path / executor
        argv = [sys.executable, "-m", "cosim.cli", "sweep", str(SCENARIO), "--bw",
                "0.02Mb,0.1Mb", "--loss", "0,0.5", "--workers", "2", "--executor", executor,
                "--out", str(out), *extra]
        done = subprocess.run(argv, capture_output=True, text=True, timeout=500,
                              env={**os.environ, "COSIM_CACHE": str(tmp_path / "cache")})
        assert done.returncode == 0, done.stderr
        outputs[executor] = (done.stdout, done.stderr)
        results = pd.read_csv(out / "results.csv")
        assert sorted(results.point.unique()) == sorted(done_points(out)) and len(results) == 16
    local = pd.read_csv(tmp_path / "local" / "results.csv")
    dask = pd.read_csv(tmp_path / "dask" / "results.csv")
    key = ["point", "method"]
    figures = ["ap30", "ap50", "ap70", "mb_sent_per_message", "loss_share"]
    pd.testing.assert_frame_equal(local.sort_values(key)[key + figures].reset_index(drop=True),
                                  dask.sort_values(key)[key + figures].reset_index(drop=True))
    assert outputs["dask"][1].strip() == outputs["local"][1].strip() == ""   # no log lines
    lines = lambda text: sorted(line for line in text.splitlines()  # noqa: E731
                                if line.startswith("done "))
    assert lines(outputs["dask"][0]) == lines(outputs["local"][0])
