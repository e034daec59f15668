"""Pinhole cameras on each agent, ray-cast against the boxes and ground the LiDAR sees.

Each camera fires one ray through the centre of every pixel. A ray meets the ground
plane (textured by :mod:`cosim.scene.ground`: asphalt, lane markings, kerbside), the
buildings and the vehicles, all oriented boxes; the nearest hit wins, so occlusion is
exact, as for the LiDAR. Culling is by box: each box is projected, and only the pixels
inside its projected corners' bounding rectangle are tested (a box that reaches behind
the image plane is tested at every pixel). The kernel compiles once and is cached by numba.

Frames and intrinsics (OpenCV's convention): the camera frame has x right, y down and z
along the optical axis; a point (X, Y, Z) with Z > 0 lands on pixel
``(u, v) = (fx X / Z + cx, fy Y / Z + cy)``, pixel (0, 0)'s centre being (0.5, 0.5).
``fx = fy = (width / 2) / tan(hfov / 2)`` (square pixels), ``cx = width / 2``,
``cy = height / 2``.

What a pixel shows (documented so the detector's input is not a mystery):

- sky: a blue gradient with elevation;
- ground: a flat colour per material (asphalt, marking, off-road);
- a vehicle: its own body colour (from a palette, by vehicle id), Lambert-shaded by a
  fixed sun with an ambient term; dark glass on a window band around its cabin; two
  white headlights low on its front face and two red tail lights on its rear face, lit
  whatever the sun, so a detector can tell its heading; dark tyres low on its sides;
- a building: its facade colour with a grid of dark windows every 3 m, shaded like a vehicle.

Every colour is mixed toward a haze colour with distance (``HAZE_M``), then Gaussian
pixel noise (``noise_sigma``, from the generator passed in) and 8-bit quantisation.
Depth (metres along the optical axis) and per-pixel labels come with the image, for
training targets and tests; they are never sent.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np
from numba import njit

from cosim.core.config import CameraConfig, CameraMount
from cosim.scene.ground import GroundMap
from cosim.scene.world import pose_matrix

SKY = -3        # label of a pixel whose ray met nothing within range
GROUND = -1     # as the LiDAR's; buildings keep their box index here (sensing labels them)

NEAR_M = 0.05   # a box corner this close to the image plane or behind it: test every pixel
HAZE_M = 250.0  # distance at which a colour is 1 - 1/e of the way to the haze colour

# Colours, linear RGB in [0, 1].
SKY_LOW = (0.72, 0.80, 0.88)
SKY_HIGH = (0.36, 0.52, 0.80)
HAZE = (0.70, 0.75, 0.80)
GROUND_COLOURS = np.array([(0.42, 0.45, 0.37),    # off-road: pavement and verge
                           (0.27, 0.27, 0.29),    # asphalt
                           (0.86, 0.86, 0.82)])   # lane marking
GLASS = (0.08, 0.10, 0.14)
TYRE = (0.04, 0.04, 0.04)
HEADLIGHT = (1.0, 0.96, 0.80)
TAIL_LIGHT = (0.85, 0.05, 0.04)
ROOF_SHADE = 0.85
WINDOW = (0.14, 0.17, 0.24)
BODY_PALETTE = np.array([(0.92, 0.92, 0.92), (0.70, 0.71, 0.73), (0.12, 0.12, 0.13),
                         (0.70, 0.08, 0.08), (0.10, 0.22, 0.55), (0.40, 0.40, 0.42),
                         (0.12, 0.35, 0.18), (0.85, 0.70, 0.10), (0.55, 0.35, 0.20)])
FACADE_PALETTE = np.array([(0.62, 0.55, 0.48), (0.70, 0.66, 0.58), (0.52, 0.42, 0.36),
                           (0.60, 0.60, 0.62)])
SUN = np.array([0.45, 0.30, 0.84]) / np.linalg.norm([0.45, 0.30, 0.84])   # towards the sun, world
AMBIENT = 0.45


@dataclass(frozen=True)
class Render:
    """One camera's image: ``image`` (H, W, 3) uint8 RGB, ``depth`` (H, W) float32 metres
    along the optical axis (inf on sky), ``labels`` (H, W) int32 (box index, GROUND or SKY)."""

    image: np.ndarray
    depth: np.ndarray
    labels: np.ndarray


def intrinsics(cfg: CameraConfig) -> np.ndarray:
    """The (3, 3) pinhole matrix of every camera of ``cfg``."""
    f = (cfg.width / 2.0) / math.tan(cfg.hfov_rad / 2.0)
    return np.array([[f, 0.0, cfg.width / 2.0], [0.0, f, cfg.height / 2.0], [0.0, 0.0, 1.0]])


# The optical frame (x right, y down, z forward) in a body frame (x forward, y left, z up).
_OPTICAL = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0],
                     [0.0, 0.0, 0.0, 1.0]])


def camera_pose(box: np.ndarray, mount: CameraMount) -> np.ndarray:
    """Camera -> world 4x4 of a camera ``mount`` on a vehicle ``box`` (7,), world frame.

    The mount is placed from the roof centre (x forward, y left, z up of the vehicle), turned
    by its yaw (counter-clockwise, 0 = looking forward) and pitched down by its pitch.
    """
    x, y, z, _, _, h, yaw = np.asarray(box, dtype=np.float64)
    roof = pose_matrix(x, y, z + h / 2.0, yaw)
    c, s = math.cos(mount.pitch_down_rad), math.sin(mount.pitch_down_rad)
    pitch = np.array([[c, 0.0, s, 0.0], [0.0, 1.0, 0.0, 0.0], [-s, 0.0, c, 0.0], [0.0, 0.0, 0.0, 1.0]])
    return roof @ pose_matrix(mount.x_m, mount.y_m, mount.z_m, mount.yaw_rad) @ pitch @ _OPTICAL


def project(points_world: np.ndarray, pose: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) world points -> (N, 2) pixel coordinates and (N,) depth along the optical axis."""
    cam = (np.asarray(points_world, dtype=np.float64) - pose[:3, 3]) @ pose[:3, :3]
    depth = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([k[0, 0] * cam[:, 0] / depth + k[0, 2], k[1, 1] * cam[:, 1] / depth + k[1, 2]], 1)
    return uv, depth


