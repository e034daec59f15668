"""A spinning roof LiDAR, ray-cast against oriented boxes and a ground plane.

The sensor fires ``beams`` rays at elevations evenly spaced from ``fov_down`` to
``fov_up``, at every one of ``azimuth_steps`` azimuths over a full turn. Ray ``r``
is fired at azimuth index ``j = r // beams`` (azimuth ``-pi + j * 2pi/steps``,
so the turn starts straight behind the sensor) and beam ``i = r % beams``: the
order a spinning head fires in, one column of beams per azimuth.

Every ray is tested against every box that can hold it (exact slab test in the
box's own frame) and against the plane ``z = ground_z``; the nearest hit wins, so
occlusion is exact. Speed comes from culling, not approximation: each box is
turned into the window of azimuth and beam indices its silhouette can cover as
seen from the sensor (boxes out of range are dropped, boxes that straddle the
+-pi seam wrap around, boxes over or around the sensor cover the whole turn) and
only the rays inside the window are tested, in a compiled kernel. That is sector
culling at the finest grain (one azimuth column per sector, narrowed to the beams
the box can reach), done box by box into a per-ray depth buffer, so a ray meets
only the boxes whose window holds it. A sensor inside a box sees the inside of its
walls. The kernels compile once (a few seconds) and are cached on disk by numba.

Intensity model (documented so the detector's input is not a mystery)::

    intensity = reflectivity * cos(incidence) * exp(-2 * EXTINCTION_PER_M * range)

Lambertian return off the surface hit, attenuated by clear air on the way out
and back. Reflectivity is per material: asphalt ground, painted vehicle bodies and
building facades differ a little (constants below; the caller says which box is
which through ``reflectivity``). Range noise, dropout and nothing else are random,
and they come from the generator passed in.
"""

from __future__ import annotations

import math

from dataclasses import dataclass

import numpy as np

from numba import njit

from cosim.core.config import LidarConfig
from cosim.scene.world import BOX_DIM, pose_matrix

GROUND_REFLECTIVITY = 0.2     # asphalt
VEHICLE_REFLECTIVITY = 0.5    # painted metal and glass
BUILDING_REFLECTIVITY = 0.35  # concrete and brick facades
EXTINCTION_PER_M = 0.002      # clear air; 120 m out and back keeps ~62 % of the return

MISS = -2    # label of a ray that hit nothing within range (never in a Scan)
GROUND = -1  # label of a ground return

# A direction component this small is treated as parallel to the slab; keeping it
# finite (instead of dividing by zero) makes the slab test branch-free and lets the
# numba kernel and the numpy reference agree on grazing rays.
_PARALLEL = 1e-12
# Safe fast-math flags only: no "nnan"/"ninf" (the slab test relies on huge values)
# and no "reassoc" (the kernel must agree with the reference to 1e-4 m).
_FASTMATH = {"contract", "arcp", "nsz"}


@dataclass(frozen=True)
class Scan:
    """One LiDAR sweep in the sensor frame.

    ``points`` is (P, 4) float32: x, y, z in metres and intensity in [0, 1].
    ``labels`` is (P,) int32: the index into the scanned boxes of the box each point
    lies on, or ``GROUND`` (-1). ``ray_ids`` is (P,) int32: the firing-order index of
    the ray that produced each point (beam ``ray_id % beams``, azimuth index
    ``ray_id // beams``), for range images and per-beam checks.
    """

    points: np.ndarray
    labels: np.ndarray
    ray_ids: np.ndarray

    def __post_init__(self) -> None:
        p = len(self.points)
        assert self.points.shape == (p, 4) and self.points.dtype == np.float32
        assert self.labels.shape == (p,) and self.labels.dtype == np.int32
        assert self.ray_ids.shape == (p,) and self.ray_ids.dtype == np.int32

    def points_per_box(self, n_boxes: int) -> np.ndarray:
        """(n_boxes,) int: how many points landed on each box (ground truth visibility)."""
        return np.bincount(self.labels[self.labels >= 0], minlength=n_boxes)[:n_boxes]


