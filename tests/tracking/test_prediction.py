"""Prediction (exact for constant rate), horizon clamps, LibOVR speed scaling, the LS slope."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import ArrayLike

from riftd.core import quat
from riftd.tracking import Tracker, prediction

from .helpers import angle_deg, still


def _turning(rate_vec: ArrayLike, n: int = 500) -> Tracker:
    trk = Tracker("6d")
    trk.update(still(500))
    s = still(n, gyro=rate_vec, t0=0.5)
    # consistent accelerometer for a yaw-only turn is unchanged; keep pitch/roll rates off here
    trk.update(s)
    return trk


def test_constant_velocity_prediction_is_exact() -> None:
    w = math.radians(300.0)
    trk = _turning((0.0, w, 0.0))
    q0 = trk.orientation
    omega = trk.angular_velocity  # bias-corrected gyro: VQF's bias estimate is ~1e-5 rad/s here
    assert omega[1] == pytest.approx(w, abs=1e-4)
    for h in (0.0, 0.01, 0.05, 0.1):
        p = trk.predict(trk.t + h)
        n = np.linalg.norm(omega)
        expected = quat.mul(q0, quat.from_axis_angle(omega / n, n * h))
        assert angle_deg(p.q, expected) < 1e-9
        assert p.t == pytest.approx(trk.t + h)
        assert p.predicted == (h > 0)


def test_prediction_exact_for_arbitrary_axis_exp_map() -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        omega = rng.normal(size=3) * 20.0  # up to ~ 2000 °/s
        q = quat.normalize(rng.normal(size=4))
        h = rng.uniform(0, 0.1)
        got = prediction.predict(q, omega, h)
        # reference: many tiny steps of the same constant rate
        ref = q
        for _ in range(1000):
            ref = quat.mul(ref, quat.exp_map(omega * h / 1000))
        assert angle_deg(got, ref) < 1e-7


def test_horizon_clamped_to_0_100ms() -> None:
    trk = _turning((0.0, math.radians(100.0), 0.0))
    assert trk.predict(trk.t + 5.0).t == pytest.approx(trk.t + 0.1)
    past = trk.predict(trk.t - 1.0)
    assert past.t == pytest.approx(trk.t) and not past.predicted
    assert angle_deg(trk.predict(trk.t + float("nan")).q, trk.orientation) < 1e-9


def test_speed_scaled_horizon_libovr() -> None:
    w = 0.05  # rad/s: 0.2 s * 0.05 = 10 ms < 50 ms requested
    trk = _turning((0.0, w, 0.0))
    p = trk.predict(trk.t + 0.05, speed_scaled=True)
    assert p.t - trk.t == pytest.approx(0.2 * w, rel=1e-3)
    fast = _turning((0.0, 3.0, 0.0))
    assert fast.predict(fast.t + 0.05, speed_scaled=True).t - fast.t == pytest.approx(0.05)


def test_constant_acceleration_exact_when_parallel() -> None:
    w0, a = 2.0, 40.0  # rad/s, rad/s^2 about +Y
    h = 0.05
    d = prediction.delta_constant_acceleration(np.array([0, w0, 0.0]), np.array([0, a, 0.0]), h)
    expected = quat.from_axis_angle(np.array([0, 1, 0]), w0 * h + 0.5 * a * h * h)
    assert angle_deg(d, expected) < 1e-9


def test_constant_acceleration_from_tracker_history() -> None:
    trk = Tracker("6d")
    trk.update(still(500))
    alpha = 20.0
    n = 300
    s = still(n, t0=0.5)
    s["gyro"][:, 1] = alpha * (np.arange(n) / 1000.0)
    trk.update(s)
    est = trk.angular_acceleration()
    assert est[1] == pytest.approx(alpha, rel=0.02)
    h = 0.03
    w_now = trk.angular_velocity[1]
    p = trk.predict(trk.t + h, method="constant_acceleration")
    expected = quat.mul(
        trk.orientation, quat.from_axis_angle(np.array([0, 1, 0]), w_now * h + 0.5 * alpha * h * h)
    )
    assert angle_deg(p.q, expected) < 0.01
    cv = trk.predict(trk.t + h)
    assert angle_deg(cv.q, expected) > 0.1  # the variant matters here
    with pytest.raises(ValueError):
        trk.predict(trk.t + h, method="magic")


def test_rolling_slope_matches_ls_slope() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 3))
    ts = 0.0035
    r = prediction.rolling_slope(x, 5, ts)
    for k in range(4, 50):
        t = np.arange(5, dtype=np.float64) * ts
        assert np.allclose(r[k], prediction.ls_slope(t, x[k - 4 : k + 1]))
    assert np.all(r[:4] == 0)
