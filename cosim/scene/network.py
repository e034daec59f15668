"""Scene files from a scenario: road network, routes, buildings, a .sumocfg.

The network is written as plain nodes/edges XML and compiled by SUMO's
``netconvert`` from the eclipse-sumo package; routes are SUMO flows between the
entry and exit edges of the network (SUMO routes them at insertion), with a
vehicle-type distribution from the traffic mix. Buildings are oriented boxes
derived from the road geometry, written as a polygon file so ``sumo-gui`` shows
them. Everything is cached by content hash outside the repository tree
(``$COSIM_CACHE`` or ``~/.cache/cosim``); nothing generated is committed.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from cosim.core.config import NetworkConfig, Scenario, TrafficConfig, to_dict
from cosim.core.errors import SumoError

log = logging.getLogger(__name__)

LANE_WIDTH_M = 3.2  # netconvert's default lane width, set explicitly so buildings fit

# SUMO vehicle types of the mix: (vClass, length, width, height, max speed m/s, gui shape).
VEHICLE_TYPES: dict[str, tuple[str, float, float, float, float, str]] = {
    "car": ("passenger", 4.6, 1.8, 1.5, 50.0, "passenger"),
    "van": ("delivery", 5.4, 2.0, 2.3, 40.0, "delivery"),
    "truck": ("truck", 9.5, 2.5, 3.4, 30.0, "truck"),
    "bus": ("bus", 12.0, 2.55, 3.1, 28.0, "bus"),
}


@dataclass(frozen=True)
class SceneFiles:
    """Paths of one generated scene, and its static buildings as (B, 7) boxes."""

    directory: Path
    sumocfg: Path
    net: Path
    routes: Path
    polygons: Path
    buildings: np.ndarray
    centre_xy: tuple[float, float]


def cache_root() -> Path:
    return Path(os.environ.get("COSIM_CACHE", Path.home() / ".cache" / "cosim"))


def sumo_home() -> Path:
    import sumo  # the eclipse-sumo package only carries paths and binaries

    return Path(sumo.SUMO_HOME)


def scene_key(scenario: Scenario) -> str:
    content = {"network": to_dict(scenario.network), "traffic": to_dict(scenario.traffic),
               "sumo": _sumo_version(), "format": 2}
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:16]


def build_scene(scenario: Scenario) -> SceneFiles:
    """Generate (or reuse from the cache) the SUMO files of a scenario."""
    directory = cache_root() / "scenes" / f"{scenario.name}-{scene_key(scenario)}"
    layout = _layout(scenario.network)
    if not (directory / "scene.sumocfg").exists():
        directory.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".build-", dir=directory.parent))
        try:
            _write_scene(tmp, layout, scenario.network, scenario.traffic)
            try:
                tmp.rename(directory)
            except OSError:  # built meanwhile by a parallel process: keep theirs
                shutil.rmtree(tmp, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        log.info("built scene %s", directory)
    return SceneFiles(directory=directory, sumocfg=directory / "scene.sumocfg",
                      net=directory / "scene.net.xml", routes=directory / "scene.rou.xml",
                      polygons=directory / "scene.poly.xml", buildings=layout.buildings,
                      centre_xy=layout.centre)


# ---------------------------------------------------------------- layouts


@dataclass(frozen=True)
class _Layout:
    nodes: dict[str, tuple[float, float, str]]  # id -> (x, y, SUMO node type)
    edges: list[tuple[str, str, str]]           # (id, from, to)
    entries: list[str]                          # edges vehicles enter by
    exits: dict[str, list[str]]                 # entry edge -> allowed exit edges
    buildings: np.ndarray                       # (B, 7)
    centre: tuple[float, float]


def _layout(net: NetworkConfig) -> _Layout:
    if net.kind == "intersection":
        return _intersection(net)
    if net.kind == "highway":
        return _highway(net)
    return _grid(net)


def _junction_type(net: NetworkConfig) -> str:
    return "traffic_light" if net.traffic_light else "priority"


def _road_half_width(net: NetworkConfig) -> float:
    return net.lanes * LANE_WIDTH_M  # `lanes` each way on both sides of the centre line


def _intersection(net: NetworkConfig) -> _Layout:
    length = net.arm_length_m
    arms = {"N": (0.0, length), "S": (0.0, -length), "E": (length, 0.0), "W": (-length, 0.0)}
    nodes = {"C": (0.0, 0.0, _junction_type(net))}
    nodes.update({name: (x, y, "dead_end") for name, (x, y) in arms.items()})
    edges = []
    for name in arms:
        edges += [(f"{name}_in", name, "C"), (f"{name}_out", "C", name)]
    entries = [f"{a}_in" for a in arms]
    exits = {f"{a}_in": [f"{b}_out" for b in arms if b != a] for a in arms}
    buildings = []
    if net.buildings:
        inner = _road_half_width(net) + net.building_setback_m
        depth = min(net.building_depth_m, length - inner)
        for sx in (-1, 1):
            for sy in (-1, 1):
                c = inner + depth / 2
                buildings.append([sx * c, sy * c, net.building_height_m / 2, depth, depth,
                                  net.building_height_m, 0.0])
    return _Layout(nodes, edges, entries, exits, _boxes(buildings), (0.0, 0.0))


def _highway(net: NetworkConfig) -> _Layout:
    half = net.arm_length_m / 2
    nodes = {"W": (-half, 0.0, "dead_end"), "E": (half, 0.0, "dead_end")}
    edges = [("WE", "W", "E"), ("EW", "E", "W")]
    exits = {"WE": ["WE"], "EW": ["EW"]}
    return _Layout(nodes, edges, ["WE", "EW"], exits, _boxes([]), (0.0, 0.0))


def _grid(net: NetworkConfig) -> _Layout:
    n, block = net.grid_blocks, net.block_length_m
    offset = n * block / 2
    stub = block  # boundary arms where vehicles enter and leave
    kind = _junction_type(net)
    nodes: dict[str, tuple[float, float, str]] = {}
    for i in range(n + 1):
        for j in range(n + 1):
            nodes[f"J{i}_{j}"] = (i * block - offset, j * block - offset, kind)
    edges = []
    for i in range(n + 1):
        for j in range(n + 1):
            for di, dj in ((1, 0), (0, 1)):
                if i + di <= n and j + dj <= n:
                    a, b = f"J{i}_{j}", f"J{i + di}_{j + dj}"
                    edges += [(f"{a}-{b}", a, b), (f"{b}-{a}", b, a)]
    entries, outs = [], []
    for i in range(n + 1):
        for j in range(n + 1):
            for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                if 0 <= i + di <= n and 0 <= j + dj <= n:
                    continue  # an inner direction, not a boundary arm
                x, y, _ = nodes[f"J{i}_{j}"]
                sid = f"S{i}_{j}_{di}{dj}"
                nodes[sid] = (x + di * stub, y + dj * stub, "dead_end")
                edges += [(f"{sid}_in", sid, f"J{i}_{j}"), (f"{sid}_out", f"J{i}_{j}", sid)]
                entries.append(f"{sid}_in")
                outs.append(f"{sid}_out")
    exits = {e: [o for o in outs if o[:-4] != e[:-3]] for e in entries}
    buildings = []
    if net.buildings:
        inset = _road_half_width(net) + net.building_setback_m
        side = block - 2 * inset
        if side > 1.0:
            for i in range(n):
                for j in range(n):
                    buildings.append([(i + 0.5) * block - offset, (j + 0.5) * block - offset,
                                      net.building_height_m / 2, side, side,
                                      net.building_height_m, 0.0])
    return _Layout(nodes, edges, entries, exits, _boxes(buildings), (0.0, 0.0))


def _boxes(rows: list[list[float]]) -> np.ndarray:
    return np.asarray(rows, dtype=np.float64).reshape(-1, 7)


# ---------------------------------------------------------------- writing


def _write_scene(directory: Path, layout: _Layout, net: NetworkConfig,
                 traffic: TrafficConfig) -> None:
    nodes = directory / "scene.nod.xml"
    edges = directory / "scene.edg.xml"
    nodes.write_text("<nodes>\n" + "".join(
        f'  <node id="{nid}" x="{x:.2f}" y="{y:.2f}" type="{kind}"/>\n'
        for nid, (x, y, kind) in layout.nodes.items()) + "</nodes>\n")
    edges.write_text("<edges>\n" + "".join(
        f'  <edge id="{eid}" from="{a}" to="{b}" numLanes="{net.lanes}" '
        f'speed="{net.speed_limit_mps:.3f}"/>\n' for eid, a, b in layout.edges) + "</edges>\n")
    _run_tool([str(sumo_home() / "bin" / "netconvert"), "--node-files", str(nodes),
               "--edge-files", str(edges), "--output-file", str(directory / "scene.net.xml"),
               "--default.lanewidth", str(LANE_WIDTH_M), "--no-turnarounds", "true",
               "--tls.default-type", "static", "--no-warnings", "true",
               "--offset.disable-normalization", "true"])
    (directory / "scene.rou.xml").write_text(_routes(layout, traffic))
    (directory / "scene.poly.xml").write_text(_polygons(layout.buildings))
    (directory / "scene.sumocfg").write_text(
        "<configuration>\n  <input>\n"
        '    <net-file value="scene.net.xml"/>\n'
        '    <route-files value="scene.rou.xml"/>\n'
        '    <additional-files value="scene.poly.xml"/>\n'
        "  </input>\n  <time>\n"
        '    <begin value="0"/>\n    <step-length value="0.1"/>\n'
        "  </time>\n</configuration>\n")


def _routes(layout: _Layout, traffic: TrafficConfig) -> str:
    total = sum(traffic.mix.values())
    lines = ["<routes>", '  <vTypeDistribution id="mix">']
    for name, share in traffic.mix.items():
        vclass, length, width, height, vmax, shape = VEHICLE_TYPES[name]
        lines.append(
            f'    <vType id="{name}" vClass="{vclass}" length="{length}" width="{width}" '
            f'height="{height}" maxSpeed="{vmax}" guiShape="{shape}" speedFactor="1.0" '
            f'speedDev="0.1" probability="{share / total:.6f}"/>')
    lines.append("  </vTypeDistribution>")
    horizon = traffic.warmup_s + traffic.max_duration_s + 600.0
    for entry in layout.entries:
        destinations = layout.exits[entry]
        prob = traffic.vehicles_per_hour / 3600.0 / len(destinations)
        for exit_edge in destinations:
            lines.append(
                f'  <flow id={quoteattr(f"{entry}.{exit_edge}")} type="mix" begin="0" '
                f'end="{horizon:.0f}" probability="{prob:.6f}" from="{entry}" to="{exit_edge}" '
                'departLane="best" departSpeed="max"/>')
    lines.append("</routes>")
    return "\n".join(lines) + "\n"


def _polygons(buildings: np.ndarray) -> str:
    lines = ["<additional>"]
    for i, (x, y, _, length, width, height, yaw) in enumerate(buildings):
        c, s = np.cos(yaw), np.sin(yaw)
        corners = [(x + c * dx - s * dy, y + s * dx + c * dy)
                   for dx, dy in ((length / 2, width / 2), (-length / 2, width / 2),
                                  (-length / 2, -width / 2), (length / 2, -width / 2))]
        shape = " ".join(f"{px:.2f},{py:.2f}" for px, py in corners + corners[:1])
        lines.append(f'  <poly id="building{i}" type="building" color="0.6,0.4,0.3" '
                     f'fill="1" layer="1" shape="{shape}"/>  <!-- height {height:g} m -->')
    lines.append("</additional>")
    return "\n".join(lines) + "\n"


def _run_tool(argv: list[str]) -> None:
    try:
        done = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise SumoError(f"{Path(argv[0]).name} failed to run: {exc}") from None
    if done.returncode != 0:
        detail = (done.stderr or done.stdout).strip().splitlines()
        raise SumoError(f"{Path(argv[0]).name} failed: {detail[-1] if detail else done.returncode}")


def _sumo_version() -> str:
    try:
        from importlib.metadata import version

        return version("eclipse-sumo")
    except Exception:  # noqa: BLE001 - the version only salts the cache key
        return "unknown"