@dataclass(frozen=True)
class RayHits:
    """Per-ray result of the noise-free cast, in firing order (R = beams x steps).

    ``ranges`` (R,) float64 metres along the ray (inf where ``labels == MISS``),
    ``labels`` (R,) int32, ``cos_incidence`` (R,) float64 in [0, 1].
    """

    ranges: np.ndarray
    labels: np.ndarray
    cos_incidence: np.ndarray


def sensor_pose(box: np.ndarray, mount_height_m: float) -> np.ndarray:
    """Sensor -> world 4x4 of a LiDAR on the roof centre of a vehicle ``box`` (7,).

    The sensor sits ``mount_height_m`` above the roof and looks along the vehicle's
    heading, so x forward, y left, z up in the sensor frame.
    """
    x, y, z, _, _, h, yaw = np.asarray(box, dtype=np.float64)
    return pose_matrix(x, y, z + h / 2.0 + mount_height_m, yaw)


def beam_elevations(cfg: LidarConfig) -> np.ndarray:
    """(beams,) elevation angles in radians, lowest first."""
    return np.linspace(cfg.fov_down_rad, cfg.fov_up_rad, cfg.beams)


def ray_directions(cfg: LidarConfig) -> np.ndarray:
    """(R, 3) unit ray directions in the sensor frame, in firing order."""
    elev = beam_elevations(cfg)
    steps = cfg.azimuth_steps
    az = -math.pi + np.arange(steps) * (2.0 * math.pi / steps)
    ce, se = np.cos(elev), np.sin(elev)
    dirs = np.empty((steps, cfg.beams, 3))                 # (steps, beams, xyz)
    dirs[:, :, 0] = np.cos(az)[:, None] * ce[None, :]
    dirs[:, :, 1] = np.sin(az)[:, None] * ce[None, :]
    dirs[:, :, 2] = se[None, :]
    return dirs.reshape(-1, 3)                             # (R, 3), azimuth-major


def materials(n_vehicles: int, n_buildings: int) -> np.ndarray:
    """Reflectivity for boxes laid out as vehicles first, then buildings."""
    return np.concatenate([np.full(n_vehicles, VEHICLE_REFLECTIVITY),
                           np.full(n_buildings, BUILDING_REFLECTIVITY)])


def scan(boxes: np.ndarray, sensor_pose: np.ndarray, cfg: LidarConfig,
         rng: np.random.Generator, *, exclude: int | None = None, ground_z: float = 0.0,
         reflectivity: np.ndarray | None = None) -> Scan:
    """Sweep the scene once and return the point cloud in the sensor frame.

    ``boxes`` (M, 7) are in the world frame (vehicles and buildings alike);
    ``sensor_pose`` maps the sensor frame to the world; ``exclude`` is the index of
    the carrying vehicle's own box, which the sensor cannot see. ``reflectivity``
    (M,) gives each box's material (default: all vehicles, see :func:`materials`).
    Range noise is drawn per return, then each return is dropped with probability
    ``cfg.dropout``; returns pushed past ``cfg.range_m`` by the noise are dropped too.
    """
    boxes = _check_boxes(boxes)
    if reflectivity is None:
        reflectivity = np.full(len(boxes), VEHICLE_REFLECTIVITY)
    reflectivity = np.ascontiguousarray(reflectivity, dtype=np.float64)
    if reflectivity.shape != (len(boxes),):
        raise ValueError(f"reflectivity must be ({len(boxes)},), got {reflectivity.shape}")
    hits = cast(boxes, sensor_pose, cfg, exclude=exclude, ground_z=ground_z)

    n_hits = int(np.count_nonzero(hits.labels != MISS))
    noise = (rng.normal(0.0, cfg.range_noise_m, n_hits) if cfg.range_noise_m > 0
             else np.zeros(n_hits))
    chance = rng.random(n_hits) if cfg.dropout > 0 else np.ones(n_hits)
    points, labels, ray_ids = _assemble(
        hits.ranges, hits.labels, hits.cos_incidence, noise, chance, float(cfg.dropout),
        beam_elevations(cfg), int(cfg.azimuth_steps), float(cfg.range_m), reflectivity,
        GROUND_REFLECTIVITY, EXTINCTION_PER_M)
    return Scan(points=points, labels=labels, ray_ids=ray_ids)


