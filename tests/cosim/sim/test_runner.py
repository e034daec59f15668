"""End to end: real SUMO, LiDAR, a tiny real CoCMT, codec, channel and Zenoh sessions."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from cocmt.checkpoint import save_checkpoint
from cocmt.config import ModelConfig
from cocmt.model import build_model
from cosim.core.config import load_scenario
from cosim.sim.runner import run
from cosim.sim.weights import load_model

SCENARIO = Path(__file__).resolve().parents[3] / "scenarios" / "intersection.yaml"
# Seed 1, 40 s in: three vehicles inside the tiny model's 12.8 m square in every frame, so
# AP is a number (with no ground truth it is NaN); the regimes themselves (detections
# placed by hand, a deadline the load misses) are test_regimes.py's.
FAST = {"seed": 1, "lidar.beams": 8, "traffic.warmup": "40s", "evaluation.range": "12.8m",
        "channel.medium.rate": "27Mbps", "channel.loss.model": "bernoulli",
        "channel.loss.probability": 0.2, "channel.deadline": "1s",
        "run.ladder": [1.0],     # one budget; the ladder's own tests ask for it
        "agents.max_senders": 4,  # four agent processes at most; more senders: their own test
        # the budget alone sizes a message, at fp32; the adaptive defaults have tests of
        # their own
        "channel.sizing.policy": "fixed", "channel.codec.precisions": ["fp32"]}


def _run(model, out, **kw):
    scenario = load_scenario(SCENARIO, {**FAST, **kw.pop("overrides", {})})
    return run(scenario, out=out, model=model, checkpoint_hash="tiny", frames=kw.pop("frames", 4),
               budget_bits=kw.pop("budget_bits", 0.15e6), **kw)


@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(300)
def test_bytes_cross_zenoh_and_ap_is_scored(model, cache, tmp_path):
    result = _run(model, tmp_path / "a")
    links, frames = result.links, result.frames
    cocmt = links[links.method == "cocmt"]
    assert (cocmt.bits_sent <= 0.15e6).all() and cocmt.bits_sent.sum() > 0
    # What arrived through Zenoh is what the channel let through: never more than sent,
    # nothing for fully lost messages, and some bytes in total.
    assert (links.bits_delivered <= links.bits_sent).all()
    assert links.bits_delivered.sum() > 0
    assert ((links.lost == links.fragments) <= (links.bits_delivered == 0)).all()
    assert (frames["gt"] > 0).all()
    for m in ("no_fusion", "late", "cocmt", "cocmt_whole"):
        s = result.summary["methods"][m]
        assert all(0.0 <= s[k] <= 1.0 for k in ("ap30", "ap50", "ap70"))    # never NaN
    assert set(frames.method) == {"no_fusion", "late", "cocmt", "cocmt_whole"}
    assert (frames[frames.method == "no_fusion"].bits_sent == 0).all()
    for name in ("frames.csv", "links.csv", "summary.json", "ap_vs_bandwidth.png",
                 "bits_per_frame.png", "bev.png", "config.yaml", "timings.csv"):
        assert (result.directory / name).stat().st_size > 0


@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(300)
def test_per_fragment_keeps_more_queries_than_whole_message_under_loss(model, cache, tmp_path):
    # fragment loss alone: the scheduled medium has no collisions to add to it; whole
    # messages without parity (one lost chunk loses the message)
    links = _run(model, tmp_path / "a", overrides={"channel.loss.probability": 0.5,
                                                   "channel.medium.access": "scheduled",
                                                   "channel.codec.parity": 0.0}).links
    held = links.groupby("method").items_held.sum()
    sent = links.groupby("method")["items"].sum()
    frags = links[links.method == "cocmt_whole"].fragments
    assert frags.min() >= 3  # the tiny model's 64-wide queries: ~4 fragments per message
    # 50 % fragment loss: per-fragment decoding keeps ~50 % of the queries, a whole
    # message survives only when all of its fragments do (0.5^4 ~ 6 %).
    assert held["cocmt"] > 0.35 * sent["cocmt"]
    assert held["cocmt"] > 3 * held["cocmt_whole"]


@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(300)
def test_parity_lets_a_whole_message_lose_half_its_chunks(model, cache, tmp_path):
    loss = {"channel.loss.probability": 0.5, "channel.medium.access": "scheduled"}
    # a budget below the tiny model's 16 queries, so that it decides how many travel
    plain = _run(model, tmp_path / "a", overrides={**loss, "channel.codec.parity": 0.0},
                 budget_bits=0.03e6).links
    coded = _run(model, tmp_path / "b", overrides={**loss, "channel.codec.parity": 1.0},
                 budget_bits=0.03e6).links
    whole = coded[(coded.method == "cocmt_whole") & (coded.fragments > 0)]
    # parity 1: as many parity chunks as data chunks, so any half of them rebuild it
    assert (whole.fragments % 2 == 0).all()
    arrived = whole.fragments - whole.lost - whole.late
    assert (whole.items_held[arrived >= whole.fragments // 2]
            == whole["items"][arrived >= whole.fragments // 2]).all()
    assert (whole.items_held[arrived < whole.fragments // 2] == 0).all()
    assert (arrived < whole.fragments).any() and (whole.items_held > 0).any()
    # the budget counts the parity: half the queries a message, more of them held
    assert whole["items"].mean() < 0.6 * plain[plain.method == "cocmt_whole"]["items"].mean()
    held = lambda t: t[t.method == "cocmt_whole"].items_held.sum()
    assert held(coded) > held(plain)
    # per-fragment messages carry no parity
    assert coded[coded.method == "cocmt"].equals(plain[plain.method == "cocmt"])


@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(300)
def test_pose_error_moves_what_the_ego_aligns_never_what_it_senses(model, cache, tmp_path):
    exact = _run(model, tmp_path / "a")
    noisy = _run(model, tmp_path / "b", overrides={"agents.pose_noise.xy": "1m",
                                                   "agents.pose_noise.yaw": "2deg"})
    # the same scene, sensing, messages and channel: sizes and fates are equal
    columns = ["frame", "method", "slot", "items", "bits_sent", "fragments", "lost"]
    pd.testing.assert_frame_equal(exact.links[columns], noisy.links[columns])
    frames = lambda r, m: r.frames[r.frames.method == m].reset_index(drop=True)
    # the ego alone is not aligned with anyone: no fusion is unchanged to the byte
    pd.testing.assert_frame_equal(frames(exact, "no_fusion"), frames(noisy, "no_fusion"))
    # the fusing methods align through the reported poses: their outcomes move
    # (where the boxes land: test_methods.py)
    for m in ("late", "cocmt"):
        assert (frames(noisy, m)["gt"] == frames(exact, m)["gt"]).all()
        assert not frames(noisy, m).detections.equals(frames(exact, m).detections)


@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(300)
def test_stale_captures_are_fused_with_their_age_recorded(model, cache, tmp_path):
    stale = {"agents.sync": "random_phase", "agents.age": "100ms"}
    first = _run(model, tmp_path / "a", overrides=stale)
    links = first.links[first.links.method == "cocmt"]
    assert ((links.capture_age_ms >= 100) & (links.capture_age_ms < 200)).all()
    assert links.capture_age_ms.nunique() > 1
    # a message up to 200 ms old is the frame's, not malformed, and is fused
    assert links.malformed.sum() == 0 and links.items_held.sum() > 0
    again = _run(model, tmp_path / "b", overrides=stale, use_cache=False)
    pd.testing.assert_frame_equal(first.links, again.links)
    pd.testing.assert_frame_equal(first.frames, again.frames)


@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(300)
def test_compensated_late_fusion_moves_only_stale_boxes_and_keeps_the_ladder(model, cache,
                                                                             tmp_path):
    methods = {"run.methods": ["late", "late_compensated"]}
    fresh = _run(model, tmp_path / "a", overrides=methods).frames
    rows = lambda t, m: t[t.method == m].drop(columns="method").reset_index(drop=True)
    # captures at the ego's instant: nothing is stale, nothing moves
    pd.testing.assert_frame_equal(rows(fresh, "late"), rows(fresh, "late_compensated"))
    stale = {**methods, "agents.age": "300ms", "run.ladder": [0.5, 1.0]}
    ladder = _run(model, tmp_path / "b", overrides=stale, frames=6)
    top = ladder.frames[ladder.frames.budget_bits == 0.15e6]
    assert not rows(top, "late").detections.equals(rows(top, "late_compensated").detections) \
        or not rows(top, "late").tp30.equals(rows(top, "late_compensated").tp30)
    # the top rung of a ladder is the run at that budget alone, state and all
    single = _run(model, tmp_path / "c", overrides={**stale, "run.ladder": [1.0]},
                  frames=6).frames
    pd.testing.assert_frame_equal(top.reset_index(drop=True), single.reset_index(drop=True))


@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(300)
def test_one_seed_gives_identical_tables_from_scratch_and_from_the_cache(model, cache, tmp_path):
    first = _run(model, tmp_path / "a", use_cache=True)      # fills the perception cache
    again = _run(model, tmp_path / "b", use_cache=True)      # reads it back
    fresh = _run(model, tmp_path / "c", use_cache=False)     # recomputes everything
    assert again.summary["perception_cache_hits"] == 4 and first.summary["perception_cache_hits"] == 0
    for name in ("frames.csv", "links.csv"):
        a = (tmp_path / "a" / name).read_bytes()
        assert a == (tmp_path / "b" / name).read_bytes() == (tmp_path / "c" / name).read_bytes()
    other = _run(model, tmp_path / "d", seed=9)
    assert not other.frames.equals(first.frames)


@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(300)
def test_budget_shapes_what_is_sent(model, cache, tmp_path):
    small = _run(model, tmp_path / "a", budget_bits=0.03e6).links
    large = _run(model, tmp_path / "b", budget_bits=0.12e6).links
    for links, budget in ((small, 0.03e6), (large, 0.12e6)):
        assert (links.bits_sent <= budget).all()
    k_small = small[small.method == "cocmt"]["items"].max()
    k_large = large[large.method == "cocmt"]["items"].max()
    assert 0 < k_small < k_large <= 16


@pytest.mark.slow
@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(600)
def test_agent_processes_give_the_same_tables_as_one_process(model, cache, tmp_path):
    # 3 Mbps, a 35 ms deadline and background beacons: some fragments are lost in both
    # modes; two budgets, which the agents must size and send in the ego's order, under
    # fair sharing with the precision chosen per message (the agents read each frame's
    # medium from the ego to size the next), and with pose error
    tight = {"channel.medium.rate": "3Mbps", "channel.deadline": "35ms",
             "channel.background.enabled": True, "run.ladder": [0.5, 1.0],
             "channel.sizing.policy": "fair_share",
             "channel.codec.precisions": ["fp32", "fp16", "int8"],
             # every process reports the pose the ego's would: error and bias included
             "agents.pose_noise.xy": "0.3m", "agents.pose_noise.yaw": "0.5deg",
             "agents.pose_noise.bias_xy": "0.2m"}
    inline = _run(model, tmp_path / "a", use_cache=False, overrides=tight)
    spawned = _run(model, tmp_path / "b", agents="spawn", overrides=tight)
    columns = ["frame", "method", "budget_bits", "slot", "vehicle", "items", "precision",
               "bits_sent", "fragments", "lost", "late", "bits_delivered", "items_held"]
    assert sorted(set(spawned.links.budget_bits)) == [0.075e6, 0.15e6]
    pd.testing.assert_frame_equal(inline.links[columns], spawned.links[columns])
    assert spawned.links.bits_delivered.sum() > 0 and spawned.links.lost.sum() > 0
    # the air, not the budget, sized CoCMT's messages, and what each report told the
    # senders changed their size after the first frame (sized from beacons alone)
    top = spawned.links[(spawned.links.method == "cocmt") & (spawned.links.budget_bits == 0.15e6)]
    assert (top.bits_sent < 0.15e6).all() and top.groupby("frame").bits_sent.max().nunique() > 1
    # what each fusion made of it, frame by frame, and how it scored
    scored = ["frame", "method", "budget_bits", "gt", "queries_fused", "detections", "tp30",
              "tp50", "tp70"]
    pd.testing.assert_frame_equal(inline.frames[scored], spawned.frames[scored])
    assert (inline.frames["gt"] > 0).all()
    for name, values in inline.summary["methods"].items():
        for key in ("ap30", "ap50", "ap70"):
            assert np.isfinite(values[key]), (name, key)
            assert values[key] == pytest.approx(spawned.summary["methods"][name][key], abs=1e-9)


@pytest.mark.slow
@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(600)
def test_ego_goes_on_when_an_agent_process_stops(model, cache, tmp_path):
    import multiprocessing

    from cosim.sim.agent import _entry
    from cosim.link.transport import Keys, LinkSpec

    socket = f"unixsock-stream/{tmp_path}/hub.sock"
    overrides = {"transport.listen": [socket], "transport.run_id": "stoptest",
                 "transport.sender_timeout": "3s", "transport.connect_timeout": "60s"}
    scenario = load_scenario(SCENARIO, {**FAST, **overrides})
    spec = LinkSpec((socket,), "client", Keys("cosim", "stoptest"), 60.0, 60.0)
    context = multiprocessing.get_context("spawn")
    # Slot 1 leaves after two frames; slots 2-4 stay for all four.
    agents = [context.Process(target=_entry, args=(scenario, slot, spec, 0, 2 if slot == 1 else 4,
                                                   0.15e6, model, os.getpid()), daemon=True)
              for slot in (1, 2, 3, 4)]
    for p in agents:
        p.start()
    try:
        result = run(scenario, out=tmp_path / "x", model=model, checkpoint_hash="tiny", frames=4,
                     budget_bits=0.15e6, agents="external")
    finally:
        for p in agents:
            p.join(timeout=30)
            if p.is_alive():
                p.kill()
    links = result.links
    gone = links[(links.slot == 1) & (links.frame >= 2)]
    assert len(gone) > 0 and gone.missing.all() and (gone.bits_sent == 0).all()
    stayed = links[(links.slot != 1) | (links.frame < 2)]
    assert not stayed.missing.any()
    assert result.summary["frames"] == 4


def test_scenario_switches_rebuild_the_shipped_model_with_its_weights():
    plain, _ = load_model(load_scenario(SCENARIO))
    switched, _ = load_model(load_scenario(SCENARIO, {"model.detection_threshold": 0.3,
                                                      "model.score_threshold": 0.4,
                                                      "model.proximity": "20m"}))
    assert (switched.config.detection_threshold, switched.config.score_threshold) == (0.3, 0.4)
    assert switched.config.proximity_m == 20.0 and plain.config.proximity_m == 10.0
    a, b = plain.state_dict(), switched.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    plain_nms, _ = load_model(load_scenario(SCENARIO, {"model.merge_iou": 1.0}))
    assert plain.config.merge_iou == 0.5 and plain_nms.config.merge_iou is None


def test_the_perception_cache_key_ignores_what_the_ego_reports_but_not_what_it_sees():
    from cosim.scene.perception import perception_key
    base = load_scenario(SCENARIO)
    keep = load_scenario(SCENARIO, {"evaluation.drop_self": False})
    wider = load_scenario(SCENARIO, {"evaluation.range": "60m"})
    assert keep.evaluation.drop_self is False and base.evaluation.drop_self is True
    assert perception_key(base, 0, "w") == perception_key(keep, 0, "w")
    assert perception_key(base, 0, "w") != perception_key(wider, 0, "w")
    assert perception_key(base, 0, "w") != perception_key(base, 1, "w")


@pytest.mark.parametrize("overrides, key, value", [
    ({"agents.max_agents": 6}, "agents.max_agents", "max_agents 5"),
    ({"evaluation.range": "60m"}, "evaluation.range", "range 51.2m"),
])
def test_a_scenario_that_asks_more_of_the_checkpoint_than_it_was_built_for_is_refused(
        overrides, key, value):
    from cosim.core.errors import ConfigError

    with pytest.raises(ConfigError) as info:
        load_model(load_scenario(SCENARIO, overrides))
    assert info.value.path == key and value in str(info.value)
    assert "cocmt-cpu.pt" in str(info.value)
    fewer, _ = load_model(load_scenario(SCENARIO, {"agents.max_agents": 3}))   # fewer CAVs: fine
    assert fewer.config.max_agents == 5


def test_a_model_handed_to_run_is_checked_before_any_frame(model, cache, tmp_path):
    from cosim.core.errors import ConfigError

    scenario = load_scenario(SCENARIO, {**FAST, "agents.max_agents": 6})
    with pytest.raises(ConfigError, match="max_agents 5") as info:
        run(scenario, out=tmp_path / "x", model=model, checkpoint_hash="tiny", frames=1)
    assert info.value.path == "agents.max_agents"


@pytest.mark.slow
@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(300)
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_run_killed_outright_takes_its_agent_processes_with_it(tmp_path, processes):
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, build_model(ModelConfig.tiny(max_agents=5, fusion_queries=16), 0))
    sets = [f"--set={k}={v}" for k, v in {**FAST, "model.checkpoint": ckpt}.items()]
    argv = [sys.executable, "-m", "cosim.cli", "run", str(SCENARIO), "--agents", "spawn",
            "--frames", "400", "--out", str(tmp_path / "run"), "--quiet", *sets]
    env = {**os.environ, "COSIM_CACHE": str(tmp_path / "cache")}
    log = tmp_path / "stderr.txt"
    with log.open("wb") as stderr:
        run_process = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=stderr, env=env)
    seen: set[int] = set()
    try:
        deadline = time.monotonic() + 200     # until the 4 agents and the ego's socket are up
        while time.monotonic() < deadline and run_process.poll() is None:
            seen |= processes.descendants(run_process.pid)
            if len(processes.alive(seen)) >= 4 and processes.sockets([run_process.pid]):
                break
            time.sleep(0.05)
        else:
            pytest.fail(f"the run's agents were not seen ({run_process.poll()}): "
                        f"{log.read_text()[-500:]}")
        run_process.kill()
        run_process.wait()
        deadline = time.monotonic() + 30
        while processes.alive(seen) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not processes.alive(seen), f"left running: {sorted(processes.alive(seen))}"
    finally:
        for pid in processes.alive(seen):
            os.kill(pid, signal.SIGKILL)
        run_process.kill()
        run_process.wait()


@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(600)
def test_the_ladder_scores_every_budget_as_its_own_run_would(model, cache, tmp_path):
    """One run over budgets 1/4, 1/2 and 1 of 0.15 Mb: each rung's tables and AP are those
    of a run at that budget alone, the top rung is the summary's headline, and a method
    whose message is the same at two rungs (late fusion's few boxes) scores the same."""
    ladder = _run(model, tmp_path / "ladder", overrides={"run.ladder": [0.25, 0.5, 1.0]})
    budgets = [p["budget_bits"] for p in ladder.summary["ladder"]]
    assert budgets == [0.0375e6, 0.075e6, 0.15e6]
    assert ladder.summary["methods"] == ladder.summary["ladder"][-1]["methods"]
    for budget in (0.15e6, 0.0375e6):
        alone = _run(model, tmp_path / f"alone-{budget:g}", budget_bits=budget)
        rung = next(p for p in ladder.summary["ladder"] if p["budget_bits"] == budget)
        assert rung["methods"] == alone.summary["methods"]
        for table in ("links", "frames"):
            mine = getattr(ladder, table)
            mine = mine[mine.budget_bits == budget].reset_index(drop=True)
            pd.testing.assert_frame_equal(mine, getattr(alone, table))
    cocmt = [p["methods"]["cocmt"] for p in ladder.summary["ladder"]]
    assert [c["items_per_message"] for c in cocmt] == sorted(c["items_per_message"] for c in cocmt)
    assert cocmt[0]["items_per_message"] < cocmt[-1]["items_per_message"]
    late = [p["methods"]["late"] for p in ladder.summary["ladder"]]
    assert late[1] == late[2]                # the same boxes fit both: the same everything
    assert set(ladder.accumulators) == {"no_fusion", "late", "cocmt", "cocmt_whole"}
    assert sorted(ladder.ladder) == budgets


@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(300)
def test_background_beacons_share_the_medium_and_show_in_the_cbr(model, cache, tmp_path):
    """The same frames with the connected vehicles within 300 m beaconing: each frame
    counts its beacons and the CBR rises (test_background: what they do to arrivals)."""
    quiet = _run(model, tmp_path / "quiet", overrides={"channel.medium.rate": "6Mbps"})
    busy = _run(model, tmp_path / "busy", overrides={"channel.medium.rate": "6Mbps",
                                                     "channel.background.enabled": True})
    assert (quiet.frames.beacons == 0).all() and (busy.frames.beacons > 0).all()
    assert (busy.frames.cbr >= quiet.frames.cbr).all()
    assert busy.summary["methods"]["cocmt"]["cbr"] > quiet.summary["methods"]["cocmt"]["cbr"]
    assert (quiet.frames[quiet.frames.method == "no_fusion"].cbr == 0).all()


@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(600)
def test_fair_share_sizing_fits_the_air_and_every_new_option_is_deterministic(model, cache,
                                                                              tmp_path):
    """3 Mbps and a 40 ms deadline, where the tiny model's messages (4 fragments each)
    from four CAVs cannot all land: fixed sizing sends all and much of it is late; the
    fair share sends what the air carries. With background beacons, fair sharing, the
    ladder, the carried queue, every CAV on the air and the mixed message on, one seed
    still gives identical tables."""
    channel = {"channel.medium.rate": "3Mbps", "channel.deadline": "40ms",
               "channel.loss.model": "physical"}
    fixed = _run(model, tmp_path / "fixed", overrides=channel, budget_bits=1e6)
    adaptive = {**channel, "channel.sizing.policy": "fair_share"}
    fair = _run(model, tmp_path / "fair", overrides=adaptive, budget_bits=1e6)
    f, a = fixed.summary["methods"]["cocmt"], fair.summary["methods"]["cocmt"]
    assert f["late_share"] > 0.2 and a["late_share"] < 0.05
    assert a["mb_sent_per_message"] < f["mb_sent_per_message"]
    assert (fair.links.bits_sent <= 1e6).all()
    everything = {**adaptive, "channel.background.enabled": True, "run.ladder": [0.5, 1.0],
                  "channel.queue.policy": "carry", "agents.max_senders": 15,
                  "channel.codec.box_tail": "all"}
    one = _run(model, tmp_path / "one", overrides=everything, budget_bits=1e6)
    two = _run(model, tmp_path / "two", overrides=everything, budget_bits=1e6)
    for name in ("frames.csv", "links.csv"):
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes()
    assert (one.frames.beacons > 0).all()


@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(600)
def test_every_cav_in_range_loads_the_medium_and_the_ego_fuses_at_most_l_minus_1(
        model, cache, tmp_path):
    """Every CAV within 70 m sends; the ego fuses at most L-1 = 2 of them: the nearest
    whose message arrived (``nearest_received``), or the nearest (``nearest``)."""
    lossy = {"agents.max_agents": 3, "channel.medium.rate": "6Mbps",
             "channel.loss.probability": 0.5}
    every = _run(model, tmp_path / "every", overrides={**lossy, "agents.max_senders": 15})
    fused_only = _run(model, tmp_path / "fused", overrides={**lossy, "agents.senders": "fused"})
    links = every.links
    assert links.groupby("frame").slot.max().min() > 2      # more on the air than fused
    assert fused_only.links.slot.max() == 2
    for (frame, method), rows in links.groupby(["frame", "method"]):
        rows = rows.sort_values("slot")
        heard = rows[rows.items_held > 0].slot.tolist()
        assert rows[rows.fused].slot.tolist() == heard[:2], (frame, method)
    fused = links[links.fused]
    assert (every.frames.set_index(["frame", "method"]).queries_fused
            == fused.groupby(["frame", "method"]).items_held.sum()
            .reindex(every.frames.set_index(["frame", "method"]).index, fill_value=0)).all()
    # the extra senders hold the air: the busy ratio rises on every frame with one
    mine = every.frames[every.frames.method == "cocmt"].set_index("frame").cbr
    theirs = fused_only.frames[fused_only.frames.method == "cocmt"].set_index("frame").cbr
    assert (mine > theirs).all()
    nearest = _run(model, tmp_path / "nearest", overrides={**lossy, "agents.fuse": "nearest"})
    assert set(nearest.links[nearest.links.fused].slot) == {1, 2}
    assert (nearest.links[nearest.links.slot > 2].fused == False).all()  # noqa: E712


@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(600)
def test_a_carried_queue_spends_the_next_frames_air_on_stale_fragments(model, cache, tmp_path):
    """3 Mbps, a 40 ms deadline and messages cut into 400 B fragments (each with 169 B of
    headers), among the beacons of every vehicle around: most of each message misses the air.
    Flushed (drop_stale), every frame starts afresh; carried, each frame's message waits
    behind the last one's leftovers, so less of it arrives, and links.csv says how much
    was queued ahead and how much of the message the full queue dropped."""
    channel = {"channel.medium.rate": "3Mbps", "channel.deadline": "40ms",
               "channel.codec.mtu_bytes": 400, "channel.background.enabled": True,
               "channel.background.senders": "all",
               "run.methods": ["cocmt"]}
    flushed = _run(model, tmp_path / "flushed", overrides=channel, budget_bits=1e6)
    carried = _run(model, tmp_path / "carried", budget_bits=1e6,
                   overrides={**channel, "channel.queue.policy": "carry",
                              "channel.queue.limit": 20})
    f, c = flushed.links, carried.links
    assert (f.queued == 0).all() and (f.queue_dropped == 0).all()
    first = ["bits_sent", "fragments", "lost", "late", "bits_delivered"]
    pd.testing.assert_frame_equal(f[f.frame == 0][first], c[c.frame == 0][first])
    later = c[c.frame > 0]
    assert (later.queued > 0).any() and (later.queue_dropped > 0).any()
    assert (later.queued + later.fragments - later.queue_dropped <= 20).all()   # the bound
    assert later.bits_delivered.sum() < f[f.frame > 0].bits_delivered.sum()


@pytest.mark.sumo
@pytest.mark.zenoh
@pytest.mark.timeout(300)
def test_a_mixed_fleet_runs_camera_cars_beside_lidar_cars(cache, tmp_path):
    torch.manual_seed(0)
    model = build_model(ModelConfig.tiny(max_agents=5, fusion_queries=16, score_threshold=0.0,
                                         detection_threshold=0.0, cohead_residual=True,
                                         camera_detector=True), 0).eval()
    # A LiDAR ego among camera CAVs (V2V-H); the shares' draw is test_fleet.py's.
    mixed = {"agents.modality.lidar": 0.0, "agents.modality.camera": 1.0,
             "camera.width": 64, "camera.height": 32}
    result = _run(model, tmp_path / "mixed", overrides=mixed, frames=3)
    links = result.links
    assert len(links) and set(links.sensor) == {"camera"}
    assert set(_run(model, tmp_path / "lidar", frames=1).links.sensor) == {"lidar"}
    cocmt = links[links.method == "cocmt"]
    assert cocmt[cocmt.sensor == "camera"].bits_sent.sum() > 0  # camera cars send queries
    for m in ("no_fusion", "late", "cocmt"):
        assert 0.0 <= result.summary["methods"][m]["ap30"] <= 1.0
    again = _run(model, tmp_path / "again", overrides=mixed, frames=3)
    pd.testing.assert_frame_equal(again.links, links)            # from the cache, the same
