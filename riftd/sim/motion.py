"""Synthetic IMU streams with exact truth, and the extreme cases of docs/tracking.md ("Reference constants and extreme inputs").

Truth is defined the way an exact strapdown integrator sees the data: sample k carries the rate held
over (t_{k-1}, t_k], so q_k = q_{k-1} ⊗ exp(ω_k Ts) exactly (float64, renormalised). Accelerometer =
specific force of a head at rest in translation (R^T (0, g, 0)), magnetometer = R^T m_world. Noise levels
follow docs/tracking.md (0.003 rad/s gyro, 0.03 m/s² acc, 0.003 gauss = 0.3 µT mag).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from riftd.core import quat
from riftd.core.sensor import SAMPLE_DTYPE, STANDARD_GRAVITY
from riftd.tracking import frames

G = STANDARD_GRAVITY
#: Earth field in world (east, up, south) gauss: the field (0, 18, −46) µT in east-north-up.
MAG_WORLD_GAUSS = np.array([0.0, -0.46, -0.18])
DK2_GYRO_RANGE = math.radians(2000.0)


@dataclass
class Stream:
    samples: np.ndarray  # SAMPLE_DTYPE as a driver would deliver it (may contain the injected faults)
    t_true: np.ndarray  # truth time grid (every nominal sample time, also where samples are missing)
    q_true: np.ndarray  # head -> world at t_true
    event: tuple[float, float] = (0.0, 0.0)  # start and end of the injected event, device s
    info: dict[str, object] = field(default_factory=dict)


def integrate_truth(omega: np.ndarray, ts: float, q0: np.ndarray | None = None) -> np.ndarray:
    """q_k = q_{k-1} ⊗ exp(ω_k ts), q_{-1} = q0 (exact exp map, renormalised)."""
    q = np.array([1.0, 0.0, 0.0, 0.0]) if q0 is None else quat.normalize(q0)
    steps = quat.exp_map(omega * ts)
    out = np.empty((len(omega), 4))
    for k in range(len(omega)):
        q = quat.mul(q, steps[k])
        q /= math.sqrt(float(q @ q))
        out[k] = q
    return out


def head_rates(t: np.ndarray, seed: int = 0, scale_dps: float = 60.0) -> np.ndarray:
    """Smooth head-like body rates: a few sinusoids per axis, yaw strongest (rad/s)."""
    rng = np.random.default_rng(seed)
    w = np.zeros((len(t), 3))
    weights = (0.5, 1.0, 0.35)  # pitch, yaw, roll
    for axis, wt in enumerate(weights):
        for _ in range(3):
            f = rng.uniform(0.1, 1.2)
            ph = rng.uniform(0, 2 * math.pi)
            w[:, axis] += wt * math.radians(scale_dps) / 3 * np.sin(2 * math.pi * f * t + ph)
    return w


def make_samples(
    t: np.ndarray,
    omega: np.ndarray,
    q: np.ndarray,
    seed: int = 0,
    noise: bool = True,
    mag_world: np.ndarray = MAG_WORLD_GAUSS,
) -> np.ndarray:
    rng = np.random.default_rng(seed + 1)
    s = np.zeros(len(t), SAMPLE_DTYPE)
    s["t_device_s"] = t
    s["t_host_s"] = t
    s["sample_count"] = np.arange(len(t))
    qc = quat.conj(q)
    s["gyro"] = omega
    s["accel"] = quat.rotate(qc, np.array([0.0, G, 0.0]))
    s["mag"] = quat.rotate(qc, mag_world)
    if noise:
        s["gyro"] += rng.normal(0, 0.003, (len(t), 3))
        s["accel"] += rng.normal(0, 0.03, (len(t), 3))
        s["mag"] += rng.normal(0, 0.003, (len(t), 3))
    s["temperature_c"] = 30.0
    return s


def motion(
    seconds: float, rate_hz: float = 1000.0, seed: int = 0, scale_dps: float = 60.0, noise: bool = True
) -> Stream:
    """Head-like motion with exact truth."""
    n = round(seconds * rate_hz)
    t = np.arange(n) / rate_hz
    omega = head_rates(t, seed, scale_dps)
    q = integrate_truth(omega, 1.0 / rate_hz)
    return Stream(make_samples(t, omega, q, seed, noise), t, q)


# ---- extreme cases ---------------------------------------------------------------------------------

WARMUP_S = 10.0
AFTER_S = 10.0


def _swings(t: np.ndarray) -> np.ndarray:
    """±45 °/s yaw swings (warm-up: VQF takes a magnetic reference only while turning)."""
    w = np.zeros((len(t), 3))
    w[:, 1] = math.radians(45.0) * np.sign(np.sin(2 * math.pi * 0.25 * t + 1e-9))
    return w


def _case(
    event_s: float, dur_s: float, rate_hz: float, rate_fn: Callable[[np.ndarray], np.ndarray] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    n = round((WARMUP_S + dur_s + AFTER_S) * rate_hz)
    t = np.arange(n) / rate_hz
    w = _swings(t)
    w[t >= event_s] = 0.0
    if rate_fn is not None:
        ev = (t >= event_s) & (t < event_s + dur_s)
        w[ev] = rate_fn(t[ev] - event_s)
    return t, w


def extreme_case(name: str, rate_hz: float = 1000.0, seed: int = 0) -> Stream:
    """One named stiff or extreme stream (see EXTREME_CASES) with its exact truth."""
    ev = WARMUP_S
    dur = 0.0
    rate_fn = None
    tilt_axis = np.array([1.0, 1.0, 0.5]) / math.sqrt(2.25)
    if name in ("yaw_burst", "clipped_burst", "high_rate"):
        dur = {"yaw_burst": 0.5, "clipped_burst": 0.3, "high_rate": 2.0}[name]
        # clipped_burst: 3500 °/s about a tilted axis = (2333, 2333, 1167) °/s, clipped per axis at 2000
        dps = {"yaw_burst": 1900.0, "clipped_burst": 3500.0, "high_rate": 1800.0}[name]
        axis = tilt_axis if name == "clipped_burst" else np.array([0.0, 1.0, 0.0])

        def rate_fn(tt: np.ndarray, dps: float = dps, axis: np.ndarray = axis) -> np.ndarray:
            return np.outer(np.ones_like(tt), axis * math.radians(dps))
    elif name in ("gap_short", "gap_long"):
        dur = 0.4 if name == "gap_short" else 3.0
    elif name in ("freefall", "accel_tiny", "mag_zero"):
        dur = 0.3
    elif name == "mag_disturbed":
        dur = 2.0
    if name not in EXTREME_CASES:
        raise ValueError(f"unknown extreme case {name!r}; expected one of {EXTREME_CASES}")
    t, w = _case(ev, dur, rate_hz, rate_fn)
    if name in ("gap_short", "gap_long"):  # turning at 100 °/s from 1 s before to 1 s after the gap
        w[(t >= ev - 1.0) & (t < ev + dur + 1.0)] = [0.0, math.radians(100.0), 0.0]
    q = integrate_truth(w, 1.0 / rate_hz)
    s = make_samples(t, w, q, seed)
    k = round(ev * rate_hz)
    span = slice(k, k + round(dur * rate_hz))
    if name == "nan_gyro":
        s["gyro"][k] = np.nan
    elif name == "inf_gyro":
        s["gyro"][k, 0] = np.inf
    elif name == "nan_accel":
        s["accel"][k] = np.nan
    elif name == "nan_mag":
        s["mag"][k] = np.nan
    elif name == "nan_accel_start":
        s["accel"][int(rate_hz)] = np.nan
    elif name == "nan_all":
        for ch in ("gyro", "accel", "mag"):
            s[ch][k : k + 5] = np.nan
    elif name == "freefall":
        s["accel"][span] = 0.0
    elif name == "accel_tiny":
        s["accel"][span] = 1e-12
    elif name == "mag_zero":
        s["mag"][span] = 0.0
    elif name == "mag_disturbed":
        s["mag"][span] += np.array([0.6, 0.0, 0.0])  # 60 µT east-ish in head frame
    elif name == "clipped_burst":
        s["gyro"][span] = np.clip(s["gyro"][span], -DK2_GYRO_RANGE, DK2_GYRO_RANGE)
    elif name in ("gap_short", "gap_long"):
        keep = np.ones(len(s), bool)
        keep[span] = False
        s = s[keep]
    elif name == "duplicate":
        s = np.insert(s, k, s[k - 1])
    elif name == "dt_zero":
        s["t_device_s"][k] = s["t_device_s"][k - 1]
    elif name == "out_of_order":
        s[[k, k + 1]] = s[[k + 1, k]]
    elif name == "time_wrap":
        s["t_device_s"][k:] -= 2.0**32 * 1e-6
    elif name == "time_nan":
        s["t_device_s"][k] = np.nan
    return Stream(s, t, q, (ev, ev + dur), {"name": name})


EXTREME_CASES = (
    "baseline",
    "nan_gyro",
    "inf_gyro",
    "nan_accel",
    "nan_mag",
    "nan_accel_start",
    "nan_all",
    "freefall",
    "accel_tiny",
    "mag_zero",
    "mag_disturbed",
    "gap_short",
    "gap_long",
    "duplicate",
    "dt_zero",
    "out_of_order",
    "time_wrap",
    "time_nan",
    "yaw_burst",
    "clipped_burst",
    "high_rate",
)


def inclination_error(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Angle (rad) between estimated and true world up seen in the head frame (heading-free)."""
    up = frames.WORLD_UP
    a = quat.rotate(quat.conj(q_est), up)
    b = quat.rotate(quat.conj(q_true), up)
    c = np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)
    s = np.linalg.norm(np.cross(a, b), axis=-1)
    out: np.ndarray = np.arctan2(s, c)
    return out


