"""The road surface the cameras see: asphalt, lane markings and kerbside, from the SUMO network.

The network's lanes (centre-line polylines with a width, in SUMO's coordinates, which are
the world frame) are painted into a raster of ``cell_m`` cells once per scene:

- every lane and every junction polygon is asphalt, the rest off-road (pavement and verge);
- a lane's right edge is a solid line where it is the road's edge (lane index 0), and its
  left edge a dashed line between two lanes of one edge (3 m painted, 6 m gap, as on
  European urban roads) or a solid line where the opposing traffic begins (the last lane);
- lanes inside junctions (SUMO's internal lanes) are asphalt without markings.

Lines are 0.15 m wide (the usual width of a longitudinal marking).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.path import Path as Polygon

OFF_ROAD = 0
ASPHALT = 1
MARKING = 2

LINE_WIDTH_M = 0.15
DASH_M = 3.0        # painted length of a dashed lane line
DASH_PERIOD_M = 9.0  # painted plus gap


@dataclass(frozen=True)
class GroundMap:
    """``materials`` (rows, cols) uint8 of OFF_ROAD / ASPHALT / MARKING; cell (i, j) covers
    x in origin_x + [j, j + 1) * cell_m and y in origin_y + [i, i + 1) * cell_m (world frame)."""

    materials: np.ndarray
    origin_xy: tuple[float, float]
    cell_m: float

    def material_at(self, xy: np.ndarray) -> np.ndarray:
        """(N,) materials under (N, 2) world points; off the map is OFF_ROAD."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        j = np.floor((xy[:, 0] - self.origin_xy[0]) / self.cell_m).astype(np.int64)
        i = np.floor((xy[:, 1] - self.origin_xy[1]) / self.cell_m).astype(np.int64)
        rows, cols = self.materials.shape
        inside = (i >= 0) & (i < rows) & (j >= 0) & (j < cols)
        out = np.full(len(xy), OFF_ROAD, dtype=np.uint8)
        out[inside] = self.materials[i[inside], j[inside]]
        return out


@dataclass(frozen=True)
class Lane:
    """One lane: (K, 2) centre line in the direction of travel, width, index from the
    right, the lane count of its edge, and whether it lies inside a junction."""

    shape: np.ndarray
    width_m: float
    index: int
    lanes: int
    internal: bool


def read_network(net_path: Path) -> tuple[list[Lane], list[np.ndarray]]:
    """The lanes and the junction polygons ((K, 2) each) of a SUMO .net.xml."""
    root = ET.parse(net_path).getroot()
    lanes: list[Lane] = []
    for edge in root.iter("edge"):
        internal = edge.get("function") == "internal"
        members = edge.findall("lane")
        for lane in members:
            lanes.append(Lane(shape=_points(lane.get("shape", "")), width_m=float(lane.get("width", 3.2)),
                              index=int(lane.get("index", 0)), lanes=len(members), internal=internal))
    junctions = [_points(j.get("shape", "")) for j in root.iter("junction")
                 if j.get("type") != "internal" and j.get("shape")]
    return lanes, [p for p in junctions if len(p) >= 3]


def ground_map(net_path: Path, *, cell_m: float = 0.1, margin_m: float = 20.0) -> GroundMap:
    """Paint the network of ``net_path`` into a raster covering its lanes plus ``margin_m``."""
    lanes, junctions = read_network(Path(net_path))
    if not lanes:
        raise ValueError(f"{net_path}: no lanes in the network")
    every = np.concatenate([lane.shape for lane in lanes])
    lo = np.floor((every.min(0) - margin_m) / cell_m) * cell_m
    hi = every.max(0) + margin_m
    cols, rows = (np.ceil((hi - lo) / cell_m)).astype(int)
    materials = np.full((rows, cols), OFF_ROAD, dtype=np.uint8)
    canvas = _Canvas(materials, (float(lo[0]), float(lo[1])), cell_m)
    for polygon in junctions:
        canvas.fill_polygon(polygon, ASPHALT)
    for lane in lanes:
        canvas.paint_band(lane.shape, 0.0, lane.width_m / 2.0, ASPHALT)
    for lane in lanes:
        if lane.internal:
            continue
        half = lane.width_m / 2.0
        if lane.index == 0:
            canvas.paint_band(lane.shape, -half, LINE_WIDTH_M / 2.0, MARKING)     # road edge
        dashed = lane.index < lane.lanes - 1
        canvas.paint_band(lane.shape, half, LINE_WIDTH_M / 2.0, MARKING, dashed=dashed)
    return GroundMap(materials=materials, origin_xy=canvas.origin_xy, cell_m=cell_m)


class _Canvas:
    """Paints world-frame shapes into a material raster."""

    def __init__(self, materials: np.ndarray, origin_xy: tuple[float, float], cell_m: float):
        self.materials, self.origin_xy, self.cell_m = materials, origin_xy, cell_m

    def _cells(self, lo: np.ndarray, hi: np.ndarray):
        """Cell index ranges and centres of the cells overlapping the box [lo, hi]."""
        (ox, oy), c = self.origin_xy, self.cell_m
        rows, cols = self.materials.shape
        j0, j1 = max(int((lo[0] - ox) / c), 0), min(int(math.ceil((hi[0] - ox) / c)), cols)
        i0, i1 = max(int((lo[1] - oy) / c), 0), min(int(math.ceil((hi[1] - oy) / c)), rows)
        if j0 >= j1 or i0 >= i1:
            return None
        xs = ox + (np.arange(j0, j1) + 0.5) * c
        ys = oy + (np.arange(i0, i1) + 0.5) * c
        return (slice(i0, i1), slice(j0, j1)), np.meshgrid(xs, ys)   # (rows, cols) each

    def fill_polygon(self, polygon: np.ndarray, material: int) -> None:
        found = self._cells(polygon.min(0), polygon.max(0))
        if found is None:
            return
        window, (gx, gy) = found
        inside = Polygon(polygon).contains_points(np.stack([gx.ravel(), gy.ravel()], 1)).reshape(gx.shape)
        self.materials[window][inside] = material

    def paint_band(self, line: np.ndarray, offset_m: float, half_width_m: float, material: int, *,
                   dashed: bool = False) -> None:
        """Cells within ``half_width_m`` of ``line`` shifted ``offset_m`` to its left
        (negative: right); ``dashed`` paints DASH_M of every DASH_PERIOD_M along it."""
        along = 0.0
        for p, q in zip(line[:-1], line[1:]):
            seg = q - p
            length = float(np.hypot(*seg))
            if length < 1e-9:
                continue
            u = seg / length
            left = np.array([-u[1], u[0]])
            a, b = p + offset_m * left, q + offset_m * left
            reach = half_width_m + 1e-9
            found = self._cells(np.minimum(a, b) - reach, np.maximum(a, b) + reach)
            if found is not None:
                window, (gx, gy) = found
                s = (gx - a[0]) * u[0] + (gy - a[1]) * u[1]          # along the segment
                d = (gx - a[0]) * left[0] + (gy - a[1]) * left[1]    # across it
                hit = (s >= 0.0) & (s <= length) & (np.abs(d) <= half_width_m)
                if dashed:
                    hit &= np.mod(along + s, DASH_PERIOD_M) < DASH_M
                self.materials[window][hit] = material
            along += length


def _points(text: str) -> np.ndarray:
    """SUMO's "x,y x,y ..." -> (K, 2) float64."""
    pts = [tuple(map(float, pair.split(",")[:2])) for pair in text.split()]
    return np.asarray(pts, dtype=np.float64).reshape(-1, 2)
