"""Pose prediction to a future display time (vectorised so the benchmark can sweep whole trials).

- Constant angular velocity: q ⊗ exp(ω h), the exact exponential map (LibOVR 0.3.2 `OVR_SensorFusion.cpp`'s predictor).
- Constant angular acceleration: ω(τ) = ω + α τ in the head frame, α from a least-squares slope of the
  recent bias-corrected gyro; integrated with a few exact exp-map midpoint steps (exact when α ∥ ω).
- Horizon clamped to [0, 0.1] s (LibOVR 0.4.x); optional LibOVR speed scaling h = min(h, 0.2 s·|ω|/rad).
"""

from __future__ import annotations

import math

import numpy as np

from riftd.core import quat
from riftd.tracking.params import FloatArray

MAX_HORIZON_S = 0.1  # LibOVR 0.4.x Tracking_SensorStateReader.cpp clamp
SPEED_SCALE_S = 0.2  # LibOVR calcPredictedPose: Δt = min(horizon, 0.2·|ω|)
METHODS = ("constant_velocity", "constant_acceleration")
_ACCEL_SUBSTEPS = 4


def clamp_horizon(
    h: FloatArray | float, omega: FloatArray | None = None, speed_scaled: bool = False
) -> FloatArray | float:
    """Horizon(s) in [0, MAX_HORIZON_S]; NaN becomes 0 (no prediction rather than a NaN pose).

    ``h`` is one horizon (s) or [N]; ``omega`` ([3] or [N, 3] rad/s) is needed with ``speed_scaled``. One
    horizon with one rate gives a float (the per-frame call), anything else an array."""
    if np.ndim(h) == 0 and (omega is None or np.ndim(omega) == 1):  # the per-frame call
        x = float(h)
        x = 0.0 if math.isnan(x) else min(max(x, 0.0), MAX_HORIZON_S)
        if speed_scaled and omega is not None:
            x = min(x, SPEED_SCALE_S * math.sqrt(sum(float(v) * float(v) for v in omega)))
        return x
    hs = np.nan_to_num(np.asarray(h, dtype=np.float64), nan=0.0, posinf=MAX_HORIZON_S, neginf=0.0)
    hs = np.clip(hs, 0.0, MAX_HORIZON_S)
    if speed_scaled and omega is not None:
        hs = np.minimum(hs, SPEED_SCALE_S * np.linalg.norm(omega, axis=-1))
    return hs


def delta_constant_velocity(omega: FloatArray, h: FloatArray | float) -> FloatArray:
    """Body-frame rotation(s) [..., 4] over horizon h (s, scalar or [...]) at constant rate omega ([..., 3]
    rad/s)."""
    hs = np.asarray(h, dtype=np.float64)
    return quat.exp_map(np.asarray(omega, dtype=np.float64) * hs[..., None])


def delta_constant_acceleration(omega: FloatArray, alpha: FloatArray, h: FloatArray | float) -> FloatArray:
    """Body-frame rotation(s) [..., 4] over h (s, scalar or [...]) with ω(τ) = ω + α τ (ω, α: [..., 3];
    midpoint exp-map sub-steps)."""
    omega = np.asarray(omega, dtype=np.float64)
    alpha = np.asarray(alpha, dtype=np.float64)
    hs = np.asarray(h, dtype=np.float64)[..., None]
    step = hs / _ACCEL_SUBSTEPS
    d = np.zeros((*np.broadcast_shapes(omega.shape, alpha.shape, hs.shape)[:-1], 4))
    d[..., 0] = 1.0
    for k in range(_ACCEL_SUBSTEPS):
        mid = omega + alpha * (k + 0.5) * step
        d = quat.mul(d, quat.exp_map(mid * step))
    return quat.normalize(d)


def _predict1(q: FloatArray, omega: FloatArray, h: float, alpha: FloatArray | None) -> FloatArray:
    """One pose in plain floats (the per-frame call: ~10x cheaper than the vectorised form)."""
    wx, wy, wz = (float(x) for x in omega)
    if alpha is None:
        d = quat.exp1(wx * h, wy * h, wz * h)
    else:
        ax, ay, az = (float(x) for x in alpha)
        step = h / _ACCEL_SUBSTEPS
        d = np.array([1.0, 0.0, 0.0, 0.0])
        for k in range(_ACCEL_SUBSTEPS):
            u = (k + 0.5) * step
            d = quat.mul1(d, quat.exp1((wx + ax * u) * step, (wy + ay * u) * step, (wz + az * u) * step))
    out: FloatArray = quat.mul1(q, d)
    return out / math.sqrt(float(out @ out))


def predict(
    q: FloatArray,
    omega: FloatArray,
    h: FloatArray | float,
    method: str = "constant_velocity",
    alpha: FloatArray | None = None,
) -> FloatArray:
    """Orientation(s) q ([4] or [N, 4], head -> world) carried ahead by h (s, scalar or [N]) at rate omega
    ([3] or [N, 3] rad/s, head frame); ``constant_acceleration`` needs alpha ([3] or [N, 3] rad/s^2)."""
    if method not in METHODS:
        raise ValueError(f"unknown prediction method {method!r}; expected one of {METHODS}")
    if method == "constant_acceleration" and alpha is None:
        raise ValueError("constant_acceleration needs alpha")
    if np.ndim(q) == 1 and np.ndim(omega) == 1 and np.ndim(h) == 0:
        return _predict1(q, omega, float(h), alpha if method == "constant_acceleration" else None)
    if method == "constant_velocity":
        return quat.normalize(quat.mul(q, delta_constant_velocity(omega, h)))
    if method == "constant_acceleration":
        if alpha is None:
            raise ValueError("constant_acceleration needs alpha")
        return quat.normalize(quat.mul(q, delta_constant_acceleration(omega, alpha, h)))
    raise ValueError(f"unknown prediction method {method!r}; expected one of {METHODS}")


def slope_weights(n: int, ts: float) -> FloatArray:
    """Least-squares slope weights [n] for n equally spaced samples (oldest first): slope = Σ c_k x_k."""
    n = max(2, int(n))
    k = np.arange(n, dtype=np.float64) - (n - 1) / 2.0
    return k / (np.sum(k * k) * ts)


def ls_slope(t: FloatArray, x: FloatArray) -> FloatArray:
    """Least-squares slope dx/dt ([...]) of samples x[k] ([K, ...]) at times t[k] ([K], any spacing); zero if
    degenerate."""
    t = np.asarray(t, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    if len(t) < 2:
        return np.zeros(x.shape[1:])
    tc = t - t.mean()
    den = float(np.sum(tc * tc))
    if not np.isfinite(den) or den <= 0:
        return np.zeros(x.shape[1:])
    slope: FloatArray = np.tensordot(tc, x - x.mean(axis=0), axes=(0, 0)) / den
    return slope


def rolling_slope(x: FloatArray, n: int, ts: float) -> FloatArray:
    """Causal least-squares slope [N, 3] over the last n samples of each row of x ([N, 3], sample time ts);
    the first n-1 rows (incomplete window) get zero."""
    c = slope_weights(n, ts)
    out = np.zeros_like(x, dtype=np.float64)
    if len(x) >= n:
        for axis in range(x.shape[1]):
            out[n - 1 :, axis] = np.convolve(x[:, axis], c[::-1], mode="valid")
    return out