def heading_free_total(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    return quat.angle_between(q_est, q_true)


# ---- fast translation (accelerometer saturation) ----------------------------------------------------


def fast_translation(
    seconds: float = 60.0,
    rate_hz: float = 1000.0,
    seed: int = 4,
    peak_g: float = 10.0,
    burst_s: tuple[float, float] = (1.5, 4.0),
    pause_s: tuple[float, float] = (0.5, 2.0),
) -> Stream:
    """Head rotation (up to ~90 deg/s) with bursts of jerky translation along random, mostly horizontal
    directions: each jab is a sharp half-sine push of 0.6-1.0 x ``peak_g`` lasting 20-40 ms and a slow
    1.5-3 g stop with the same impulse, then the same back, so velocity returns to zero after every move.
    The hard starts exceed the DK2's +-4 g default range and their clipped tops all push one way, which is
    what biases a gravity low-pass (issue: real fast-translation data peaks near 10 g). ``pause_s``: calm
    time between bursts (a short one makes the shaking continuous). The accelerometer is unclipped here:
    clip it with ``np.clip`` at the range under test. Truth as in ``motion``.
    """
    rng = np.random.default_rng(seed)
    n = round(seconds * rate_hz)
    t = np.arange(n) / rate_hz
    omega = head_rates(t, seed, 90.0)
    q = integrate_truth(omega, 1.0 / rate_hz)
    lin = np.zeros((n, 3))

    def push(start: float, dur: float, amp: float, d: np.ndarray) -> None:
        k0, k1 = np.searchsorted(t, (start, start + dur))
        lin[k0:k1] += (amp * np.sin(np.pi * (t[k0:k1] - start) / dur))[:, None] * d

    t0 = 2.0
    while t0 < seconds - 1.0:
        end = t0 + rng.uniform(*burst_s)
        d = rng.normal(size=3)
        d[1] *= 0.3
        d /= np.linalg.norm(d)
        a1, t1 = rng.uniform(0.6, 1.0) * peak_g * G, rng.uniform(0.02, 0.04)
        a2 = rng.uniform(1.5, 3.0) * G
        t2 = a1 * t1 / a2  # equal impulse: the move ends at rest
        while t0 < end:
            push(t0, t1, a1, d)  # out: sharp start, slow stop
            push(t0 + t1, t2, -a2, d)
            push(t0 + t1 + t2 + 0.02, t2, -a2, d)  # back: slow start, sharp stop
            push(t0 + t1 + 2 * t2 + 0.02, t1, a1, d)
            t0 += 2 * (t1 + t2) + 0.04 + rng.uniform(0.0, 0.1)
        t0 += rng.uniform(*pause_s)
    s = make_samples(t, omega, q, seed)
    s["accel"] += quat.rotate(quat.conj(q), lin)
    return Stream(s, t, q, (2.0, seconds), {"name": "fast_translation", "peak_g": peak_g})
