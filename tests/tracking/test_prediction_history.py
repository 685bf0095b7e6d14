"""Prediction (exact for constant rate), horizon clamps, LibOVR speed scaling, history slerp,
recenter and the neck model."""

import math

import numpy as np
import pytest

from riftd.core import quat
from riftd.tracking import NeckModel, PoseOutOfWindow, Tracker, frames, prediction

from .helpers import still


def _deg(a, b):
    return math.degrees(float(quat.angle_between(a, b)))


def _turning(rate_vec, n=500):
    trk = Tracker("6d")
    trk.update(still(500))
    s = still(n, gyro=rate_vec, t0=0.5)
    # consistent accelerometer for a yaw-only turn is unchanged; keep pitch/roll rates off here
    trk.update(s)
    return trk


def test_constant_velocity_prediction_is_exact():
    w = math.radians(300.0)
    trk = _turning((0.0, w, 0.0))
    q0 = trk.orientation
    omega = trk.angular_velocity  # bias-corrected gyro: VQF's bias estimate is ~1e-5 rad/s here
    assert omega[1] == pytest.approx(w, abs=1e-4)
    for h in (0.0, 0.01, 0.05, 0.1):
        p = trk.predict(trk.t + h)
        n = np.linalg.norm(omega)
        expected = quat.mul(q0, quat.from_axis_angle(omega / n, n * h))
        assert _deg(p.q, expected) < 1e-9
        assert p.t == pytest.approx(trk.t + h)
        assert p.predicted == (h > 0)


def test_prediction_exact_for_arbitrary_axis_exp_map():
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
        assert _deg(got, ref) < 1e-7


def test_horizon_clamped_to_0_100ms():
    trk = _turning((0.0, math.radians(100.0), 0.0))
    assert trk.predict(trk.t + 5.0).t == pytest.approx(trk.t + 0.1)
    past = trk.predict(trk.t - 1.0)
    assert past.t == pytest.approx(trk.t) and not past.predicted
    assert _deg(trk.predict(trk.t + float("nan")).q, trk.orientation) < 1e-9


def test_speed_scaled_horizon_libovr():
    w = 0.05  # rad/s: 0.2 s * 0.05 = 10 ms < 50 ms requested
    trk = _turning((0.0, w, 0.0))
    p = trk.predict(trk.t + 0.05, speed_scaled=True)
    assert p.t - trk.t == pytest.approx(0.2 * w, rel=1e-3)
    fast = _turning((0.0, 3.0, 0.0))
    assert fast.predict(fast.t + 0.05, speed_scaled=True).t - fast.t == pytest.approx(0.05)


def test_constant_acceleration_exact_when_parallel():
    w0, a = 2.0, 40.0  # rad/s, rad/s^2 about +Y
    h = 0.05
    d = prediction.delta_constant_acceleration(np.array([0, w0, 0.0]), np.array([0, a, 0.0]), h)
    expected = quat.from_axis_angle([0, 1, 0], w0 * h + 0.5 * a * h * h)
    assert _deg(d, expected) < 1e-9


def test_constant_acceleration_from_tracker_history():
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
    expected = quat.mul(trk.orientation, quat.from_axis_angle([0, 1, 0], w_now * h + 0.5 * alpha * h * h))
    assert _deg(p.q, expected) < 0.01
    cv = trk.predict(trk.t + h)
    assert _deg(cv.q, expected) > 0.1  # the variant matters here
    with pytest.raises(ValueError):
        trk.predict(trk.t + h, method="magic")


def test_rolling_slope_matches_ls_slope():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 3))
    ts = 0.0035
    r = prediction.rolling_slope(x, 5, ts)
    for k in range(4, 50):
        t = np.arange(5) * ts
        assert np.allclose(r[k], prediction.ls_slope(t, x[k - 4 : k + 1]))
    assert np.all(r[:4] == 0)


def test_history_slerp_and_clamps():
    w = math.radians(90.0)
    trk = Tracker("6d", history_s=1.0)
    trk.update(still(3000, gyro=(0.0, w, 0.0)))
    t_last = trk.t
    # halfway between samples: the yaw is linear in time
    t_q = t_last - 0.2005
    p = trk.pose_at(t_q)
    assert not p.predicted
    assert _deg(p.q, quat.mul(trk.orientation, quat.from_axis_angle([0, 1, 0], -w * 0.2005))) < 0.01
    assert p.angular_velocity[1] == pytest.approx(w, abs=0.01)
    # the oldest kept pose (about 1 s back) is still answered
    oldest = float(trk.history.t[0])
    assert t_last - 1.01 < oldest < t_last - 0.99
    old = trk.pose_at(oldest)
    assert (
        _deg(old.q, quat.mul(trk.orientation, quat.from_axis_angle([0, 1, 0], -w * (t_last - oldest)))) < 0.01
    )
    # future: prediction, up to the clamp
    assert trk.pose_at(t_last + 0.02).predicted
    assert trk.pose_at(t_last + prediction.MAX_HORIZON_S).predicted


