"""The sender's pose on the wire: 48 float32 bytes in a full record, 15 compact bytes in
a fragment (millimetre position, Z-Y'-X'' angles; the rounding is bounded in
:mod:`cosim.wire.format`). Decoded poses are checked rigid, finite and within
``MAX_POSITION_M``, and cached, since every fragment of a message repeats its pose.
"""

from __future__ import annotations

import functools
import math
import struct

import numpy as np

from cosim.core.errors import PacketError
from cosim.wire.format import (ANGLE_STEP_RAD, F4, MAX_COMPACT_POSITION_M, MAX_POSITION_M,
                               POSITION_STEP_M)

_ORTHO_TOL = 1e-4


def check_pose(pose: np.ndarray) -> bool:
    """A finite rigid transform within MAX_POSITION_M: orthonormal rotation, last row
    0 0 0 1 (plain floats: fast)."""
    if pose.shape != (4, 4):
        return False
    r = pose.tolist()
    if not math.isfinite(sum(r[0]) + sum(r[1]) + sum(r[2]) + sum(r[3])):
        return False                 # a NaN or an infinity anywhere makes the sum non-finite
    if max(abs(r[3][0]), abs(r[3][1]), abs(r[3][2]), abs(r[3][3] - 1.0)) > _ORTHO_TOL:
        return False
    if max(abs(r[0][3]), abs(r[1][3]), abs(r[2][3])) > MAX_POSITION_M:
        return False
    for i in range(3):
        for j in range(i, 3):
            dot = r[0][i] * r[0][j] + r[1][i] * r[1][j] + r[2][i] * r[2][j]
            if abs(dot - (1.0 if i == j else 0.0)) > _ORTHO_TOL:
                return False
    return True


def compact_pose(pose: np.ndarray) -> bytes:
    """15 bytes of a checked rigid pose: position in mm (i24), Z-Y'-X'' angles (i16)."""
    r = pose.tolist()
    if max(abs(r[0][3]), abs(r[1][3]), abs(r[2][3])) > MAX_COMPACT_POSITION_M:
        raise PacketError(f"a sender position beyond +-{MAX_COMPACT_POSITION_M:.3f} m cannot "
                          f"travel per fragment: use the whole_message layout")
    pitch = math.asin(max(-1.0, min(1.0, -r[2][0])))
    if math.hypot(r[0][0], r[1][0]) > 1e-9:
        yaw, roll = math.atan2(r[1][0], r[0][0]), math.atan2(r[2][1], r[2][2])
    else:                            # pitch +-90 deg: only yaw -+ roll is defined; roll = 0
        yaw, roll = math.atan2(-r[0][1], r[1][1]), 0.0
    out = b"".join(round(r[i][3] / POSITION_STEP_M).to_bytes(3, "little", signed=True)
                   for i in range(3))
    angles = [(round(a / ANGLE_STEP_RAD) + 32768) % 65536 - 32768 for a in (yaw, pitch, roll)]
    return out + struct.pack("<hhh", *angles)


@functools.lru_cache(maxsize=256)
def pose_of_compact(raw: bytes) -> np.ndarray:
    """The float64 pose of 15 compact bytes; every value decodes to a rigid transform
    within +-8.39 km, inside MAX_POSITION_M."""
    x, y, z = (int.from_bytes(raw[3 * i:3 * i + 3], "little", signed=True) * POSITION_STEP_M
               for i in range(3))
    yaw, pitch, roll = (a * ANGLE_STEP_RAD for a in struct.unpack_from("<hhh", raw, 9))
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    pose = np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr, x],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr, y],
                     [-sp, cp * sr, cp * cr, z],
                     [0.0, 0.0, 0.0, 1.0]])
    pose.flags.writeable = False
    return pose


@functools.lru_cache(maxsize=256)
def pose_of_full(raw: bytes) -> np.ndarray:
    """The checked float64 pose of 48 header bytes; cached, as a message's chunks share it."""
    pose = np.zeros((4, 4))
    pose[:3] = np.frombuffer(raw, F4, 12).reshape(3, 4)           # (3, 4) rows of the pose
    pose[3, 3] = 1.0
    if not check_pose(pose):
        raise PacketError(f"pose is not a finite rigid transform within +-{MAX_POSITION_M:g} m")
    pose.flags.writeable = False
    return pose


@functools.lru_cache(maxsize=256)
def pose_bytes(raw: bytes) -> tuple[bytes, bytes | None]:
    """(48 B float32 rows, 15 B compact form or None when out of its range) of a
    float64 pose given as its 128 bytes; cached, as a sender's pose recurs per method."""
    pose = np.frombuffer(raw, np.float64).reshape(4, 4)
    if not check_pose(pose):
        raise PacketError(f"pose must be a finite rigid 4x4 transform within "
                          f"+-{MAX_POSITION_M:g} m")
    try:
        compact = compact_pose(pose)
    except PacketError:
        compact = None
    return pose[:3].astype(F4).tobytes(), compact
