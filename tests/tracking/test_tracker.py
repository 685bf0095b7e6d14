"""The Tracker's own behaviour: recenter, argument checks, what process returns, readers on other
threads."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from riftd.core import quat
from riftd.tracking import Tracker, frames

from .helpers import angle_deg, still


def test_recenter_zeroes_yaw_keeps_pitch() -> None:
    trk = Tracker("6d")
    pitch = math.radians(20.0)
    q_true = quat.mul(
        quat.from_axis_angle(np.array([0, 1, 0]), math.radians(70.0)),
        quat.from_axis_angle(np.array([1, 0, 0]), pitch),
    )
    acc = quat.rotate(quat.conj(q_true), np.array([0, 9.80665, 0]))
    trk.update(still(2000, accel=acc))
    trk.update(
        still(
            500,
            accel=acc,
            gyro=quat.rotate(quat.conj(q_true), np.array([0, math.radians(70.0) * 2, 0])),
            t0=2.0,
        )
    )
    assert abs(math.degrees(float(frames.yaw_of(trk.orientation)))) > 30
    trk.recenter()
    q = trk.orientation
    assert abs(math.degrees(float(frames.yaw_of(q)))) < 1e-6
    fwd = quat.rotate(q, np.array([0, 0, -1.0]))
    assert math.degrees(math.asin(fwd[1])) == pytest.approx(20.0, abs=0.2)
    # history and prediction use the same recentered frame
    assert angle_deg(trk.pose_at(trk.t).q, q) < 1e-9
    assert angle_deg(trk.predict(trk.t).q, q) < 1e-9


def test_constructor_validation() -> None:
    with pytest.raises(ValueError):
        Tracker("7d")
    with pytest.raises(ValueError):
        Tracker(rate_hz=0.0)
    with pytest.raises(ValueError):
        Tracker(history_s=float("nan"))


def test_concurrent_readers_see_consistent_state() -> None:

    trk = Tracker("6d")
    trk.update(still(100))
    errors: list[Exception] = []
    stop = threading.Event()

    def reader() -> None:
        while not stop.is_set():
            try:
                p = trk.pose_at(trk.t - 0.05)
                f = trk.predict(trk.t + 0.02, method="constant_acceleration")
                assert np.all(np.isfinite(p.q)) and np.all(np.isfinite(f.q))
            except Exception as exc:  # surfaced below
                errors.append(exc)
                return

    th = threading.Thread(target=reader)
    th.start()
    for k in range(300):
        trk.update(still(2, gyro=(0.0, 2.0, 0.0), t0=0.1 + 0.002 * k))
    stop.set()
    th.join()
    assert not errors
    assert trk.counters["fused"] == 700


def test_process_returns_one_orientation_per_sample_or_nothing() -> None:
    trk = Tracker("6d")
    assert trk.process(still(0)).shape == (0, 4)
    assert trk.process(still(20), want_output=False) is None
    q = trk.process(still(5, t0=0.02))  # the scalar path
    assert q.shape == (5, 4) and np.allclose(q[-1], trk.orientation)
    q = trk.process(still(50, t0=0.025))  # the vectorised path
    assert q.shape == (50, 4) and np.allclose(q[-1], trk.orientation)
    assert trk.counters["samples"] == trk.counters["fused"] == 75
