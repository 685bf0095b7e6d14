"""The report's estimators on synthetic data with known answers."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from riftd.core import quat
from riftd.hil.analysis import fit_mounting, probe_edges, xcorr_lag
from riftd.hil.rig_angles import quat_from_rpy, rig_quat, rpy_from_quat


def test_rpy_round_trip_including_near_gimbal_lock() -> None:
    for rpy in [(10, -5, 3), (-170, 30, 120), (0, 89.9, 0), (45, -60, -45)]:
        back = rpy_from_quat(quat_from_rpy(*rpy))
        assert float(quat.angle_between(quat_from_rpy(*back), quat_from_rpy(*rpy))) < 1e-9


def test_fit_recovers_world_alignment_mounting_and_heading_drift() -> None:
    rng = np.random.default_rng(3)
    t = np.arange(0, 20, 0.01)
    ypr = np.stack([40 * np.sin(0.7 * t), 25 * np.sin(1.3 * t + 1), 20 * np.sin(0.9 * t + 2)], -1)
    q_rig = rig_quat(ypr[:, 0], ypr[:, 1], ypr[:, 2])
    a0, b0 = quat_from_rpy(1.0, -2.0, 73.0), quat_from_rpy(10.0, -5.0, 3.0)
    tau = t - t.mean()
    w0 = np.radians(0.5 / 60)  # 0.5 deg/min heading drift
    yaw = np.stack([np.cos(w0 * tau / 2), 0 * tau, np.sin(w0 * tau / 2), 0 * tau], -1)
    noise = quat.exp_map(rng.normal(0, np.radians(0.05), (t.size, 3)))
    q_trk = quat.mul(quat.mul(yaw, quat.mul(quat.mul(a0, q_rig), b0)), noise)
    a, b, w = fit_mounting(q_trk, q_rig, tau)
    assert np.degrees(float(quat.angle_between(b, b0))) < 0.02
    assert np.degrees(float(quat.angle_between(a, a0))) < 0.02
    assert np.degrees(w) * 60 == pytest.approx(0.5, abs=0.05)


@pytest.mark.parametrize("lag_ms", [0.0, 3.3, 12.0, -7.6])
def test_xcorr_lag_is_sub_sample(lag_ms: float) -> None:
    dt = 0.001
    t = np.arange(0, 8, dt)

    def f(x: NDArray[np.float64]) -> NDArray[np.float64]:
        out: NDArray[np.float64] = np.abs(np.sin(1.1 * x)) + 0.5 * np.abs(np.sin(2.9 * x + 0.3))
        return out

    lag, corr = xcorr_lag(f(t), f(t - lag_ms / 1000), dt)
    assert lag * 1000 == pytest.approx(lag_ms, abs=0.1) and corr > 0.99


def test_probe_edges_time_the_half_level_crossing_after_darkness() -> None:
    t = np.arange(0, 1, 0.0005)
    lit = ((t % 0.2) > 0.1003) & ((t % 0.2) < 0.1023)  # 2 ms flashes every 0.2 s, start at 0.1003
    level = np.where(lit, 3000.0, 200.0)
    edges, thr = probe_edges(t, level)
    assert thr == pytest.approx(1600)
    assert np.allclose(edges, 0.1003 + 0.2 * np.arange(5), atol=0.00026)
    assert probe_edges(t, np.full(t.size, 200.0))[0].size == 0  # never lit: no edges from noise