def body_colours(vehicle_ids: tuple[str, ...]) -> np.ndarray:
    """(V, 3) body colour of each vehicle, by a stable hash of its id."""
    index = [zlib.crc32(v.encode()) % len(BODY_PALETTE) for v in vehicle_ids]
    return BODY_PALETTE[np.asarray(index, dtype=np.int64)].reshape(-1, 3)


def facade_colours(count: int) -> np.ndarray:
    """(B, 3) facade colour of each building, by its index."""
    return FACADE_PALETTE[np.arange(count) % len(FACADE_PALETTE)].reshape(-1, 3)


def render(boxes: np.ndarray, colours: np.ndarray, vehicles: int, pose: np.ndarray,
           cfg: CameraConfig, ground: GroundMap, rng: np.random.Generator, *,
           exclude: int | None = None) -> Render:
    """One camera's view of ``boxes`` (M, 7, world frame; the first ``vehicles`` are
    vehicles, the rest buildings) coloured ``colours`` (M, 3), from ``pose`` (camera ->
    world); ``exclude`` is the carrying vehicle's own box."""
    boxes = np.ascontiguousarray(boxes, dtype=np.float64).reshape(-1, 7)
    colours = np.ascontiguousarray(colours, dtype=np.float64).reshape(-1, 3)
    if len(colours) != len(boxes):
        raise ValueError(f"colours must be ({len(boxes)}, 3), got {colours.shape}")
    if not 0 <= vehicles <= len(boxes):
        raise ValueError(f"vehicles={vehicles} is not in 0..{len(boxes)}")
    if exclude is not None and not 0 <= exclude < len(boxes):
        raise ValueError(f"exclude={exclude} is not a box index (0..{len(boxes) - 1})")
    k = intrinsics(cfg)
    rgb, depth, labels = _render_kernel(
        boxes, colours, int(vehicles), np.ascontiguousarray(pose, dtype=np.float64),
        float(k[0, 0]), float(k[0, 2]), float(k[1, 2]), int(cfg.width), int(cfg.height),
        float(cfg.range_m), -1 if exclude is None else int(exclude),
        ground.materials, float(ground.origin_xy[0]), float(ground.origin_xy[1]), float(ground.cell_m),
        GROUND_COLOURS, np.array(SKY_LOW), np.array(SKY_HIGH), np.array(HAZE), HAZE_M, SUN, AMBIENT)
    if cfg.noise_sigma > 0:
        rgb = rgb + rng.normal(0.0, cfg.noise_sigma, rgb.shape)
    image = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
    return Render(image=image, depth=depth, labels=labels)


# ---------------------------------------------------------------- kernel


@njit(cache=True, nogil=True)
def _in_band(v, lo, hi):  # pragma: no cover - compiled
    return lo <= v <= hi


