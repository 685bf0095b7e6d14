"""Quaternion algebra, vectorised over leading axes: the one quaternion module of riftd.

Convention: unit quaternions (w, x, y, z), Hamilton product, ``rotate(q, v) = q ⊗ v ⊗ q*``. An
orientation ``q`` rotates head-frame vectors into the world frame. Body-frame rates compose on the
right: ``q(t+h) = q(t) ⊗ exp(ω h)``.

Euler angles: ``from_euler_yxz(yaw, pitch, roll)`` is Ry(yaw) Rx(pitch) Rz(roll) in riftd's world frame
(+Y up, -Z forward): yaw about +Y, then pitch about the turned +X, then roll about the view axis +Z. It is
the order a head (and a turntable carrying a pitch gimbal carrying a roll stage) composes them;
``to_euler_yxz`` inverts it.

Arrays are ``NDArray[np.float64]`` with quaternions in the last axis ([..., 4]), vectors [..., 3] and
angles [...] (radians) unless a function says otherwise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

F64 = NDArray[np.float64]
#: One quaternion or vector in plain floats or a 1-D float array (the per-sample functions unpack it).
Floats = Sequence[float] | NDArray[np.floating]

#: Below this rotation angle (rad) the exponential map uses its Taylor series (no 0/0).
_SMALL_ANGLE = 1e-8
_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def _f64(x: npt.ArrayLike) -> F64:
    return np.asarray(x, dtype=np.float64)


def normalize(q: npt.ArrayLike) -> F64:
    """Unit quaternion(s); a zero or non-finite input becomes the identity rather than NaN."""
    qa = _f64(q)
    n = np.linalg.norm(qa, axis=-1, keepdims=True)
    ok = np.isfinite(n) & (n > 0)
    safe = np.where(ok, n, 1.0)
    return _f64(np.where(ok, qa / safe, _IDENTITY))


def conj(q: npt.ArrayLike) -> F64:
    return _f64(_f64(q) * np.array([1.0, -1.0, -1.0, -1.0]))


def mul(a: npt.ArrayLike, b: npt.ArrayLike) -> F64:
    """Hamilton product a ⊗ b (broadcasts)."""
    aa = _f64(a)
    bb = _f64(b)
    if aa.ndim == 1 and bb.ndim == 1:  # one pair (every pose published): plain floats, no stack
        return mul1(aa.tolist(), bb.tolist())
    aw, ax, ay, az = np.moveaxis(aa, -1, 0)
    bw, bx, by, bz = np.moveaxis(bb, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def mul1(a: Floats, b: Floats) -> F64:
    """a ⊗ b for single quaternions in plain floats: ~10x cheaper than ``mul`` on 4-vectors, for the
    per-sample path."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def exp1(rx: float, ry: float, rz: float) -> F64:
    """``exp_map`` of one rotation vector in plain floats (same small-angle series)."""
    theta = math.sqrt(rx * rx + ry * ry + rz * rz)
    k = 0.5 - theta * theta / 48.0 if theta < _SMALL_ANGLE else math.sin(0.5 * theta) / theta
    return np.array([math.cos(0.5 * theta), k * rx, k * ry, k * rz])


def rotate1(q: Floats, v: Floats) -> F64:
    """``rotate`` for one quaternion and one vector in plain floats."""
    w, x, y, z = q
    vx, vy, vz = v
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return np.array(
        [vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx)]
    )


def rotate(q: npt.ArrayLike, v: npt.ArrayLike) -> F64:
    """Rotate vector(s) v by unit quaternion(s) q (v' = q v q*), without building matrices."""
    qa = _f64(q)
    va = _f64(v)
    w = qa[..., :1]
    u = qa[..., 1:]
    t = 2.0 * np.cross(u, va)
    return _f64(va + w * t + np.cross(u, t))


def from_axis_angle(axis: npt.ArrayLike, angle: npt.ArrayLike) -> F64:
    ax = _f64(axis)
    n = np.linalg.norm(ax, axis=-1, keepdims=True)
    ax = ax / np.where(n > 0, n, 1.0)
    half = 0.5 * _f64(angle)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * ax], axis=-1)


def about_axis(angle: npt.ArrayLike, axis: int) -> F64:
    """Rotation(s) by ``angle`` (rad, any shape [...]) about the frame's x (0), y (1) or z (2) axis: [..., 4]."""
    if axis not in (0, 1, 2):
        raise ValueError(f"axis must be 0 (x), 1 (y) or 2 (z), got {axis!r}")
    a = _f64(angle)
    q = np.zeros((*a.shape, 4))
    q[..., 0] = np.cos(a / 2)
    q[..., 1 + axis] = np.sin(a / 2)
    return q