def cast(boxes: np.ndarray, sensor_pose: np.ndarray, cfg: LidarConfig, *,
         exclude: int | None = None, ground_z: float = 0.0) -> RayHits:
    """Noise-free nearest hit of every ray (compiled kernel with window culling)."""
    boxes = _check_boxes(boxes)
    pose = _check_pose(sensor_pose)
    _check_exclude(exclude, len(boxes))
    ranges, labels, cos_inc = _cast_kernel(
        boxes, pose, beam_elevations(cfg), int(cfg.azimuth_steps), float(cfg.range_m),
        -1 if exclude is None else int(exclude), float(ground_z))
    ranges[labels == MISS] = np.inf
    return RayHits(ranges=ranges, labels=labels, cos_incidence=cos_inc)


def cast_naive(boxes: np.ndarray, sensor_pose: np.ndarray, cfg: LidarConfig, *,
               exclude: int | None = None, ground_z: float = 0.0) -> RayHits:
    """The same cast in plain numpy: every ray against every box, no culling.

    Written independently of the kernel (it works in the world frame) so that it can
    check the kernel; some three orders of magnitude slower on an 80-box scene
    (``benchmarks/bench_lidar.py``).
    """
    boxes = _check_boxes(boxes)
    pose = _check_pose(sensor_pose)
    _check_exclude(exclude, len(boxes))
    dirs = ray_directions(cfg) @ pose[:3, :3].T            # (R, 3) world frame
    origin = pose[:3, 3]
    n_rays = len(dirs)
    best = np.full(n_rays, np.inf)
    labels = np.full(n_rays, MISS, dtype=np.int32)
    cos_inc = np.zeros(n_rays)

    height = origin[2] - ground_z
    if height > 0:
        down = dirs[:, 2] < -_PARALLEL
        t = np.where(down, height / np.where(down, -dirs[:, 2], 1.0), np.inf)
        hit = t < best
        best[hit], labels[hit], cos_inc[hit] = t[hit], GROUND, -dirs[hit, 2]

    rows = np.arange(n_rays)
    for b, (x, y, z, l, w, h, yaw) in enumerate(boxes):
        if b == exclude:
            continue
        c, s = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # box -> world
        o = (origin - (x, y, z)) @ rot                     # (3,) sensor in box frame
        d = dirs @ rot                                     # (R, 3) rays in box frame
        d = np.where(np.abs(d) < _PARALLEL, _PARALLEL, d)
        half = np.array([l, w, h]) / 2.0
        t1, t2 = (-half - o) / d, (half - o) / d           # (R, 3) slab entry/exit
        t_in, t_out = np.minimum(t1, t2), np.maximum(t1, t2)
        near, far = t_in.max(axis=1), t_out.min(axis=1)
        t = np.where(near >= 0, near, far)
        axis = np.where(near >= 0, t_in.argmax(axis=1), t_out.argmin(axis=1))
        hit = (far >= near) & (far > 0) & (t < best)
        best[hit], labels[hit] = t[hit], b
        cos_inc[hit] = np.abs(d[rows[hit], axis[hit]])

    labels[best >= cfg.range_m] = MISS
    best[labels == MISS] = np.inf
    return RayHits(ranges=best, labels=labels, cos_incidence=cos_inc)


# ---------------------------------------------------------------- internals


def _check_boxes(boxes: np.ndarray) -> np.ndarray:
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.size == 0:
        boxes = boxes.reshape(0, BOX_DIM)
    boxes = np.ascontiguousarray(boxes)
    if boxes.ndim != 2 or boxes.shape[1] != BOX_DIM:
        raise ValueError(f"boxes must be (M, {BOX_DIM}), got {boxes.shape}")
    return boxes