@njit(cache=True, nogil=True)
def _vehicle_face(axis, sign, px, py, pz, h0, h1, h2, body):  # pragma: no cover - compiled
    """Colour and whether it is lit by itself (a lamp), at box-frame point p on a face."""
    xr, yr, zr = px / h0, py / h1, pz / h2     # each in [-1, 1] on the box
    if axis == 2:
        return body[0] * ROOF_SHADE, body[1] * ROOF_SHADE, body[2] * ROOF_SHADE, False
    if axis == 1:                               # a side
        if zr < -0.55 and (abs(xr - 0.62) < 0.16 or abs(xr + 0.62) < 0.16):
            return TYRE[0], TYRE[1], TYRE[2], False
        if _in_band(zr, 0.15, 0.8) and abs(xr) < 0.8:
            return GLASS[0], GLASS[1], GLASS[2], False
        return body[0], body[1], body[2], False
    ay = abs(yr)
    if sign > 0:                                # the front
        if _in_band(zr, -0.5, -0.2) and _in_band(ay, 0.5, 0.9):
            return HEADLIGHT[0], HEADLIGHT[1], HEADLIGHT[2], True
        if _in_band(zr, 0.15, 0.8) and ay < 0.85:
            return GLASS[0], GLASS[1], GLASS[2], False
        return body[0], body[1], body[2], False
    if _in_band(zr, -0.4, -0.1) and _in_band(ay, 0.5, 0.9):   # the rear
        return TAIL_LIGHT[0], TAIL_LIGHT[1], TAIL_LIGHT[2], True
    if _in_band(zr, 0.25, 0.75) and ay < 0.75:
        return GLASS[0], GLASS[1], GLASS[2], False
    return body[0], body[1], body[2], False


@njit(cache=True, nogil=True)
def _building_face(axis, px, py, pz, h0, h1, h2, facade):  # pragma: no cover - compiled
    if axis == 2:
        return facade[0] * 0.8, facade[1] * 0.8, facade[2] * 0.8
    along = (py + h1) if axis == 0 else (px + h0)
    height = pz + h2
    if height > 1.0 and (along % 3.0) > 0.8 and (along % 3.0) < 2.2 and (height % 3.2) > 1.0 \
            and (height % 3.2) < 2.3:
        return WINDOW[0], WINDOW[1], WINDOW[2]
    return facade[0], facade[1], facade[2]


