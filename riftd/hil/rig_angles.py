"""The rig's angles: (yaw, pitch, roll) degrees as the rig reports and takes them, to and from orientations.

A rig at (yaw, pitch, roll) is q = Ry(yaw) Rx(pitch) Rz(roll) (``riftd.core.quat.from_euler_yxz``): the
turntable (yaw, about +Y) carries the pitch gimbal (about +X), which carries the roll stage (about +Z,
the view axis). A fixed rotation given as (roll, pitch, yaw), such as the headset's mounting, is built in
the same order.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from riftd.core import quat


def rig_quat(
    yaw_deg: npt.ArrayLike, pitch_deg: npt.ArrayLike, roll_deg: npt.ArrayLike
) -> NDArray[np.float64]:
    """Orientation of the rig's platform for rig angles (arrays broadcast to [..., 4])."""
    return quat.normalize(
        quat.from_euler_yxz(np.radians(yaw_deg), np.radians(pitch_deg), np.radians(roll_deg))
    )


def quat_from_rpy(roll_deg: float, pitch_deg: float, yaw_deg: float) -> NDArray[np.float64]:
    """A fixed rotation given as (roll, pitch, yaw) degrees, in the rig's order: [4]."""
    return rig_quat(yaw_deg, pitch_deg, roll_deg)


def rpy_from_quat(q: npt.ArrayLike) -> tuple[float, float, float]:
    """(roll, pitch, yaw) degrees of one q = Ry(yaw) Rx(pitch) Rz(roll); pitch clamped at ±90 (gimbal lock)."""
    yaw, pitch, roll = (float(v) for v in np.degrees(quat.to_euler_yxz(q)))
    return (roll, pitch, yaw)
