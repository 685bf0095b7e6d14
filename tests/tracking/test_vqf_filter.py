"""The typed VQF wrapper: one step and one batch call agree, a snapshot rolls the estimator back exactly,
and the state edits the tracker relies on do what they say."""

from __future__ import annotations

import math

import numpy as np
import pytest

from riftd.core import quat
from riftd.sim import motion as sy
from riftd.tracking import frames
from riftd.tracking.params import GAUSS_TO_UT, FloatArray
from riftd.tracking.vqf_filter import VqfFilter

TS = 0.001


def _inputs(n: int = 3000) -> tuple[FloatArray, FloatArray, FloatArray]:
    s = sy.motion(n * TS, seed=3, scale_dps=150.0).samples
    c = np.ascontiguousarray
    return c(s["gyro"], np.float64), c(s["accel"], np.float64), c(s["mag"] * GAUSS_TO_UT, np.float64)


@pytest.mark.parametrize("nine_d", [False, True])
def test_step_and_step_batch_agree(nine_d: bool) -> None:
    g, a, m = _inputs(500)
    one, batch = VqfFilter(TS, nine_d), VqfFilter(TS, nine_d)
    steps = [one.step(g[k], a[k], m[k]) for k in range(len(g))]
    r = batch.step_batch(g, a, m)
    np.testing.assert_allclose(np.array([q for q, _ in steps]), r.quat, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.array([b for _, b in steps]), r.bias, rtol=0, atol=1e-12)
    assert r.quat.shape == (500, 4) and r.bias.shape == (500, 3)
    assert (r.mag_disturbed is not None) == nine_d
    if r.mag_disturbed is not None:
        assert r.mag_disturbed.shape == (500,) and one.mag_disturbed == bool(r.mag_disturbed[-1])


def test_6d_ignores_the_magnetometer() -> None:
    g, a, m = _inputs(300)
    q_real = VqfFilter(TS, False).step_batch(g, a, m).quat
    q_garbage = VqfFilter(TS, False).step_batch(g, a, np.full_like(m, np.nan)).quat
    np.testing.assert_array_equal(q_real, q_garbage)
    assert not VqfFilter(TS, False).mag_disturbed


@pytest.mark.parametrize("nine_d", [False, True])
def test_snapshot_and_restore_roll_back_exactly(nine_d: bool) -> None:
    g, a, m = _inputs(600)
    f = VqfFilter(TS, nine_d)
    f.step_batch(g[:300], a[:300], m[:300])
    snap = f.snapshot()
    first = f.step_batch(g[300:], a[300:], m[300:])
    f.restore(snap)
    again = f.step_batch(g[300:], a[300:], m[300:])
    np.testing.assert_array_equal(first.quat, again.quat)
    np.testing.assert_array_equal(first.bias, again.bias)


def test_bias_state_round_trips() -> None:
    g, a, m = _inputs(2000)
    f = VqfFilter(TS, False)
    f.step_batch(g, a, m)
    bias, bias_p = f.bias_state()
    assert bias.shape == (3,) and bias_p.shape == (9,)
    f.set_bias_state(np.array([0.01, -0.02, 0.03]), np.eye(3).ravel() * 0.5)
    b2, p2 = f.bias_state()
    np.testing.assert_array_equal(b2, [0.01, -0.02, 0.03])
    np.testing.assert_array_equal(p2, np.eye(3).ravel() * 0.5)
    bias[0] = 99.0  # copies: editing them leaves the filter alone
    assert f.bias_state()[0][0] == 0.01


def test_restart_inclination_takes_the_next_samples_as_gravity() -> None:
    """Level for 5 s, then tilted 30° about +X with no gyro motion (what a wrong inclination looks like):
    VQF's 3 s low-pass barely moves in 50 ms; after a restart the next samples define the inclination."""
    tilt = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), math.radians(30.0))
    level = np.tile([0.0, 9.80665, 0.0], (5000, 1))
    tilted = np.ascontiguousarray(
        np.tile(quat.rotate(quat.conj(tilt), np.array([0.0, 9.80665, 0.0])), (50, 1))
    )
    zeros = np.zeros((50, 3))

    def pitch_after(restart: bool) -> float:
        f = VqfFilter(TS, False)
        f.step_batch(np.zeros((5000, 3)), level, np.zeros((5000, 3)))
        if restart:
            f.restart_inclination()
        q = frames.world_from_enu(f.step_batch(zeros, tilted, zeros).quat[-1])
        fwd = quat.rotate(q, np.array([0.0, 0.0, -1.0]))
        return math.degrees(math.asin(float(fwd[1])))

    assert abs(pitch_after(False)) < 3.0
    assert pitch_after(True) == pytest.approx(30.0, abs=1.0)


def test_reset_starts_at_the_given_orientation() -> None:
    q0 = quat.normalize(np.array([0.9, 0.1, -0.3, 0.2]))
    f = VqfFilter(TS, False)
    f.step_batch(*_inputs(200))
    f.reset(q0)
    q, bias = f.step(np.zeros(3), np.zeros(3), np.zeros(3))  # a gyro-only step at rest: no change
    assert math.degrees(float(quat.angle_between(q, q0))) < 1e-9
    np.testing.assert_array_equal(bias, np.zeros(3))


def test_rearm_heading_converges_9d_heading_again() -> None:
    """After heading has settled, the field turns by 60° (as if the world were rotated): without a re-arm
    VQF's slow magnetometer gain (tau 9 s) follows a little in 1 s; re-armed, it follows at once."""
    rest_g = np.zeros((1000, 3))
    rest_a = np.tile([0.0, 0.0, 9.80665], (1000, 1))  # sensor (ENU-like input) at rest, z up
    field = np.array([20.0, 5.0, -40.0])
    turned = quat.rotate(quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), math.radians(60.0)), field)

    def heading_change(rearm: bool) -> float:
        f = VqfFilter(TS, True)
        f.step_batch(np.zeros((5000, 3)), np.tile([0.0, 0.0, 9.80665], (5000, 1)), np.tile(field, (5000, 1)))
        before = f.step_batch(rest_g[:1], rest_a[:1], np.tile(field, (1, 1))).quat[-1]
        if rearm:
            f.rearm_heading()
        after = f.step_batch(rest_g, rest_a, np.ascontiguousarray(np.tile(turned, (1000, 1)))).quat[-1]
        return math.degrees(float(quat.angle_between(before, after)))

    assert heading_change(False) < 30.0
    assert heading_change(True) == pytest.approx(60.0, abs=5.0)
