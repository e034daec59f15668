"""Figures of a run and of a sweep (matplotlib, written as PNG).

Each ``*_figure`` function draws and returns its Figure (open in pyplot until closed);
the function of the same name without the suffix draws, writes the PNG and closes it.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.ticker import NullFormatter  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from cocmt.boxes import corners_bev, transform_boxes  # noqa: E402
from cosim.core.config import map_method  # noqa: E402
from cosim.core.files import replacing  # noqa: E402

STYLE = {"no_fusion": ("tab:gray", "s", "no fusion"), "late": ("tab:blue", "^", "late fusion"),
         "late_merged": ("tab:cyan", "v", "late fusion (merged)"),
         "late_compensated": ("tab:purple", "<", "late fusion (compensated)"),
         "cpm": ("tab:olive", ">", "late fusion (ETSI CPM)"),
         "cocmt": ("tab:red", "o", "CoCMT (per-fragment)"),
         "cocmt_compensated": ("tab:brown", "P", "CoCMT (compensated)"),
         "cocmt_whole": ("tab:orange", "D", "CoCMT (whole message)")}


# The feature-map baselines: a colour per kind, a marker per variant.
MAP_STYLE = {"attfuse": ("tab:green", "AttFuse"), "where2comm": ("tab:pink", "Where2comm")}
MAP_MARKERS = {None: "*", 4: "h", 16: "p", 64: "X"}


def _style(name: str) -> tuple[str, str, str]:
    if name in STYLE:
        return STYLE[name]
    parsed = map_method(name)
    if parsed is None:
        return "black", "x", name
    kind, ratio, precision = parsed
    colour, label = MAP_STYLE[kind]
    extras = [f"x{ratio}"] if ratio else []
    extras += [precision] if precision != "fp32" else []
    return (colour, MAP_MARKERS.get(ratio, "d"),
            f"{label} ({', '.join(extras)})" if extras else label)


def budget_free(name: str) -> bool:
    """A method whose message ignores the budget (AttFuse sends its whole map): drawn on a
    bandwidth axis once, at the bits it sent, not along the budgets."""
    parsed = map_method(name)
    return parsed is not None and parsed[0] == "attfuse"


def _on_bandwidth(method: str, rows: pd.DataFrame, x: str) -> pd.DataFrame:
    """``rows`` of one method as a bandwidth axis shows them: a budget-free method's top
    budget alone, placed at the Mb it sent (``x`` = budget_bits)."""
    if x != "budget_bits" or not budget_free(method) or "mb_sent_per_message" not in rows:
        return rows
    top = rows[rows.budget_bits == rows.budget_bits.max()]
    return top.assign(budget_bits=top.mb_sent_per_message * 1e6)


def _save(fig, path: Path) -> None:
    with replacing(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)


def plot_run(result, scenario) -> None:
    for name, fig in run_figures(result, scenario).items():
        _save(fig, result.directory / name)


def run_figures(result, scenario) -> dict[str, Figure]:
    """The run's figures by file name: AP against the budget ladder and against the bits
    delivered, bits per frame, delivery against distance, the BEV frame."""
    points = ladder_points(result.summary)
    top = result.summary["budget_bits"]
    links = _at_budget(result.links, top)
    figures = {
        "ap_vs_bandwidth.png": ap_vs_bandwidth_figure(
            points, title=f"{scenario.name}: AP vs bandwidth (budgets up to {top / 1e6:g} Mb)"),
        "ap_vs_delivered.png": ap_vs_delivered_figure(
            points, title=f"{scenario.name}: AP vs bits delivered"),
        "ap_vs_cbr.png": ap_vs_cbr_figure(
            points, title=f"{scenario.name}: AP vs channel busy ratio"),
        "bits_per_frame.png": bits_per_frame_figure(links, top)}
    if len(links) and (links.fragments > 0).any():
        figures["pdr_vs_distance.png"] = pdr_vs_distance_figure(
            links, title=f"{scenario.name}: fragment delivery vs distance ({top / 1e6:g} Mb)")
    if result.bev:
        figures["bev.png"] = bird_eye_figure(result.bev, scenario.agents.comm_range_m,
                                             scenario.evaluation.range_m)
    return figures


def ladder_points(summary: dict) -> pd.DataFrame:
    """One row per (budget, method) of a run's summary, from its ladder."""
    ladder = summary.get("ladder") or [{"budget_bits": summary["budget_bits"],
                                        "methods": summary["methods"]}]
    return pd.DataFrame([{"method": m, "budget_bits": p["budget_bits"], **v}
                         for p in ladder for m, v in p["methods"].items()])


def _at_budget(links: pd.DataFrame, budget: float) -> pd.DataFrame:
    if not len(links) or "budget_bits" not in links:
        return links
    return links[links.budget_bits == budget]


