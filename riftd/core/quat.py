"""Quaternion algebra for tracking, vectorised over leading axes.

Convention: unit quaternions (w, x, y, z), Hamilton product, ``rotate(q, v) = q ⊗ v ⊗ q*``. An
orientation ``q`` rotates head-frame vectors into the world frame. Body-frame rates compose on the
right: ``q(t+h) = q(t) ⊗ exp(ω h)``.
"""

from __future__ import annotations

import math

import numpy as np

#: Below this rotation angle (rad) the exponential map uses its Taylor series (no 0/0).
_SMALL_ANGLE = 1e-8


def normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s); a zero or non-finite input becomes the identity rather than NaN."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    ok = np.isfinite(n) & (n > 0)
    safe = np.where(ok, n, 1.0)
    out = np.where(ok, q / safe, np.array([1.0, 0.0, 0.0, 0.0]))
    return out


def conj(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b (broadcasts)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim == 1 and b.ndim == 1:  # one pair (every pose published): plain floats, no stack
        return mul1(a.tolist(), b.tolist())
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def mul1(a, b) -> np.ndarray:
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


def exp1(rx: float, ry: float, rz: float) -> np.ndarray:
    """``exp_map`` of one rotation vector in plain floats (same small-angle series)."""
    theta = math.sqrt(rx * rx + ry * ry + rz * rz)
    k = 0.5 - theta * theta / 48.0 if theta < _SMALL_ANGLE else math.sin(0.5 * theta) / theta
    return np.array([math.cos(0.5 * theta), k * rx, k * ry, k * rz])


def rotate1(q, v) -> np.ndarray:
    """``rotate`` for one quaternion and one vector in plain floats."""
    w, x, y, z = q
    vx, vy, vz = v
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return np.array(
        [vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx)]
    )


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vector(s) v by unit quaternion(s) q (v' = q v q*), without building matrices."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def from_axis_angle(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    axis = axis / np.where(n > 0, n, 1.0)
    half = 0.5 * np.asarray(angle, dtype=np.float64)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)


def exp_map(rotvec: np.ndarray) -> np.ndarray:
    """Exact quaternion of a rotation vector (axis * angle): exp(θ/2 · n).

    Uses sin(θ/2)/θ with its series below ``_SMALL_ANGLE`` so a zero rate gives exactly identity."""
    r = np.asarray(rotvec, dtype=np.float64)
    theta = np.linalg.norm(r, axis=-1, keepdims=True)
    half = 0.5 * theta
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    k = np.where(small, 0.5 - theta * theta / 48.0, np.sin(half) / safe)
    return np.concatenate([np.cos(half), k * r], axis=-1)


def log_map(q: np.ndarray) -> np.ndarray:
    """Rotation vector of unit quaternion(s), the shorter way round (angle in [0, π])."""
    q = normalize(q)
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    small = s < _SMALL_ANGLE
    k = np.where(small, 2.0, angle / np.where(small, 1.0, s))
    return k * v


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) of a* ⊗ b, robust near 0 and π (atan2 form, no acos of |dot| > 1)."""
    d = mul(conj(a), b)
    s = np.linalg.norm(d[..., 1:], axis=-1)
    return 2.0 * np.arctan2(s, np.abs(d[..., 0]))


def slerp(a: np.ndarray, b: np.ndarray, u: np.ndarray | float) -> np.ndarray:
    """Spherical interpolation a -> b at fraction u in [0, 1], shorter arc, exact at the ends."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    rel = mul(conj(a), b)
    return normalize(mul(a, exp_map(log_map(rel) * u[..., None])))


def to_matrix(q: np.ndarray) -> np.ndarray:
    q = normalize(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
