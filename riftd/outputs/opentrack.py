"""OpenTrack's "UDP over network" input: one datagram of six little-endian doubles per pose,
x, y, z in cm then yaw, pitch, roll in degrees (OpenTrack's tracker-udp reads exactly 48 bytes in
that order and drops a datagram holding a NaN).

Angles. riftd's orientation rotates head-frame vectors into the world frame, both right-handed with
+Y up and -Z forward (README, "Frames and conventions"). It is split into Tait-Bryan angles about
world Y, then head X, then head Z: q = Ry(yaw) * Rx(pitch) * Rz(roll), the yaw-pitch-roll of LibOVR
(``Quatf::GetYawPitchRoll``), whose frame this is. OpenTrack counts yaw positive to the right, the
opposite of riftd, and pitch (up) and roll (about the backward axis) with the same sign, as its own
Oculus Rift tracker does with LibOVR's angles (opentrack ``tracker-rift-140``). So:

    OpenTrack yaw = -yaw,  pitch = +pitch,  roll = +roll.

Position. riftd tracks orientation only (the DK2's positional camera is not used), so x, y, z are 0.
Near pitch +-90 deg yaw and roll are not separable; the roll is then folded into the yaw.
"""

from __future__ import annotations

import math
import struct

from riftd.core.contracts import PoseSnapshot
from riftd.outputs.base import PoseOutput

DEFAULT_PORT = 4242
_DATAGRAM = struct.Struct("<6d")


def yaw_pitch_roll_deg(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """riftd's (yaw, pitch, roll) in degrees of a (w, x, y, z) head -> world quaternion, q = Ry Rx Rz."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0.0 or not math.isfinite(n):
        raise ValueError(f"not an orientation: q = {q}")
    w, x, y, z = w / n, x / n, y / n, z / n
    r12 = 2.0 * (y * z - w * x)  # -sin(pitch)
    sin_pitch = max(-1.0, min(1.0, -r12))
    pitch = math.asin(sin_pitch)
    if abs(sin_pitch) < 1.0 - 1e-12:
        yaw = math.atan2(2.0 * (x * z + w * y), 1.0 - 2.0 * (x * x + y * y))
        roll = math.atan2(2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z))
    else:  # gimbal lock: only yaw +- roll is defined; put it all in the yaw
        yaw = math.atan2(-2.0 * (x * z - w * y), 1.0 - 2.0 * (y * y + z * z))
        roll = 0.0
    return math.degrees(yaw), math.degrees(pitch), math.degrees(roll)


def opentrack_angles_deg(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in OpenTrack's signs (yaw positive to the right)."""
    yaw, pitch, roll = yaw_pitch_roll_deg(q)
    return -yaw, pitch, roll


def encode(pose: PoseSnapshot) -> bytes:
    yaw, pitch, roll = opentrack_angles_deg(pose.q)
    return _DATAGRAM.pack(0.0, 0.0, 0.0, yaw, pitch, roll)


OUTPUT = PoseOutput(DEFAULT_PORT, encode)
