"""What the run and sweep figures show: their axes, one curve or marker per thing drawn,
and the values drawn, read back from the matplotlib Figures."""

from types import SimpleNamespace

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest
from matplotlib.colors import to_rgba
from matplotlib.patches import Circle, Polygon, Rectangle

from cocmt.boxes import corners_bev, transform_boxes
from cosim.sim.plots import (bird_eye_figure, bits_per_frame_figure, plot_run, run_figures,
                             sweep_curves, sweep_figures)

LABELS = {"no_fusion": "no fusion", "late": "late fusion", "cocmt": "CoCMT (per-fragment)"}
# budget (Mb) -> method -> (Mb delivered per message, AP@0.5, AP@0.7): a two-rung ladder
LADDER = {0.25: {"no_fusion": (0.0, 0.41, 0.22), "late": (0.010, 0.55, 0.31),
                 "cocmt": (0.12, 0.63, 0.38)},
          0.5: {"no_fusion": (0.0, 0.41, 0.22), "late": (0.012, 0.55, 0.31),
                "cocmt": (0.28, 0.71, 0.44)}}
BUDGET_BITS = 0.5e6


@pytest.fixture(autouse=True)
def close_figures():
    yield
    plt.close("all")


def curves(ax) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every labelled line of ``ax``: label -> (x, y)."""
    return {line.get_label(): (np.asarray(line.get_xdata(), float),
                               np.asarray(line.get_ydata(), float))
            for line in ax.get_lines() if not line.get_label().startswith("_")}


def pose(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 1.8], [0, 0, 0, 1.0]])


def links() -> pd.DataFrame:
    """Five frames, two CAV slots at the top budget; late and CoCMT send, no fusion
    sends nothing. Slot 1 is 15 m away in LOS and loses nothing; slot 2 is 62 m away
    behind a building and loses one of its 3 fragments, late in frames 0 and 1."""
    rows = []
    for frame in range(5):
        for method, mb in (("late", 0.012), ("cocmt", 0.28)):
            for slot in (1, 2):
                sent = (mb + 0.01 * frame + 0.002 * slot) * 1e6
                rows.append({"frame": frame, "method": method, "budget_bits": BUDGET_BITS,
                             "slot": slot, "fragments": 3, "bits_sent": sent,
                             "bits_delivered": 0.5 * sent if slot == 2 else sent,
                             "distance_m": 15.0 if slot == 1 else 62.0,
                             "condition": "LOS" if slot == 1 else "NLOS",
                             "lost": 0 if slot == 1 else 1,
                             "late": 1 if slot == 2 and frame < 2 else 0})
        rows.append({"frame": frame, "method": "no_fusion", "budget_bits": BUDGET_BITS,
                     "slot": 1, "fragments": 0, "bits_sent": 0.0, "bits_delivered": 0.0,
                     "distance_m": 15.0, "condition": "LOS", "lost": 0, "late": 0})
    frame = pd.DataFrame(rows)
    lower = frame.assign(budget_bits=BUDGET_BITS / 2, lost=3)   # another rung, not drawn
    return pd.concat([lower, frame], ignore_index=True)


def bev() -> dict:
    ego = pose(100.0, 50.0, 0.3)
    return {"frame": 7, "gt_only_cav": 2,
            "agents": [ego, pose(120.0, 40.0, 1.0), pose(80.0, 70.0, -2.0)],
            "buildings": np.array([[110.0, 60.0, 5.0, 10.0, 8.0, 10.0, 0.2]]),
            "gt_boxes": np.array([[5.0, 2.0, -1.0, 4.5, 1.8, 1.6, 0.1],
                                  [-10.0, 8.0, -1.0, 4.5, 1.8, 1.6, 1.2],
                                  [20.0, -15.0, -1.0, 4.5, 1.8, 1.6, -0.4]]),
            "detections": {"late": (np.array([[5.2, 2.1, -1.0, 4.4, 1.8, 1.6, 0.1]]),
                                    np.array([0.9])),
                           "cocmt": (np.array([[5.1, 2.0, -1.0, 4.5, 1.8, 1.6, 0.1],
                                               [-9.8, 8.1, -1.0, 4.5, 1.8, 1.6, 1.2]]),
                                     np.array([0.9, 0.6]))}}


def run_result(directory, with_bev: bool = True) -> SimpleNamespace:
    ladder = [{"budget_bits": mb * 1e6,
               "methods": {m: {"mb_sent_per_message": mb if m != "no_fusion" else 0.0,
                               "mb_delivered_per_message": dlvd, "ap50": a50, "ap70": a70,
                               "cbr": 0.0 if m == "no_fusion" else min(1.0, 2 * dlvd)}
                           for m, (dlvd, a50, a70) in methods.items()}}
              for mb, methods in LADDER.items()]
    summary = {"budget_bits": BUDGET_BITS, "methods": ladder[-1]["methods"], "ladder": ladder}
    return SimpleNamespace(directory=directory, summary=summary, links=links(),
                           bev=bev() if with_bev else {})


SCENARIO = SimpleNamespace(name="intersection", agents=SimpleNamespace(comm_range_m=70.0),
                           evaluation=SimpleNamespace(range_m=51.2))


# ---------------------------------------------------------------- one run


def test_ap_vs_bandwidth_draws_a_curve_per_method_over_the_ladder():
    fig = run_figures(run_result(None), SCENARIO)["ap_vs_bandwidth.png"]
    assert fig.get_suptitle() == "intersection: AP vs bandwidth (budgets up to 0.5 Mb)"
    axes = fig.get_axes()
    assert len(axes) == 2
    for ax, key, name in zip(axes, (1, 2), ("AP@0.5", "AP@0.7")):
        assert ax.get_ylabel() == name and ax.get_ylim() == (0.0, 1.0)
        assert ax.get_xlabel().startswith("budget per CAV message [Mb]")
        assert ax.get_xscale() == "log"
        drawn = curves(ax)
        assert list(drawn) == [LABELS[m] for m in LADDER[0.5]]
        for method in LADDER[0.5]:
            x, y = drawn[LABELS[method]]
            np.testing.assert_allclose(x, [0.25, 0.5])
            np.testing.assert_array_equal(y, [LADDER[b][method][key] for b in (0.25, 0.5)])
    assert [t.get_text() for t in axes[0].get_legend().get_texts()] == [
        LABELS[m] for m in LADDER[0.5]]


def test_ap_vs_delivered_draws_each_point_at_the_bits_that_arrived():
    fig = run_figures(run_result(None), SCENARIO)["ap_vs_delivered.png"]
    for ax, key in zip(fig.get_axes(), (1, 2)):
        assert ax.get_xlabel().startswith("bits delivered per CAV message [Mb]")
        for method in LADDER[0.5]:
            x, y = curves(ax)[LABELS[method]]
            np.testing.assert_allclose(x, [max(LADDER[b][method][0], 1e-4) for b in (0.25, 0.5)])
            np.testing.assert_array_equal(y, [LADDER[b][method][key] for b in (0.25, 0.5)])


def test_ap_vs_cbr_draws_each_point_at_the_busy_ratio_it_made():
    fig = run_figures(run_result(None), SCENARIO)["ap_vs_cbr.png"]
    for ax, key in zip(fig.get_axes(), (1, 2)):
        assert ax.get_xscale() == "linear" and ax.get_xlim() == (0.0, 1.0)
        for method in LADDER[0.5]:
            x, y = curves(ax)[LABELS[method]]
            want = [0.0 if method == "no_fusion" else min(1.0, 2 * LADDER[b][method][0])
                    for b in (0.25, 0.5)]
            np.testing.assert_allclose(x, want)
            np.testing.assert_array_equal(y, [LADDER[b][method][key] for b in (0.25, 0.5)])


def test_ap_vs_bandwidth_joins_a_methods_points_in_order_of_budget():
    from cosim.sim.plots import ap_vs_bandwidth_figure

    points = pd.DataFrame([{"method": "cocmt", "budget_bits": mb * 1e6, "ap50": a, "ap70": a / 2}
                           for mb, a in ((0.3, 0.7), (0.1, 0.5), (0.2, 0.6))])
    (ax50, ax70) = ap_vs_bandwidth_figure(points, title="t").get_axes()
    x, y = curves(ax50)[LABELS["cocmt"]]
    np.testing.assert_allclose(x, [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(y, [0.5, 0.6, 0.7])
    np.testing.assert_array_equal(curves(ax70)[LABELS["cocmt"]][1], [0.25, 0.3, 0.35])


def test_a_whole_map_is_drawn_once_at_the_bits_it_sent_and_where2comm_along_the_budgets():
    from cosim.sim.plots import ap_vs_bandwidth_figure

    points = pd.DataFrame(
        [{"method": "attfuse_x16", "budget_bits": mb * 1e6, "ap50": 0.8, "ap70": 0.6,
          "mb_sent_per_message": 0.56} for mb in (0.1, 0.2)]
        + [{"method": "where2comm", "budget_bits": mb * 1e6, "ap50": a, "ap70": a / 2,
            "mb_sent_per_message": mb * 0.9} for mb, a in ((0.1, 0.5), (0.2, 0.6))])
    (ax50, _) = ap_vs_bandwidth_figure(points, title="t").get_axes()
    drawn = curves(ax50)
    x, y = drawn["AttFuse (x16)"]
    np.testing.assert_allclose(x, [0.56])
    np.testing.assert_array_equal(y, [0.8])
    np.testing.assert_allclose(drawn["Where2comm"][0], [0.1, 0.2])


def test_pdr_vs_distance_draws_the_share_not_dropped_and_in_time_per_condition():
    fig = run_figures(run_result(None), SCENARIO)["pdr_vs_distance.png"]
    (ax,) = fig.get_axes()
    assert ax.get_xlabel() == "sender-ego distance [m]"
    drawn = curves(ax)
    # the top budget only: 10 messages of 3 fragments per condition (no fusion sends none)
    assert sorted(drawn) == sorted(["LOS: not dropped (30 fragments)", "LOS: in time",
                                    "NLOS: not dropped (30 fragments)", "NLOS: in time"])
    np.testing.assert_array_equal(drawn["LOS: not dropped (30 fragments)"][0], [15.0])
    np.testing.assert_array_equal(drawn["LOS: not dropped (30 fragments)"][1], [1.0])
    np.testing.assert_array_equal(drawn["NLOS: not dropped (30 fragments)"][0], [65.0])
    np.testing.assert_allclose(drawn["NLOS: not dropped (30 fragments)"][1], [20 / 30])
    np.testing.assert_allclose(drawn["NLOS: in time"][1], [(20 - 4) / 30])


def test_bits_per_frame_draws_sent_and_delivered_per_sending_method_and_the_budget():
    fig = bits_per_frame_figure(links(), BUDGET_BITS)
    (ax,) = fig.get_axes()
    assert ax.get_xlabel() == "frame (10 Hz)" and ax.get_ylabel() == "bits per CAV message [Mb]"
    assert ax.get_ylim()[0] == 0.0
    drawn = curves(ax)
    assert sorted(drawn) == sorted(["budget", "late fusion: sent", "late fusion: delivered",
                                    "CoCMT (per-fragment): sent",
                                    "CoCMT (per-fragment): delivered"])
    frames = np.arange(5)
    for method, mb in (("late", 0.012), ("cocmt", 0.28)):
        sent = mb + 0.01 * frames + 0.003           # the mean of slots 1 and 2
        delivered = (mb + 0.01 * frames + 0.002 + 0.5 * (mb + 0.01 * frames + 0.004)) / 2
        x, y = drawn[f"{LABELS[method]}: sent"]
        np.testing.assert_array_equal(x, frames)
        np.testing.assert_allclose(y, sent, rtol=1e-12)
        x, y = drawn[f"{LABELS[method]}: delivered"]
        np.testing.assert_array_equal(x, frames)
        np.testing.assert_allclose(y, delivered, rtol=1e-12)
    lines = {line.get_label(): line for line in ax.get_lines()}
    assert lines["late fusion: sent"].get_linestyle() == "-"
    assert lines["late fusion: delivered"].get_linestyle() == ":"
    np.testing.assert_array_equal(drawn["budget"][1], [0.5, 0.5])


def test_bits_per_frame_without_links_draws_only_the_budget():
    (ax,) = bits_per_frame_figure(pd.DataFrame(), BUDGET_BITS).get_axes()
    assert list(curves(ax)) == ["budget"]


def _polygons(ax, colour: str, *, filled: bool) -> list[np.ndarray]:
    return [p.get_xy()[:-1] for p in ax.patches
            if isinstance(p, Polygon) and p.get_fill() == filled
            and np.allclose(p.get_facecolor() if filled else p.get_edgecolor(), to_rgba(colour))]


def _same_corners(drawn: list[np.ndarray], boxes: np.ndarray) -> None:
    assert len(drawn) == len(boxes)
    for got, want in zip(drawn, corners_bev(boxes)):
        np.testing.assert_allclose(got, want, atol=1e-9)


def test_bird_eye_draws_the_frame_in_the_egos_frame():
    frame = bev()
    fig = bird_eye_figure(frame, 70.0, 51.2)
    (ax,) = fig.get_axes()
    assert ax.get_xlabel() == "x, ego frame [m]" and ax.get_ylabel() == "y, ego frame [m]"
    assert ax.get_title() == "frame 7: 2 objects only a CAV sees"
    assert ax.get_xlim() == ax.get_ylim() == (-73.5, 73.5)      # the larger range, 5 % more
    _same_corners(_polygons(ax, "tab:green", filled=False), frame["gt_boxes"])
    _same_corners(_polygons(ax, "tab:red", filled=False), frame["detections"]["cocmt"][0])
    ego_inv = np.linalg.inv(frame["agents"][0])
    _same_corners(_polygons(ax, "0.85", filled=True), transform_boxes(frame["buildings"], ego_inv))
    markers = [(line.get_marker(), line.get_xdata()[0], line.get_ydata()[0])
               for line in ax.get_lines()]
    assert [m for m, _, _ in markers] == ["*", "P", "P"]
    for (_, x, y), agent in zip(markers, frame["agents"]):
        np.testing.assert_allclose([x, y], (ego_inv @ agent)[:2, 3], atol=1e-9)
    (circle,) = [p for p in ax.patches if isinstance(p, Circle)]
    assert circle.get_radius() == 70.0 and tuple(circle.center) == (0.0, 0.0)
    (square,) = [p for p in ax.patches if type(p) is Rectangle]
    assert square.get_xy() == (-51.2, -51.2)
    assert (square.get_width(), square.get_height()) == (102.4, 102.4)
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    assert texts == ["ground truth", "CoCMT (per-fragment)", "ego", "CAV", "70 m comm range",
                     "evaluation range", "building"]


def test_bird_eye_draws_the_method_asked_for():
    frame = bev()
    (ax,) = bird_eye_figure(frame, 70.0, 51.2, method="late").get_axes()
    _same_corners(_polygons(ax, "tab:red", filled=False), frame["detections"]["late"][0])
    assert "late fusion" in [t.get_text() for t in ax.get_legend().get_texts()]


def test_a_run_without_a_kept_frame_has_no_bird_eye_and_plot_run_writes_what_it_draws(tmp_path):
    assert list(run_figures(run_result(None, with_bev=False), SCENARIO)) == [
        "ap_vs_bandwidth.png", "ap_vs_delivered.png", "ap_vs_cbr.png", "bits_per_frame.png",
        "pdr_vs_distance.png"]
    plt.close("all")
    plot_run(run_result(tmp_path), SCENARIO)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "ap_vs_bandwidth.png", "ap_vs_cbr.png", "ap_vs_delivered.png", "bev.png",
        "bits_per_frame.png", "pdr_vs_distance.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in tmp_path.iterdir())
    assert plt.get_fignums() == []           # every figure written is closed


# ---------------------------------------------------------------- a sweep


def sweep_points() -> pd.DataFrame:
    """Three methods x three budgets x two loss rates; AP a known function of each."""
    return pd.DataFrame([{"method": m, "budget_bits": b, "loss": loss,
                          "ap50": 0.3 + 0.1 * i + 0.05 * j - loss / 2,
                          "ap70": 0.2 + 0.1 * i + 0.05 * j - loss / 2}
                         for i, m in enumerate(LABELS) for j, b in enumerate((0.1e6, 0.5e6, 2e6))
                         for loss in (0.0, 0.2)]).sample(frac=1.0, random_state=0)  # any row order


def test_sweep_draws_one_ap_vs_bandwidth_curve_per_method_and_loss():
    figures = sweep_figures(sweep_points())
    assert list(figures) == ["sweep_ap_vs_bandwidth_ap50.png", "sweep_ap_vs_bandwidth_ap70.png",
                             "sweep_ap_vs_loss.png"]
    for name, key, base in (("ap50", "AP@0.5", 0.3), ("ap70", "AP@0.7", 0.2)):
        (ax,) = figures[f"sweep_ap_vs_bandwidth_{name}.png"].get_axes()
        assert ax.get_ylabel() == key and ax.get_xscale() == "log" and ax.get_ylim() == (0.0, 1.0)
        assert ax.get_xlabel() == "bandwidth budget per CAV message [Mb] (log)"
        drawn = curves(ax)
        assert len(drawn) == 6
        for i, method in enumerate(LABELS):
            for loss in (0.0, 0.2):
                x, y = drawn[f"{LABELS[method]}, loss {loss:g}"]
                np.testing.assert_allclose(x, [0.1, 0.5, 2.0])
                np.testing.assert_allclose(y, base + 0.1 * i + 0.05 * np.arange(3) - loss / 2)
        alphas = {line.get_label(): line.get_alpha() for line in ax.get_lines()}
        assert alphas["late fusion, loss 0"] == 1.0
        assert alphas["late fusion, loss 0.2"] == pytest.approx(0.4)


def test_sweep_draws_one_ap_vs_loss_curve_per_method_and_budget():
    (ax,) = sweep_figures(sweep_points())["sweep_ap_vs_loss.png"].get_axes()
    assert ax.get_xlabel() == "fragment loss probability (Bernoulli)"
    assert ax.get_ylabel() == "AP@0.5"
    drawn = curves(ax)
    assert len(drawn) == 9
    for i, method in enumerate(LABELS):
        for j, mb in enumerate((0.1, 0.5, 2.0)):
            x, y = drawn[f"{LABELS[method]}, {mb:g} Mb"]
            np.testing.assert_allclose(x, [0.0, 0.2])
            np.testing.assert_allclose(y, 0.3 + 0.1 * i + 0.05 * j - np.array([0.0, 0.1]))


def test_sweep_curves_writes_every_figure_and_closes_it(tmp_path):
    paths = sweep_curves(sweep_points(), tmp_path)
    assert [p.name for p in paths] == list(sweep_figures(sweep_points()))
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in paths)


def test_camera_views_draw_the_boxes_each_camera_sees_where_they_project():
    from cosim.core.config import CameraConfig, CameraMount
    from cosim.scene import camera
    from cosim.scene.ground import ASPHALT, GroundMap
    from cosim.sim.plots import camera_views_figure

    cfg = CameraConfig(enabled=True, width=64, height=32, noise_sigma=0.0)
    mounts = (CameraMount("front", 0.0), CameraMount("rear", np.pi))
    ground = GroundMap(np.full((2, 2), ASPHALT, np.uint8), (-500.0, -500.0), 500.0)
    boxes = np.array([[0.0, 0.0, 0.75, 4.6, 1.8, 1.5, 0.0],      # the agent
                      [15.0, 0.0, 0.75, 4.6, 1.8, 1.5, 0.0],     # ahead
                      [30.0, 0.0, 0.6, 4.6, 1.8, 1.2, 0.0]])     # hidden behind it
    colours = camera.body_colours(("a", "b", "c"))
    poses = np.stack([camera.camera_pose(boxes[0], m) for m in mounts])
    renders = [camera.render(boxes, colours, 3, p, cfg, ground, np.random.default_rng(0), exclude=0)
               for p in poses]
    views = SimpleNamespace(vehicle=0, vehicle_id="ego", names=("front", "rear"),
                            images=np.stack([r.image for r in renders]),
                            labels=np.stack([r.labels for r in renders]), poses=poses,
                            intrinsics=camera.intrinsics(cfg))
    fig = camera_views_figure(views, boxes)
    front, rear = fig.axes[:2]
    assert front.get_title() == "front: 1 vehicles seen" and rear.get_title() == "rear: 0 vehicles seen"
    assert len(front.lines) == 12 and len(rear.lines) == 0      # one wireframe, 12 edges
    uv, _ = camera.project(np.array([[12.7, 0.9, 1.5]]), poses[0], views.intrinsics)  # a near corner
    drawn = np.concatenate([np.column_stack(line.get_data()) for line in front.lines])
    assert np.abs(drawn - uv[0]).sum(1).min() < 1e-6