def _check_exclude(exclude: int | None, n_boxes: int) -> None:
    if exclude is not None and not 0 <= exclude < n_boxes:
        raise ValueError(f"exclude={exclude} is not a box index (0..{n_boxes - 1})")


def _check_pose(pose: np.ndarray) -> np.ndarray:
    pose = np.ascontiguousarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"sensor_pose must be 4x4, got {pose.shape}")
    return pose


@njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _slab(o0, o1, o2, h0, h1, h2, d0, d1, d2):  # pragma: no cover - compiled
    """Nearest non-negative hit of a ray from ``o`` along ``d`` with the box |x| <= h.

    Returns (t, cos incidence), t < 0 for a miss. From inside the box the exit face
    is hit: a sensor that ends up inside another vehicle still sees its walls.
    """
    if -_PARALLEL < d0 < _PARALLEL:
        d0 = _PARALLEL
    if -_PARALLEL < d1 < _PARALLEL:
        d1 = _PARALLEL
    if -_PARALLEL < d2 < _PARALLEL:
        d2 = _PARALLEL
    a, b = (-h0 - o0) / d0, (h0 - o0) / d0
    if a > b:
        a, b = b, a
    near, far, c_near, c_far = a, b, abs(d0), abs(d0)
    a, b = (-h1 - o1) / d1, (h1 - o1) / d1
    if a > b:
        a, b = b, a
    if a > near:
        near, c_near = a, abs(d1)
    if b < far:
        far, c_far = b, abs(d1)
    a, b = (-h2 - o2) / d2, (h2 - o2) / d2
    if a > b:
        a, b = b, a
    if a > near:
        near, c_near = a, abs(d2)
    if b < far:
        far, c_far = b, abs(d2)
    if far < near or far <= 0.0:
        return -1.0, 0.0
    if near >= 0.0:
        return near, c_near
    return far, c_far


@njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _cast_kernel(boxes, pose, elevations, n_az, range_m, exclude, ground_z):  # pragma: no cover
    """Per-ray nearest hit; see :func:`cast`. Arrays are in firing order."""
    n_el = elevations.shape[0]
    n_rays = n_el * n_az
    da = 2.0 * math.pi / n_az
    ce, se = np.cos(elevations), np.sin(elevations)
    ca, sa = np.empty(n_az), np.empty(n_az)
    for j in range(n_az):
        ca[j] = math.cos(-math.pi + j * da)
        sa[j] = math.sin(-math.pi + j * da)
    best = np.full(n_rays, range_m)     # only hits nearer than range_m count
    labels = np.full(n_rays, -2, dtype=np.int32)
    cos_inc = np.zeros(n_rays)

    r = pose[:3, :3]
    tx, ty, tz = pose[0, 3], pose[1, 3], pose[2, 3]
    # World up in the sensor frame is row 2 of the rotation; the ground is hit at
    # s = h / -(up . d) by rays that point down.
    height = tz - ground_z
    if height > 0.0:
        for j in range(n_az):
            for i in range(n_el):
                dn = ce[i] * (r[2, 0] * ca[j] + r[2, 1] * sa[j]) + r[2, 2] * se[i]
                if dn < -_PARALLEL:
                    s = height / -dn
                    k = j * n_el + i
                    if s < best[k]:
                        best[k], labels[k], cos_inc[k] = s, -1, -dn

    axes = np.empty((3, 3))    # rows: the box's x, y, z axes in the sensor frame
    corners = np.empty((8, 3))
    for b in range(boxes.shape[0]):
        if b == exclude:
            continue
        x, y, z, ln, wd, ht, yaw = boxes[b]
        h0, h1, h2 = 0.5 * ln, 0.5 * wd, 0.5 * ht
        # Box centre in the sensor frame: R^T (c - t).
        dx, dy, dz = x - tx, y - ty, z - tz
        cx = r[0, 0] * dx + r[1, 0] * dy + r[2, 0] * dz
        cy = r[0, 1] * dx + r[1, 1] * dy + r[2, 1] * dz
        cz = r[0, 2] * dx + r[1, 2] * dy + r[2, 2] * dz
        if math.sqrt(cx * cx + cy * cy + cz * cz) - math.sqrt(h0 * h0 + h1 * h1 + h2 * h2) \
                >= range_m:
            continue
        cyaw, syaw = math.cos(yaw), math.sin(yaw)
        for k in range(3):   # R^T applied to the world axes (cos, sin, 0), (-sin, cos, 0), z
            axes[0, k] = r[0, k] * cyaw + r[1, k] * syaw
            axes[1, k] = -r[0, k] * syaw + r[1, k] * cyaw
            axes[2, k] = r[2, k]
        # Sensor origin in box coordinates: -(axes . c).
        o0 = -(axes[0, 0] * cx + axes[0, 1] * cy + axes[0, 2] * cz)
        o1 = -(axes[1, 0] * cx + axes[1, 1] * cy + axes[1, 2] * cz)
        o2 = -(axes[2, 0] * cx + axes[2, 1] * cy + axes[2, 2] * cz)

        j0, j1, i0, i1 = _window(cx, cy, cz, h0, h1, h2, o0, o1, o2, axes, corners,
                                 elevations, n_az)
        for jj in range(j0, j1 + 1):
            j = jj % n_az
            # Horizontal part of the ray direction, in box coordinates.
            u0 = axes[0, 0] * ca[j] + axes[0, 1] * sa[j]
            u1 = axes[1, 0] * ca[j] + axes[1, 1] * sa[j]
            u2 = axes[2, 0] * ca[j] + axes[2, 1] * sa[j]
            base = j * n_el
            for i in range(i0, i1 + 1):
                t, c = _slab(o0, o1, o2, h0, h1, h2,
                             ce[i] * u0 + se[i] * axes[0, 2],
                             ce[i] * u1 + se[i] * axes[1, 2],
                             ce[i] * u2 + se[i] * axes[2, 2])
                k = base + i
                if 0.0 <= t < best[k]:
                    best[k], labels[k], cos_inc[k] = t, b, c
    return best, labels, cos_inc


@njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _window(cx, cy, cz, h0, h1, h2, o0, o1, o2, axes, corners, elevations,
            n_az):  # pragma: no cover
    """Azimuth and beam index ranges (inclusive, azimuth may wrap) a box can cover.

    Conservative by construction: the azimuth span of a convex silhouette that does
    not contain the sensor's vertical axis is spanned by its corners; the elevation
    is bounded by the box's z extent over its nearest and farthest horizontal
    distance. One index of margin on every side absorbs rounding.
    """
    n_el = elevations.shape[0]
    for c in range(8):
        s0 = h0 if c & 1 else -h0
        s1 = h1 if c & 2 else -h1
        s2 = h2 if c & 4 else -h2
        for k in range(3):
            corners[c, k] = (cx if k == 0 else cy if k == 1 else cz) \
                + s0 * axes[0, k] + s1 * axes[1, k] + s2 * axes[2, k]
    z_lo, z_hi, rho_hi = corners[0, 2], corners[0, 2], 0.0
    for c in range(8):
        z_lo = min(z_lo, corners[c, 2])
        z_hi = max(z_hi, corners[c, 2])
        rho_hi = max(rho_hi, math.hypot(corners[c, 0], corners[c, 1]))

    # Does the sensor's vertical axis (0, 0, s) pierce the box? Then the silhouette
    # surrounds the sensor and the box may be seen at any azimuth.
    lo, hi = -1e300, 1e300
    pierced = True
    for k in range(3):
        o = o0 if k == 0 else o1 if k == 1 else o2
        h = h0 if k == 0 else h1 if k == 1 else h2
        v = axes[k, 2]
        if abs(v) < _PARALLEL:
            if abs(o) > h:
                pierced = False
        else:
            a, b = (-h - o) / v, (h - o) / v
            if a > b:
                a, b = b, a
            lo, hi = max(lo, a), min(hi, b)
    pierced = pierced and lo <= hi

    rho_lo = 0.0
    if not pierced:   # nearest point of the silhouette: on one of the 12 projected edges
        rho_lo = 1e300
        for c in range(8):
            for bit in (1, 2, 4):
                if c & bit:
                    continue
                e = c | bit
                ax, ay = corners[c, 0], corners[c, 1]
                ex, ey = corners[e, 0] - ax, corners[e, 1] - ay
                ll = ex * ex + ey * ey
                f = 0.0 if ll <= 0.0 else min(1.0, max(0.0, -(ax * ex + ay * ey) / ll))
                rho_lo = min(rho_lo, math.hypot(ax + f * ex, ay + f * ey))
    if rho_lo < 1e-6:
        j0, j1 = 0, n_az - 1
    else:
        centre = math.atan2(cy, cx)
        d_lo, d_hi = 0.0, 0.0
        for c in range(8):
            d = math.atan2(corners[c, 1], corners[c, 0]) - centre
            d = (d + math.pi) % (2.0 * math.pi) - math.pi
            d_lo, d_hi = min(d_lo, d), max(d_hi, d)
        da = 2.0 * math.pi / n_az
        j0 = int(math.floor((centre + d_lo + math.pi) / da)) - 1
        j1 = int(math.ceil((centre + d_hi + math.pi) / da)) + 1
        if j1 - j0 + 1 >= n_az:
            j0, j1 = 0, n_az - 1

    e_hi = math.atan2(z_hi, rho_lo if z_hi >= 0.0 else rho_hi)
    e_lo = math.atan2(z_lo, rho_hi if z_lo >= 0.0 else rho_lo)
    i0, i1 = n_el, -1
    for i in range(n_el):
        if elevations[i] >= e_lo and i0 == n_el:
            i0 = i
        if elevations[i] <= e_hi:
            i1 = i
    return j0, j1, max(i0 - 1, 0), min(i1 + 1, n_el - 1)


@njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _assemble(ranges, labels, cos_inc, noise, chance, dropout, elevations, n_az, range_m,
              reflectivity, ground_reflectivity, extinction):  # pragma: no cover
    """Hits -> sensor-frame points: the k-th hit (firing order) gets ``noise[k]`` and
    survives when ``chance[k] >= dropout`` and its noisy range stays in (0, range_m)."""
    n_el = elevations.shape[0]
    n_hits = noise.shape[0]
    da = 2.0 * math.pi / n_az
    ce, se = np.cos(elevations), np.sin(elevations)
    ca, sa = np.empty(n_az), np.empty(n_az)
    for j in range(n_az):
        ca[j] = math.cos(-math.pi + j * da)
        sa[j] = math.sin(-math.pi + j * da)
    points = np.empty((n_hits, 4), dtype=np.float32)
    out_labels = np.empty(n_hits, dtype=np.int32)
    out_rays = np.empty(n_hits, dtype=np.int32)
    k, p = 0, 0
    for j in range(n_az):
        for i in range(n_el):
            ray = j * n_el + i
            label = labels[ray]
            if label == -2:
                continue
            r = ranges[ray] + noise[k]
            keep = chance[k] >= dropout and 0.0 < r < range_m
            k += 1
            if not keep:
                continue
            rho = ground_reflectivity if label == -1 else reflectivity[label]
            points[p, 0] = r * ce[i] * ca[j]
            points[p, 1] = r * ce[i] * sa[j]
            points[p, 2] = r * se[i]
            points[p, 3] = min(1.0, max(0.0, rho * cos_inc[ray]
                                        * math.exp(-2.0 * extinction * ranges[ray])))
            out_labels[p] = label
            out_rays[p] = ray
            p += 1
    return points[:p].copy(), out_labels[:p].copy(), out_rays[:p].copy()
