"""Oriented 3-D boxes: corners, rigid motion, the box code, rotated BEV IoU, NMS, merging.

A box is 7 numbers ``(x, y, z, l, w, h, yaw)``: its centre in metres, its length
(along its heading), width and height, and its yaw in radians counter-clockwise
from +x. Arrays of boxes are ``(N, 7)``.

The rotated IoU is exact: the two bird's-eye-view rectangles are intersected by
Sutherland-Hodgman clipping, which is exact for convex polygons, and the overlap
area is the shoelace area of the clipped polygon. The pairwise kernel is compiled
with numba because NMS and AP evaluation call it on every frame, and a
bounding-circle test skips the pairs that cannot overlap (almost all of them in a
driving scene).
"""

from __future__ import annotations

import math

import numba
import numpy as np

BOX_DIM = 7  # x, y, z, l, w, h, yaw
CODE_DIM = 8  # cx, cy, cz, log l, log w, log h, sin yaw, cos yaw

# Half-extent signs of the 4 BEV corners, counter-clockwise starting front-left.
_BEV_SIGNS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])


def _as_boxes(boxes: np.ndarray, name: str = "boxes") -> np.ndarray:
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != BOX_DIM:
        raise ValueError(f"{name} must be (N, {BOX_DIM}), got shape {arr.shape}")
    return np.ascontiguousarray(arr)


def corners_bev(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) boxes -> (N, 4, 2) BEV corners, counter-clockwise from the front-left one."""
    b = _as_boxes(boxes)
    half = b[:, None, 3:5] / 2.0 * _BEV_SIGNS  # (N, 4, 2) in the box frame
    c, s = np.cos(b[:, 6])[:, None], np.sin(b[:, 6])[:, None]  # (N, 1)
    x = c * half[..., 0] - s * half[..., 1] + b[:, None, 0]
    y = s * half[..., 0] + c * half[..., 1] + b[:, None, 1]
    return np.stack([x, y], axis=-1)  # (N, 4, 2)


def corners_3d(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) boxes -> (N, 8, 3) corners: the bottom face then the top face, each CCW."""
    b = _as_boxes(boxes)
    bev = corners_bev(b)  # (N, 4, 2)
    z_bottom = np.broadcast_to((b[:, 2] - b[:, 5] / 2.0)[:, None, None], (len(b), 4, 1))
    z_top = z_bottom + b[:, None, None, 5]
    bottom = np.concatenate([bev, z_bottom], axis=-1)  # (N, 4, 3)
    top = np.concatenate([bev, z_top], axis=-1)  # (N, 4, 3)
    return np.concatenate([bottom, top], axis=1)  # (N, 8, 3)


def polygon_area(vertices: np.ndarray) -> np.ndarray:
    """Signed shoelace area of (..., K, 2) polygons: positive when the vertices run CCW."""
    v = np.asarray(vertices, dtype=np.float64)
    x, y = v[..., 0], v[..., 1]
    return 0.5 * np.sum(x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y, axis=-1)