@njit(cache=True, nogil=True)
def _render_kernel(boxes, colours, vehicles, pose, f, cx, cy, width, height, range_m, exclude,
                   materials, ox, oy, cell, ground_colours, sky_low, sky_high, haze, haze_m,
                   sun, ambient):  # pragma: no cover - compiled
    r = pose[:3, :3]
    tx, ty, tz = pose[0, 3], pose[1, 3], pose[2, 3]
    dirs = np.empty((height, width, 3))      # unit ray directions, world frame
    zdot = np.empty((height, width))          # each ray's cosine with the optical axis
    for v in range(height):
        for u in range(width):
            a, b = (u + 0.5 - cx) / f, (v + 0.5 - cy) / f
            n = math.sqrt(a * a + b * b + 1.0)
            for k in range(3):
                dirs[v, u, k] = (r[k, 0] * a + r[k, 1] * b + r[k, 2]) / n
            zdot[v, u] = 1.0 / n
    best = np.full((height, width), range_m)
    labels = np.full((height, width), -3, dtype=np.int32)
    face = np.zeros((height, width), dtype=np.int32)   # axis * 2 + (sign > 0) of a box hit
    local = np.zeros((height, width, 3))                # the hit point in its box's frame

    if tz > 0.0:
        for v in range(height):
            for u in range(width):
                dz = dirs[v, u, 2]
                if dz < -1e-12:
                    t = tz / -dz
                    if t < best[v, u]:
                        best[v, u], labels[v, u] = t, -1

    corners = np.empty((8, 3))
    for b in range(boxes.shape[0]):
        if b == exclude:
            continue
        x, y, z, ln, wd, ht, yaw = boxes[b]
        h0, h1, h2 = 0.5 * ln, 0.5 * wd, 0.5 * ht
        if math.sqrt((x - tx) ** 2 + (y - ty) ** 2 + (z - tz) ** 2) \
                - math.sqrt(h0 * h0 + h1 * h1 + h2 * h2) >= range_m:
            continue
        cyaw, syaw = math.cos(yaw), math.sin(yaw)
        behind, front = 0, 0
        u0, u1, v0, v1 = 1e300, -1e300, 1e300, -1e300
        for c in range(8):
            s0 = h0 if c & 1 else -h0
            s1 = h1 if c & 2 else -h1
            s2 = h2 if c & 4 else -h2
            wx = x + s0 * cyaw - s1 * syaw - tx
            wy = y + s0 * syaw + s1 * cyaw - ty
            wz = z + s2 - tz
            X = r[0, 0] * wx + r[1, 0] * wy + r[2, 0] * wz
            Y = r[0, 1] * wx + r[1, 1] * wy + r[2, 1] * wz
            Z = r[0, 2] * wx + r[1, 2] * wy + r[2, 2] * wz
            if Z < NEAR_M:
                behind += 1
            else:
                front += 1
                pu, pv = f * X / Z + cx, f * Y / Z + cy
                u0, u1, v0, v1 = min(u0, pu), max(u1, pu), min(v0, pv), max(v1, pv)
        if front == 0:
            continue
        if behind > 0:
            iu0, iu1, iv0, iv1 = 0, width - 1, 0, height - 1
        else:
            iu0, iu1 = max(int(math.floor(u0)) - 1, 0), min(int(math.ceil(u1)) + 1, width - 1)
            iv0, iv1 = max(int(math.floor(v0)) - 1, 0), min(int(math.ceil(v1)) + 1, height - 1)
        # The camera in the box frame, and the world axes' components along the box's.
        ox_, oy_, oz_ = tx - x, ty - y, tz - z
        o0, o1, o2 = ox_ * cyaw + oy_ * syaw, -ox_ * syaw + oy_ * cyaw, oz_
        for v in range(iv0, iv1 + 1):
            for u in range(iu0, iu1 + 1):
                dx, dy, dz = dirs[v, u, 0], dirs[v, u, 1], dirs[v, u, 2]
                d0, d1, d2 = dx * cyaw + dy * syaw, -dx * syaw + dy * cyaw, dz
                near, far, axis, sign = -1e300, 1e300, -1, 0.0
                hit = True
                for k in range(3):
                    o = o0 if k == 0 else o1 if k == 1 else o2
                    d = d0 if k == 0 else d1 if k == 1 else d2
                    hk = h0 if k == 0 else h1 if k == 1 else h2
                    if abs(d) < 1e-12:
                        if abs(o) > hk:
                            hit = False
                            break
                        continue
                    ta, tb = (-hk - o) / d, (hk - o) / d
                    sa = -1.0
                    if ta > tb:
                        ta, tb, sa = tb, ta, 1.0
                    if ta > near:
                        near, axis, sign = ta, k, sa
                    far = min(far, tb)
                if not hit or far < near or near < 0.0 or near >= best[v, u]:
                    continue   # a camera inside a box sees nothing of it
                best[v, u], labels[v, u] = near, b
                face[v, u] = axis * 2 + (1 if sign > 0 else 0)
                local[v, u, 0] = o0 + near * d0
                local[v, u, 1] = o1 + near * d1
                local[v, u, 2] = o2 + near * d2

    rgb = np.empty((height, width, 3), dtype=np.float64)
    depth = np.empty((height, width), dtype=np.float32)
    for v in range(height):
        for u in range(width):
            lab = labels[v, u]
            t = best[v, u]
            if lab == -3:
                e = max(0.0, min(1.0, dirs[v, u, 2] * 3.0))
                for k in range(3):
                    rgb[v, u, k] = sky_low[k] * (1.0 - e) + sky_high[k] * e
                depth[v, u] = np.inf
                continue
            depth[v, u] = t * zdot[v, u]
            if lab == -1:
                gx, gy = tx + t * dirs[v, u, 0], ty + t * dirs[v, u, 1]
                j, i = int(math.floor((gx - ox) / cell)), int(math.floor((gy - oy) / cell))
                m = 0
                if 0 <= i < materials.shape[0] and 0 <= j < materials.shape[1]:
                    m = materials[i, j]
                c0, c1, c2 = ground_colours[m, 0], ground_colours[m, 1], ground_colours[m, 2]
            else:
                x, y, z, ln, wd, ht, yaw = boxes[lab]
                axis, sign = face[v, u] // 2, (1.0 if face[v, u] % 2 else -1.0)
                px, py, pz = local[v, u, 0], local[v, u, 1], local[v, u, 2]
                lamp = False
                if lab < vehicles:
                    c0, c1, c2, lamp = _vehicle_face(axis, sign, px, py, pz, 0.5 * ln, 0.5 * wd,
                                                     0.5 * ht, colours[lab])
                else:
                    c0, c1, c2 = _building_face(axis, px, py, pz, 0.5 * ln, 0.5 * wd, 0.5 * ht,
                                                colours[lab])
                if not lamp:
                    cyaw, syaw = math.cos(yaw), math.sin(yaw)
                    if axis == 0:
                        nx, ny, nz = sign * cyaw, sign * syaw, 0.0
                    elif axis == 1:
                        nx, ny, nz = -sign * syaw, sign * cyaw, 0.0
                    else:
                        nx, ny, nz = 0.0, 0.0, sign
                    shade = ambient + (1.0 - ambient) * max(0.0, nx * sun[0] + ny * sun[1] + nz * sun[2])
                    c0, c1, c2 = c0 * shade, c1 * shade, c2 * shade
            w = 1.0 - math.exp(-t / haze_m)
            rgb[v, u, 0] = c0 * (1.0 - w) + haze[0] * w
            rgb[v, u, 1] = c1 * (1.0 - w) + haze[1] * w
            rgb[v, u, 2] = c2 * (1.0 - w) + haze[2] * w
    return rgb, depth, labels
