"""Recovery around faults: the bias frozen through gyro saturation, re-seeds, the 9D heading re-arm, and the
tracker's last resort when VQF's estimate goes non-finite (which the guards make unreachable otherwise,
so it is injected here)."""

from __future__ import annotations

import numpy as np
import pytest

from riftd.tracking import Tracker
from riftd.tracking.params import COUNTER_NAMES, FloatArray
from riftd.tracking.recovery import HEADING_REARM_WINDOW_S, Recovery
from riftd.tracking.vqf_filter import BatchResult, VqfFilter

from .helpers import still


def _settled(nine_d: bool) -> VqfFilter:
    f = VqfFilter(0.001, nine_d)
    s = still(3000, gyro=(0.01, -0.02, 0.005))
    c = np.ascontiguousarray
    f.step_batch(c(s["gyro"]), c(s["accel"]), c(s["mag"]) * 100.0)
    return f


def test_the_bias_learnt_before_saturation_is_restored_after_it() -> None:
    f = _settled(False)
    counters = dict.fromkeys(COUNTER_NAMES, 0)
    rec = Recovery(1000.0, True, counters)
    before = f.bias_state()
    rec.enter_saturation(f)
    assert (rec.saturated, counters["saturation_events"]) == (True, 1)
    f.set_bias_state(np.array([1.0, 1.0, 1.0]), np.eye(3).ravel())  # what a wrong inclination would teach
    rec.leave_saturation(f)
    assert (rec.saturated, rec.pending_reseed) == (False, True)
    for got, want in zip(f.bias_state(), before, strict=True):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize(("nine_d", "heading"), [(False, True), (True, True), (True, False)])
def test_reseed_counts_and_arms_the_heading_in_9d_only(nine_d: bool, heading: bool) -> None:
    counters = dict.fromkeys(COUNTER_NAMES, 0)
    rec = Recovery(1000.0, heading, counters)
    rec.pending_reseed = True
    rec.reseed(_settled(nine_d))
    assert not rec.pending_reseed and counters["recoveries"] == 1
    assert rec.heading_left == (int(HEADING_REARM_WINDOW_S * 1000.0) if nine_d and heading else 0)


def test_the_heading_rearm_waits_for_an_undisturbed_field() -> None:
    f = _settled(True)
    rec = Recovery(1000.0, True, dict.fromkeys(COUNTER_NAMES, 0))
    rec.reseed(f)
    left = rec.heading_left
    rec.after_steps(f, 20, mag_disturbed=True)
    assert rec.heading_left == left - 20  # still waiting
    rec.after_steps(f, 1, mag_disturbed=False)
    assert rec.heading_left == 0


@pytest.mark.parametrize("batch", [None, 2])  # the vectorised path, the scalar path
def test_a_non_finite_estimate_restores_the_last_good_state(
    monkeypatch: pytest.MonkeyPatch, batch: int | None
) -> None:
    s = still(3000, gyro=(0.0, 0.5, 0.0))
    trk = Tracker("6d")
    trk.update(s[:1000])
    good = trk.orientation
    fail = {"left": 1}
    real_step, real_batch = VqfFilter.step, VqfFilter.step_batch

    def step(self: VqfFilter, g: FloatArray, a: FloatArray, m: FloatArray) -> tuple[FloatArray, FloatArray]:
        q, b = real_step(self, g, a, m)
        if fail["left"]:
            fail["left"] -= 1
            return np.full(4, np.nan), b
        return q, b

    def step_batch(self: VqfFilter, g: FloatArray, a: FloatArray, m: FloatArray) -> BatchResult:
        r = real_batch(self, g, a, m)
        if fail["left"]:
            fail["left"] -= 1
            return BatchResult(np.full_like(r.quat, np.nan), r.bias, r.mag_disturbed)
        return r

    monkeypatch.setattr(VqfFilter, "step", step)
    monkeypatch.setattr(VqfFilter, "step_batch", step_batch)
    rest = s[1000:]
    size = 1000 if batch is None else batch
    q = np.concatenate([trk.process(rest[k : k + size]) for k in range(0, len(rest), size)])
    c = trk.counters
    assert fail["left"] == 0 and c["estimator_resets"] == 1 and c["fused"] == 3000
    assert np.all(np.isfinite(q)) and np.all(np.abs(np.linalg.norm(q, axis=1) - 1.0) < 1e-9)
    first = 1000 if batch is None else 1  # the failed call's outputs hold the last good orientation
    np.testing.assert_allclose(q[:first], np.tile(good, (first, 1)), atol=1e-12)
    assert not np.allclose(q[-1], good)  # and the estimator goes on from there