def transform_boxes(boxes: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Move (N, 7) boxes by a 4x4 rigid transform whose rotation is about +z only.

    Centres are transformed as points and the yaw gains the transform's heading,
    wrapped to [-pi, pi). A transform that tilts the z axis is refused, because a
    tilted box is no longer a (x, y, z, l, w, h, yaw) box.
    """
    b = _as_boxes(boxes)
    t = np.asarray(transform, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"transform must be 4x4, got {t.shape}")
    if not np.allclose(t[2, :3], [0.0, 0.0, 1.0], atol=1e-6):
        raise ValueError("transform rotates about an axis other than +z")
    out = b.copy()
    out[:, :3] = b[:, :3] @ t[:3, :3].T + t[:3, 3]
    yaw_offset = np.arctan2(t[1, 0], t[0, 0])
    out[:, 6] = wrap_angle(b[:, 6] + yaw_offset)
    return out


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform: (R, t) -> (R^T, -R^T t), exact for any rotation."""
    pose = np.asarray(pose, dtype=np.float64)
    rot, t = pose[:3, :3], pose[:3, 3]
    out = np.eye(4)
    out[:3, :3] = rot.T
    out[:3, 3] = -rot.T @ t
    return out


def relative_pose(source_to_world: np.ndarray, target_to_world: np.ndarray) -> np.ndarray:
    """T(source -> target), 4x4 float64: maps points of the source frame into the target frame.

    Both poses are rigid (the wire format refuses any other), so the target's inverse is
    its transpose form, not a general matrix inverse.
    """
    return invert_pose(target_to_world) @ np.asarray(source_to_world, dtype=np.float64)


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(angle, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def encode(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) boxes -> (N, 8) box code (cx, cy, cz, log l, log w, log h, sin yaw, cos yaw).

    Log sizes keep the regression target positive-definite after decoding, and
    (sin, cos) removes the 2*pi jump that a raw yaw target would have.
    """
    b = _as_boxes(boxes)
    if np.any(b[:, 3:6] <= 0.0):
        raise ValueError("box sizes must be positive to take their logarithm")
    return np.concatenate(
        [b[:, :3], np.log(b[:, 3:6]), np.sin(b[:, 6:7]), np.cos(b[:, 6:7])], axis=1
    )


def decode(code: np.ndarray) -> np.ndarray:
    """(N, 8) box code -> (N, 7) boxes; the yaw is atan2(sin, cos), so (sin, cos) need no norm."""
    c = np.asarray(code, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != CODE_DIM:
        raise ValueError(f"code must be (N, {CODE_DIM}), got shape {c.shape}")
    yaw = np.arctan2(c[:, 6], c[:, 7])
    return np.concatenate([c[:, :3], np.exp(c[:, 3:6]), yaw[:, None]], axis=1)


@numba.njit(cache=True)
def _clip_convex(subject: np.ndarray, n: int, ax: float, ay: float, bx: float, by: float,
                 out: np.ndarray) -> int:
    """Keep the part of the convex polygon subject[:n] left of the directed line a->b.

    The crossing point is interpolated from the two signed distances, which have
    opposite signs there, so it never divides by zero (unlike a line-line
    intersection of nearly parallel edges, the case of two identical boxes).
    """
    ex, ey = bx - ax, by - ay
    m = 0
    px, py = subject[n - 1, 0], subject[n - 1, 1]
    dp = ex * (py - ay) - ey * (px - ax)
    for k in range(n):
        cx, cy = subject[k, 0], subject[k, 1]
        dc = ex * (cy - ay) - ey * (cx - ax)
        if dc >= 0.0:
            if dp < 0.0:
                t = dp / (dp - dc)
                out[m, 0] = px + t * (cx - px)
                out[m, 1] = py + t * (cy - py)
                m += 1
            out[m, 0] = cx
            out[m, 1] = cy
            m += 1
        elif dp >= 0.0:
            t = dp / (dp - dc)
            out[m, 0] = px + t * (cx - px)
            out[m, 1] = py + t * (cy - py)
            m += 1
        px, py, dp = cx, cy, dc
    return m


@numba.njit(cache=True)
def _intersection_area(pa: np.ndarray, pb: np.ndarray, buf0: np.ndarray,
                       buf1: np.ndarray) -> float:
    """Area of the overlap of two CCW quadrilaterals (4, 2)."""
    buf0[:4] = pa
    n = 4
    src, dst = buf0, buf1
    for e in range(4):
        f = e + 1 if e < 3 else 0
        n = _clip_convex(src, n, pb[e, 0], pb[e, 1], pb[f, 0], pb[f, 1], dst)
        if n < 3:
            return 0.0
        src, dst = dst, src
    area = 0.0
    px, py = src[n - 1, 0], src[n - 1, 1]
    for k in range(n):
        area += px * src[k, 1] - src[k, 0] * py
        px, py = src[k, 0], src[k, 1]
    return max(0.5 * area, 0.0)


@numba.njit(cache=True)
def _iou_matrix(ca: np.ndarray, cb: np.ndarray, centre_a: np.ndarray, centre_b: np.ndarray,
                radius_a: np.ndarray, radius_b: np.ndarray, area_a: np.ndarray,
                area_b: np.ndarray) -> np.ndarray:
    n, m = ca.shape[0], cb.shape[0]
    out = np.zeros((n, m))
    # Each clip by a half-plane adds at most one vertex: 4 + 4 is the most a clip holds.
    buf0 = np.empty((9, 2))
    buf1 = np.empty((9, 2))
    for i in range(n):
        for j in range(m):
            dx = centre_a[i, 0] - centre_b[j, 0]
            dy = centre_a[i, 1] - centre_b[j, 1]
            reach = radius_a[i] + radius_b[j]
            if dx * dx + dy * dy >= reach * reach:
                continue
            inter = _intersection_area(ca[i], cb[j], buf0, buf1)
            union = area_a[i] + area_b[j] - inter
            if union > 0.0:
                out[i, j] = min(max(inter / union, 0.0), 1.0)
    return out


def bev_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotated bird's-eye-view IoU of (N, 7) and (M, 7) boxes -> (N, M) in [0, 1].

    Heights and z are ignored, as in OpenCOOD's evaluation. Degenerate boxes (zero
    length or width) have IoU 0 with everything.
    """
    a, b = _as_boxes(a, "a"), _as_boxes(b, "b")
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    ca, cb = corners_bev(a), corners_bev(b)  # (N, 4, 2), (M, 4, 2)
    radius_a = 0.5 * np.hypot(a[:, 3], a[:, 4])
    radius_b = 0.5 * np.hypot(b[:, 3], b[:, 4])
    area_a = np.abs(a[:, 3] * a[:, 4])
    area_b = np.abs(b[:, 3] * b[:, 4])
    return _iou_matrix(
        ca, cb, np.ascontiguousarray(a[:, :2]), np.ascontiguousarray(b[:, :2]),
        radius_a, radius_b, area_a, area_b,
    )


def nms_bev(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy rotated-BEV non-maximum suppression -> kept indices (int64), best first.

    A box is suppressed by a higher-scored kept box when their IoU is strictly
    greater than ``iou_threshold`` (OpenCOOD keeps IoU <= threshold). Equal scores
    keep their input order, so the result is deterministic.
    """
    b = _as_boxes(boxes)
    s = np.asarray(scores, dtype=np.float64)
    if s.shape != (len(b),):
        raise ValueError(f"scores must be ({len(b)},), got shape {s.shape}")
    order = np.argsort(-s, kind="stable")
    if len(order) == 0:
        return order.astype(np.int64)
    iou = bev_iou(b[order], b[order])  # (N, N) in score order
    suppressed = np.zeros(len(order), dtype=bool)
    kept = []
    for rank in range(len(order)):
        if suppressed[rank]:
            continue
        kept.append(rank)
        suppressed |= iou[rank] > iou_threshold
    return order[np.asarray(kept, dtype=np.int64)].astype(np.int64)


def merge_bev(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float,
              merge_iou: float | None, quality: np.ndarray | None = None,
              quality_power: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
    """NMS whose kept boxes absorb their duplicates -> merged (K, 7) boxes, (K,) scores.

    The greedy pass is ``nms_bev``'s. A kept box's duplicates are the boxes it suppresses
    with BEV IoU > ``merge_iou`` (>= ``iou_threshold``); the box it reports has their
    score-weighted centre and size and its own yaw (yaws of one object may differ by pi),
    and the score that at least one of them is right, 1 - prod(1 - s) (noisy-or).

    Why: a query set trained by one-to-one matching has one positive per object, so
    several views of one object share its probability rather than each carrying it;
    the best view's score alone ranks the object too low. Weighted box fusion (Solovyev
    et al., 2021) merges overlapping boxes from several detectors the same way.
    With ``quality`` (N,), each box's predicted IoU with its object, the weights become
    score x quality ** ``quality_power``: an average of a well-placed view and a poor one
    is placed worse than the first. With the power infinite (the default) a kept box
    reports the whole box (yaw too) of its duplicate with the highest quality (IoU-guided
    NMS, Jiang et al., 2018). The score is the noisy-or as before.
    Returns best first; equal scores keep the input order. ``merge_iou`` None is plain NMS.
    """
    b = _as_boxes(boxes)
    s = np.asarray(scores, dtype=np.float64)
    if merge_iou is None:
        kept = nms_bev(b, s, iou_threshold)
        return b[kept], s[kept]
    if s.shape != (len(b),):
        raise ValueError(f"scores must be ({len(b)},), got shape {s.shape}")
    q = None if quality is None else np.asarray(quality, dtype=np.float64)
    if q is not None and q.shape != (len(b),):
        raise ValueError(f"quality must be ({len(b)},), got shape {q.shape}")
    if not quality_power >= 0.0:
        raise ValueError(f"quality_power must be >= 0, got {quality_power}")
    if not 0.0 <= iou_threshold <= merge_iou <= 1.0:
        raise ValueError(f"need 0 <= iou_threshold <= merge_iou <= 1, got {iou_threshold}, {merge_iou}")
    order = np.argsort(-s, kind="stable")
    b, s = b[order], s[order]
    q = None if q is None else q[order]
    iou = bev_iou(b, b)
    suppressed = np.zeros(len(b), dtype=bool)
    out_b, out_s = [], []
    for rank in range(len(b)):
        if suppressed[rank]:
            continue
        members = ~suppressed & (iou[rank] > merge_iou)
        members[rank] = True
        box, score = b[rank].copy(), s[rank]
        if members.sum() > 1:
            if q is not None and math.isinf(quality_power):  # the first of the best placed
                box = b[np.flatnonzero(members)[np.argmax(q[members])]].copy()
            else:
                weights = s[members] + 1e-12  # all-zero scores still average
                if q is not None:
                    weights = weights * np.clip(q[members], 1e-12, None) ** quality_power
                box[:6] = weights @ b[members, :6] / weights.sum()
            score = 1.0 - np.prod(1.0 - np.clip(s[members], 0.0, 1.0))
        out_b.append(box)
        out_s.append(score)
        suppressed |= iou[rank] > iou_threshold
        suppressed[rank] = True
    merged_b = np.asarray(out_b, dtype=np.float64).reshape(-1, BOX_DIM)
    merged_s = np.asarray(out_s, dtype=np.float64)
    best = np.argsort(-merged_s, kind="stable")
    return merged_b[best], merged_s[best]


@numba.njit(cache=True)
def _points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    n_points, n_boxes = points.shape[0], boxes.shape[0]
    out = np.full(n_points, -1, dtype=np.int64)
    cos_yaw = np.cos(boxes[:, 6])
    sin_yaw = np.sin(boxes[:, 6])
    radius2 = (boxes[:, 3] ** 2 + boxes[:, 4] ** 2) / 4.0
    for p in range(n_points):
        for k in range(n_boxes):
            dx = points[p, 0] - boxes[k, 0]
            dy = points[p, 1] - boxes[k, 1]
            if dx * dx + dy * dy > radius2[k]:
                continue
            if abs(points[p, 2] - boxes[k, 2]) > boxes[k, 5] / 2.0:
                continue
            local_x = cos_yaw[k] * dx + sin_yaw[k] * dy
            local_y = -sin_yaw[k] * dx + cos_yaw[k] * dy
            if abs(local_x) <= boxes[k, 3] / 2.0 and abs(local_y) <= boxes[k, 4] / 2.0:
                out[p] = k
                break
    return out


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(P, >=3) points, (N, 7) boxes -> (P,) int64 index of the box holding each point, or -1.

    The faces count as inside. Where boxes overlap, the lowest index wins.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be (P, >=3), got shape {pts.shape}")
    b = _as_boxes(boxes)
    if len(b) == 0 or len(pts) == 0:
        return np.full(len(pts), -1, dtype=np.int64)
    return _points_in_boxes(np.ascontiguousarray(pts[:, :3]), b)