def ap_vs_bandwidth(points: pd.DataFrame, path: Path, *, title: str) -> None:
    _save(ap_vs_bandwidth_figure(points, title=title), path)


def ap_vs_bandwidth_figure(points: pd.DataFrame, *, title: str) -> Figure:
    """AP@0.5 and AP@0.7 of each method against the budget per CAV message (a method that
    ignores the budget at the Mb it sent)."""
    return _ap_against(points, "budget_bits", "budget per CAV message [Mb] (log)", title)


def ap_vs_delivered_figure(points: pd.DataFrame, *, title: str) -> Figure:
    """AP against the bits that arrived in time per CAV message (no fusion drawn at 1e-4)."""
    return _ap_against(points, "mb_delivered_per_message",
                       "bits delivered per CAV message [Mb] (log; no fusion at 1e-4)", title)


def ap_vs_cbr_figure(points: pd.DataFrame, *, title: str) -> Figure:
    """AP against the mean channel busy ratio each method's messages made, per budget:
    what each point of the curve costs the air."""
    return _ap_against(points, "cbr", "channel busy ratio (mean per frame)", title, log=False)


def _ap_against(points: pd.DataFrame, x_key: str, x_label: str, title: str, *,
                log: bool = True) -> Figure:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    scale = 1e6 if x_key == "budget_bits" else 1.0
    for ax, key in zip(axes, ("ap50", "ap70")):
        for method, rows in points.groupby("method", sort=False):
            colour, marker, label = _style(method)
            rows = _on_bandwidth(method, rows, x_key).sort_values([x_key, "budget_bits"])
            x = rows[x_key].to_numpy() / scale
            x = np.maximum(x, 1e-4) if log else x
            ax.plot(x, rows[key], marker=marker, color=colour, label=label, lw=1.5, ms=6)
        if log:
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(NullFormatter())    # the labels would overlap
            if x_key == "budget_bits":                        # label the rungs themselves
                rungs = np.unique(points[~points.method.map(budget_free)][x_key].to_numpy() / scale)
                ax.set_xticks(rungs, [f"{r:.3g}" for r in rungs])
        else:
            ax.set_xlim(0, 1)
        ax.set_xlabel(x_label)
        ax.set_ylabel(f"AP@{int(key[2:]) / 100:.1f}")
        ax.set_ylim(0, 1)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(loc="lower right", fontsize=8)
    fig.suptitle(title)
    return fig