def from_euler_yxz(yaw: npt.ArrayLike, pitch: npt.ArrayLike, roll: npt.ArrayLike) -> F64:
    """Ry(yaw) Rx(pitch) Rz(roll) (rad; arrays broadcast to [..., 4]), not renormalised."""
    return mul(mul(about_axis(yaw, 1), about_axis(pitch, 0)), about_axis(roll, 2))


def to_euler_yxz(q: npt.ArrayLike) -> F64:
    """(yaw, pitch, roll) rad in the last axis ([..., 3]) of q = Ry(yaw) Rx(pitch) Rz(roll); pitch in
    [-π/2, π/2] (at ±π/2, gimbal lock, yaw and roll share one rotation and are split arbitrarily)."""
    w, x, y, z = np.moveaxis(normalize(q), -1, 0)
    # entries of R = Ry Rx Rz: R[1,2] = -sin(pitch), R[0,2] = sin(yaw) cos(pitch),
    # R[2,2] = cos(yaw) cos(pitch), R[1,0] = cos(pitch) sin(roll), R[1,1] = cos(pitch) cos(roll)
    r12 = 2 * (y * z - w * x)
    r02 = 2 * (x * z + w * y)
    r22 = 1 - 2 * (x * x + y * y)
    r10 = 2 * (x * y + w * z)
    r11 = 1 - 2 * (x * x + z * z)
    pitch = np.arcsin(np.clip(-r12, -1.0, 1.0))
    return np.stack([np.arctan2(r02, r22), pitch, np.arctan2(r10, r11)], axis=-1)


def exp_map(rotvec: npt.ArrayLike) -> F64:
    """Exact quaternion of a rotation vector (axis * angle): exp(θ/2 · n).

    Uses sin(θ/2)/θ with its series below ``_SMALL_ANGLE`` so a zero rate gives exactly identity."""
    r = _f64(rotvec)
    theta = np.linalg.norm(r, axis=-1, keepdims=True)
    half = 0.5 * theta
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    k = np.where(small, 0.5 - theta * theta / 48.0, np.sin(half) / safe)
    return np.concatenate([np.cos(half), k * r], axis=-1)


def log_map(q: npt.ArrayLike) -> F64:
    """Rotation vector of unit quaternion(s), the shorter way round (angle in [0, π])."""
    qn = normalize(q)
    qn = np.where(qn[..., :1] < 0, -qn, qn)
    v = qn[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, qn[..., :1])
    small = s < _SMALL_ANGLE
    k = np.where(small, 2.0, angle / np.where(small, 1.0, s))
    return _f64(k * v)


def angle_between(a: npt.ArrayLike, b: npt.ArrayLike) -> F64:
    """Rotation angle (rad) of a* ⊗ b, robust near 0 and π (atan2 form, no acos of |dot| > 1)."""
    d = mul(conj(a), b)
    s = np.linalg.norm(d[..., 1:], axis=-1)
    return _f64(2.0 * np.arctan2(s, np.abs(d[..., 0])))


def slerp(a: npt.ArrayLike, b: npt.ArrayLike, u: npt.ArrayLike) -> F64:
    """Spherical interpolation a -> b at fraction u in [0, 1], shorter arc, exact at the ends."""
    aa = _f64(a)
    bb = _f64(b)
    uu = _f64(u)
    dot = np.sum(aa * bb, axis=-1, keepdims=True)
    bb = np.where(dot < 0, -bb, bb)
    rel = mul(conj(aa), bb)
    return normalize(mul(aa, exp_map(log_map(rel) * uu[..., None])))


def average(q: npt.ArrayLike) -> F64:
    """The mean rotation of quaternions q [N, 4]: the dominant eigenvector of sum q q^T (Markley et al.,
    "Averaging Quaternions", J. Guidance 30(4), 2007), insensitive to each one's sign; w >= 0."""
    qa = _f64(q)
    w, v = np.linalg.eigh(qa.T @ qa)
    out = _f64(v[:, int(np.argmax(w))])
    return out if out[0] >= 0 else -out


def to_matrix(q: npt.ArrayLike) -> F64:
    """Rotation matrices [..., 3, 3] of quaternion(s), normalised first."""
    return matrix_of_unit(normalize(q))


def matrix_of_unit(q: F64) -> F64:
    """``to_matrix`` for quaternions already of unit norm (not renormalised: the exact entries of q)."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
