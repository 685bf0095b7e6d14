"""Rig angles <-> quaternions, one convention for the whole bench (w, x, y, z; riftd's world frame, +Y up).

A rig at (yaw, pitch, roll) degrees is q = Ry(yaw) Rx(pitch) Rz(roll): the turntable (yaw, about +Y)
carries the pitch gimbal (about +X), which carries the roll stage (about +Z, the view axis), the same
order ``riftd.sim.dk2_capture`` uses for head motion. A fixed rotation given as (roll, pitch, yaw) is built
in the same order. The quaternion algebra is ``riftd.core.quat``'s.
"""

from __future__ import annotations

import math

import numpy as np

from riftd.core import quat

GRAVITY = 9.80665


def _axis(angle_rad: np.ndarray, axis: int) -> np.ndarray:
    a = np.asarray(angle_rad, float)
    q = np.zeros((*a.shape, 4))
    q[..., 0] = np.cos(a / 2)
    q[..., 1 + axis] = np.sin(a / 2)
    return q


def rig_quat(
    yaw_deg: float | np.ndarray, pitch_deg: float | np.ndarray, roll_deg: float | np.ndarray
) -> np.ndarray:
    """Orientation of the rig's platform for rig angles (arrays broadcast to [..., 4])."""
    y, p, r = (np.radians(np.asarray(v, float)) for v in (yaw_deg, pitch_deg, roll_deg))
    return quat.normalize(quat.mul(quat.mul(_axis(y, 1), _axis(p, 0)), _axis(r, 2)))


def quat_from_rpy(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    return rig_quat(yaw_deg, pitch_deg, roll_deg)


def rpy_from_quat(q: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) degrees of q = Ry(yaw) Rx(pitch) Rz(roll); pitch clamped at +-90 (gimbal lock)."""
    w, x, y, z = (float(v) for v in quat.normalize(np.asarray(q, float)))
    # rotation matrix entries of R = Ry Rx Rz: R[1,2] = -sin(pitch), R[0,2] = sin(yaw)cos(pitch),
    # R[2,2] = cos(yaw)cos(pitch), R[1,0] = cos(pitch)sin(roll), R[1,1] = cos(pitch)cos(roll)
    r12 = 2 * (y * z - w * x)
    r02 = 2 * (x * z + w * y)
    r22 = 1 - 2 * (x * x + y * y)
    r10 = 2 * (x * y + w * z)
    r11 = 1 - 2 * (x * x + z * z)
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, -r12))))
    yaw = math.degrees(math.atan2(r02, r22))
    roll = math.degrees(math.atan2(r10, r11))
    return (roll, pitch, yaw)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return quat.mul(np.asarray(a, float), np.asarray(b, float))


def quat_conj(q: np.ndarray) -> np.ndarray:
    return quat.conj(np.asarray(q, float))


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    return quat.rotate(np.asarray(q, float), np.asarray(v, float))