def pdr_vs_distance_figure(links: pd.DataFrame, *, title: str, bin_m: float = 10.0) -> Figure:
    """Share of offered fragments the channel did not drop (packet delivery ratio, the
    TR 37.885 view) and the share that also arrived in time, by link distance and
    condition; every method's fragments pooled, as they meet one channel."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    sent = links[links.fragments > 0]
    bins = np.floor(sent.distance_m / bin_m) * bin_m + bin_m / 2
    colours = {"LOS": "tab:green", "NLOSv": "tab:orange", "NLOS": "tab:red"}
    for condition, rows in sent.groupby("condition"):
        by = rows.groupby(bins[rows.index])[["fragments", "lost", "late"]].sum()
        colour = colours.get(condition, "black")
        ax.plot(by.index, 1 - by.lost / by.fragments, marker="o", color=colour,
                label=f"{condition}: not dropped ({int(by.fragments.sum())} fragments)")
        ax.plot(by.index, 1 - (by.lost + by.late) / by.fragments, ls=":", color=colour,
                label=f"{condition}: in time")
    ax.set_xlabel("sender-ego distance [m]")
    ax.set_ylabel("share of offered fragments")
    ax.set_ylim(0, 1.02)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title)
    return fig


def bits_per_frame(links: pd.DataFrame, budget_bits: float, path: Path) -> None:
    _save(bits_per_frame_figure(links, budget_bits), path)


def bits_per_frame_figure(links: pd.DataFrame, budget_bits: float) -> Figure:
    """Mean bits per CAV message per frame, each method against the budget."""
    fig, ax = plt.subplots(figsize=(9, 4))
    if len(links):
        for method, rows in links[links.fragments > 0].groupby("method", sort=False):
            colour, _, label = _style(method)
            per_frame = rows.groupby("frame")[["bits_sent", "bits_delivered"]].mean() / 1e6
            ax.plot(per_frame.index, per_frame.bits_sent, color=colour, label=f"{label}: sent")
            ax.plot(per_frame.index, per_frame.bits_delivered, color=colour, ls=":",
                    label=f"{label}: delivered")
    ax.axhline(budget_bits / 1e6, color="black", ls="--", lw=1, label="budget")
    ax.set_xlabel("frame (10 Hz)")
    ax.set_ylabel("bits per CAV message [Mb]")
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("message size per frame against the budget")
    return fig


def bird_eye(bev: dict, comm_range_m: float, eval_range_m: float, path: Path,
             method: str = "cocmt") -> None:
    _save(bird_eye_figure(bev, comm_range_m, eval_range_m, method), path)


def bird_eye_figure(bev: dict, comm_range_m: float, eval_range_m: float,
                    method: str = "cocmt") -> Figure:
    """One frame from above, ego frame: ground truth green, CoCMT red, CAVs, the comm-range
    circle and the buildings."""
    fig, ax = plt.subplots(figsize=(7.5, 7.5))
    ego_inv = np.linalg.inv(bev["agents"][0])
    buildings = bev.get("buildings", np.zeros((0, 7)))
    for corners in corners_bev(transform_boxes(buildings, ego_inv)) if len(buildings) else []:
        ax.fill(*corners.T, color="0.85", ec="0.6", lw=0.8)
    for corners in corners_bev(bev["gt_boxes"]):
        ax.fill(*corners.T, fill=False, ec="tab:green", lw=1.6)
    boxes, _ = bev["detections"].get(method, next(iter(bev["detections"].values())))
    for corners in corners_bev(boxes):
        ax.fill(*corners.T, fill=False, ec="tab:red", lw=1.0)
    for i, pose in enumerate(bev["agents"]):
        x, y = (ego_inv @ pose)[:2, 3]
        ax.plot(x, y, marker="*" if i == 0 else "P", ms=14, color="black" if i == 0 else "tab:purple")
    ax.add_patch(plt.Circle((0, 0), comm_range_m, fill=False, ls="--", color="tab:purple"))
    ax.add_patch(plt.Rectangle((-eval_range_m, -eval_range_m), 2 * eval_range_m, 2 * eval_range_m,
                               fill=False, ls=":", color="gray"))
    handles = [plt.Line2D([], [], color="tab:green", label="ground truth"),
               plt.Line2D([], [], color="tab:red", label=f"{_style(method)[2]}"),
               plt.Line2D([], [], marker="*", ls="", color="black", ms=12, label="ego"),
               plt.Line2D([], [], marker="P", ls="", color="tab:purple", ms=10, label="CAV"),
               plt.Line2D([], [], ls="--", color="tab:purple", label=f"{comm_range_m:g} m comm range"),
               plt.Line2D([], [], ls=":", color="gray", label="evaluation range"),
               plt.Rectangle((0, 0), 1, 1, color="0.85", label="building")]
    ax.legend(handles=handles, loc="upper right", fontsize=8)
    lim = max(comm_range_m, eval_range_m) * 1.05
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("x, ego frame [m]")
    ax.set_ylabel("y, ego frame [m]")
    ax.set_title(f"frame {bev['frame']}: {bev['gt_only_cav']} objects only a CAV sees")
    return fig


def _families(ax, points: pd.DataFrame, *, x: str, shade: str, key: str, x_scale: float,
              alpha: tuple[float, float], label) -> None:
    """One curve per (method, value of ``shade``), ``key`` against ``x``; shade by value."""
    values = sorted(points[shade].unique())
    lo, hi = alpha
    for method, rows in points.groupby("method", sort=False):
        colour, marker, name = _style(method)
        for j, value in enumerate(values):
            r = _on_bandwidth(method, rows[rows[shade] == value], x).sort_values(x)
            ax.plot(r[x] / x_scale, r[key], color=colour, marker=marker,
                    alpha=lo + (hi - lo) * j / max(1, len(values) - 1), label=label(name, value))


def sweep_curves(points: pd.DataFrame, out: Path) -> list[Path]:
    paths = []
    for name, fig in sweep_figures(points).items():
        _save(fig, out / name)
        paths.append(out / name)
    return paths


EXTRA_AXES = {"age_ms": "age of the CAVs' captures [ms]",
              "pose_xy_m": "pose error sigma [m on x, y; the yaw's in deg alike]"}


def sweep_figures(points: pd.DataFrame) -> dict[str, Figure]:
    """By file name: AP-vs-bandwidth (one curve per method and loss) and AP-vs-loss (per
    method and budget) at the first pose error and age; where the sweep has several,
    AP@0.7 against the age and against the pose error (per method and budget, at the
    first loss rate and the first of the other axis)."""
    figures = {}
    extra = [a for a in EXTRA_AXES if a in points and points[a].nunique() > 1]
    for axis in extra:
        rows = points[points.loss == points.loss.min()]
        for other in extra:
            if other != axis:
                rows = rows[rows[other] == rows[other].min()]
        fig, ax = plt.subplots(figsize=(8, 5))
        _families(ax, rows, x=axis, shade="budget_bits", key="ap70", x_scale=1.0,
                  alpha=(0.4, 1.0), label=lambda name, budget: f"{name}, {budget / 1e6:g} Mb")
        ax.set_xlabel(EXTRA_AXES[axis])
        ax.set_ylabel("AP@0.7")
        ax.set_ylim(0, 1)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
        ax.set_title(f"AP@0.7 vs {'message age' if axis == 'age_ms' else 'pose error'}"
                     " (budgets shaded)")
        figures[f"sweep_ap_vs_{'age' if axis == 'age_ms' else 'pose_noise'}.png"] = fig
    for axis in extra:
        points = points[points[axis] == points[axis].min()]
    for key in ("ap50", "ap70"):
        fig, ax = plt.subplots(figsize=(8, 5))
        _families(ax, points, x="budget_bits", shade="loss", key=key, x_scale=1e6,
                  alpha=(1.0, 0.4), label=lambda name, loss: f"{name}, loss {loss:g}")
        ax.set_xscale("log")
        ax.set_xlabel("bandwidth budget per CAV message [Mb] (log)")
        ax.set_ylabel(f"AP@{int(key[2:]) / 100:.1f}")
        ax.set_ylim(0, 1)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
        ax.set_title(f"AP@{int(key[2:]) / 100:.1f} vs bandwidth (fragment loss rates shaded)")
        figures[f"sweep_ap_vs_bandwidth_{key}.png"] = fig
    fig, ax = plt.subplots(figsize=(8, 5))
    _families(ax, points, x="loss", shade="budget_bits", key="ap50", x_scale=1.0,
              alpha=(0.4, 1.0), label=lambda name, budget: f"{name}, {budget / 1e6:g} Mb")
    ax.set_xlabel("fragment loss probability (Bernoulli)")
    ax.set_ylabel("AP@0.5")
    ax.set_ylim(0, 1)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    ax.set_title("AP@0.5 vs fragment loss (budgets shaded)")
    figures["sweep_ap_vs_loss.png"] = fig
    return figures


# The 12 edges of a box by corner index (bit 0: +x, bit 1: +y, bit 2: +z).
_BOX_EDGES = [(a, a | bit) for a in range(8) for bit in (1, 2, 4) if not a & bit]


def camera_views(cameras, vehicle_boxes: np.ndarray, path: Path) -> None:
    _save(camera_views_figure(cameras, vehicle_boxes), path)


def camera_views_figure(cameras, vehicle_boxes: np.ndarray) -> Figure:
    """One agent's camera images (``cosim.scene.sensing.AgentCameras``) in a grid, with the
    box of every vehicle a camera sees (some pixel labelled with it) projected as a green
    wireframe; ``vehicle_boxes`` (V, 7) are the world frame's, indexed as the labels."""
    from cosim.scene.camera import NEAR_M, project

    count = len(cameras.images)
    cols = 2 if count > 1 else 1
    rows = (count + cols - 1) // cols
    height, width = cameras.images.shape[1:3]
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.2 * rows * height / width + 0.4),
                             squeeze=False)
    corners = _box_corners(np.asarray(vehicle_boxes, dtype=np.float64).reshape(-1, 7))   # (V, 8, 3)
    for c, ax in enumerate(axes.ravel()):
        ax.axis("off")
        if c >= count:
            continue
        ax.imshow(cameras.images[c], interpolation="nearest")
        uv, depth = project(corners.reshape(-1, 3), cameras.poses[c], cameras.intrinsics)
        uv, depth = uv.reshape(-1, 8, 2), depth.reshape(-1, 8)
        seen = np.unique(cameras.labels[c])
        seen = seen[(seen >= 0) & (seen < len(corners)) & (seen != cameras.vehicle)]
        for g in seen:
            for a, b in _BOX_EDGES:
                if depth[g, a] > NEAR_M and depth[g, b] > NEAR_M:
                    ax.plot(uv[g, [a, b], 0], uv[g, [a, b], 1], color="lime", lw=0.7)
        ax.set_xlim(0, width)
        ax.set_ylim(height, 0)
        ax.set_title(f"{cameras.names[c]}: {len(seen)} vehicles seen", fontsize=8)
    fig.suptitle(f"{cameras.vehicle_id}: cameras with ground truth (green)", fontsize=9)
    return fig


def _box_corners(boxes: np.ndarray) -> np.ndarray:
    """(G, 7) boxes -> (G, 8, 3) corners, corner k at (+-l/2, +-w/2, +-h/2) by its bits."""
    signs = np.array([[1 if k & 1 else -1, 1 if k & 2 else -1, 1 if k & 4 else -1] for k in range(8)])
    local = signs[None] * boxes[:, None, 3:6] / 2.0                        # (G, 8, 3)
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    out = np.empty_like(local)
    out[..., 0] = boxes[:, None, 0] + c * local[..., 0] - s * local[..., 1]
    out[..., 1] = boxes[:, None, 1] + s * local[..., 0] + c * local[..., 1]
    out[..., 2] = boxes[:, None, 2] + local[..., 2]
    return out