@pytest.mark.parametrize("ahead", [-10.0, -1.5, 0.1001, 5.0])
def test_pose_outside_the_window_is_an_error_that_names_the_window(ahead):
    trk = Tracker("6d", history_s=1.0)
    trk.update(still(3000, gyro=(0.0, 0.5, 0.0), t0=40.0))
    t_last, oldest = trk.t, float(trk.history.t[0])
    with pytest.raises(PoseOutOfWindow) as info:
        trk.pose_at(t_last + ahead)
    e = info.value
    assert e.oldest == pytest.approx(oldest) and e.newest == pytest.approx(t_last)
    assert e.latest == pytest.approx(t_last + prediction.MAX_HORIZON_S)
    assert f"{oldest:.6f}" in str(e) and f"{t_last:.6f}" in str(e)
    assert ("older" in str(e)) == (ahead < 0)
    assert set(e.window()) == {"oldest_t", "newest_t", "latest_at"}


def test_history_extend_compacts_and_keeps_order():
    from riftd.tracking.history import PoseHistory

    h = PoseHistory(5)
    for k in range(23):
        h.extend(np.array([float(k)]), np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3)))
    assert list(h.t) == [18.0, 19.0, 20.0, 21.0, 22.0]
    h.extend(np.arange(100.0, 112.0), np.tile([1.0, 0, 0, 0], (12, 1)), np.zeros((12, 3)))
    assert list(h.t) == [107.0, 108.0, 109.0, 110.0, 111.0]


def test_recenter_zeroes_yaw_keeps_pitch():
    trk = Tracker("6d")
    pitch = math.radians(20.0)
    q_true = quat.mul(
        quat.from_axis_angle([0, 1, 0], math.radians(70.0)), quat.from_axis_angle([1, 0, 0], pitch)
    )
    acc = quat.rotate(quat.conj(q_true), [0, 9.80665, 0])
    trk.update(still(2000, accel=acc))
    trk.update(
        still(500, accel=acc, gyro=quat.rotate(quat.conj(q_true), [0, math.radians(70.0) * 2, 0]), t0=2.0)
    )
    assert abs(math.degrees(float(frames.yaw_of(trk.orientation)))) > 30
    trk.recenter()
    q = trk.orientation
    assert abs(math.degrees(float(frames.yaw_of(q)))) < 1e-6
    fwd = quat.rotate(q, [0, 0, -1.0])
    assert math.degrees(math.asin(fwd[1])) == pytest.approx(20.0, abs=0.2)
    # history and prediction use the same recentered frame
    assert _deg(trk.pose_at(trk.t).q, q) < 1e-9
    assert _deg(trk.predict(trk.t).q, q) < 1e-9


def test_neck_model_eye_positions():
    neck = NeckModel()
    left, right = neck.eye_positions(np.array([1.0, 0, 0, 0]))
    assert np.allclose(left, [-0.032, 0.075, -0.0805]) and np.allclose(right, [0.032, 0.075, -0.0805])
    # yawed 90° left: the eyes are now toward world -X, the right eye in front (-Z side is... -X forward)
    q = quat.from_axis_angle([0, 1, 0], math.pi / 2)
    left, right = Tracker("6d", neck=NeckModel(ipd_m=0.07)).eye_positions(q)
    assert np.allclose(0.5 * (left + right), [-0.0805, 0.075, 0.0])
    assert np.linalg.norm(right - left) == pytest.approx(0.07)
    assert np.allclose(right - left, [0, 0, -0.07])
    l2, _ = neck.eye_positions(q, ipd_m=0.06)
    assert np.linalg.norm(l2 - 0.5 * (left + right)) == pytest.approx(0.03)
    with pytest.raises(ValueError):
        neck.eye_positions(q, ipd_m=float("nan"))


def test_constructor_validation():
    with pytest.raises(ValueError):
        Tracker("7d")
    with pytest.raises(ValueError):
        Tracker(rate_hz=0.0)
    with pytest.raises(ValueError):
        Tracker(history_s=float("nan"))


def test_concurrent_readers_see_consistent_state():
    import threading

    trk = Tracker("6d")
    trk.update(still(100))
    errors = []
    stop = threading.Event()

    def reader():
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
