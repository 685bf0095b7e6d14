"""Frames: the DK2 head (IMU) frame, riftd's y-up world frame, and VQF's ENU earth frame.

- Head frame = the DK2 IMU report frame: +X right, +Y up, +Z toward the wearer (forward is -Z)
  (docs/dk2-protocol.md §6.1). riftd feeds VQF these vectors unchanged, so VQF's "sensor" frame is the head frame.
- VQF's earth frame is ENU (x east, y north, z up). riftd's world frame is right-handed, +Y up, -Z
  forward: world = (east, up, south), so -Z points north before any recenter. The fixed rotation
  between them is -90° about X: q_world = Q_WORLD_FROM_ENU ⊗ q_enu.
- Yaw is rotation about world +Y; positive yaw turns the head left (forward -Z swings toward -X);
  positive pitch about head +X raises the gaze.
"""

from __future__ import annotations

import math

import numpy as np

from riftd.core import quat
from riftd.tracking.params import FloatArray

_H = math.sqrt(0.5)
#: ENU vectors -> world vectors: east -> +X, up -> +Y, north -> -Z.
Q_WORLD_FROM_ENU = np.array([_H, -_H, 0.0, 0.0])
WORLD_UP = np.array([0.0, 1.0, 0.0])


def world_from_enu(q_enu: FloatArray) -> FloatArray:
    """Orientation(s) head->ENU (VQF output) to head->world ([4] or [N, 4] each)."""
    return quat.mul(Q_WORLD_FROM_ENU, q_enu)


def enu_from_world(q_world: FloatArray) -> FloatArray:
    """``world_from_enu`` undone ([4] or [N, 4] each)."""
    return quat.mul(quat.conj(Q_WORLD_FROM_ENU), q_world)


def yaw_of(q_world: FloatArray) -> FloatArray:
    """Heading (rad, [] or [N]) about world +Y of head->world orientation(s) ([4] or [N, 4]): the angle ψ of a Y-X-Z
    (yaw, pitch, roll) decomposition, taken from the forward axis. Looking straight up or down the
    forward axis has no heading, so the head's +X axis gives it there (continuous, never atan2(0, 0))."""
    r = quat.to_matrix(q_world)
    fx, fz = r[..., 0, 2], r[..., 2, 2]
    gimbal = np.hypot(fx, fz) < 1e-6
    psi_fwd = np.arctan2(fx, fz)
    psi_right = np.arctan2(-r[..., 2, 0], r[..., 0, 0])
    psi: FloatArray = np.where(gimbal, psi_right, psi_fwd)
    return psi


def yaw_quat(psi: FloatArray | float) -> FloatArray:
    """Rotation(s) by psi (rad) about world +Y, [4] or [N, 4]."""
    return quat.from_axis_angle(WORLD_UP, psi)
