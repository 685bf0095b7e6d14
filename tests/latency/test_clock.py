"""Host <-> device clock mapping: skew and offset through one-sided jitter, drift, stalls, clock jumps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from riftd.latency import ClockEstimator
from riftd.sim.device_clock import DeviceClock
from riftd.sim.latency_headset import TransportJitter
from riftd.tracking.params import FloatArray


def _pairs(
    clock: DeviceClock, seconds: float, jitter: TransportJitter, seed: int = 1
) -> tuple[FloatArray, FloatArray]:
    """Device times every 1 ms for ``seconds`` and their host arrival times through ``jitter``."""
    rng = np.random.default_rng(seed)
    t_dev = np.arange(0.0, seconds, 1e-3)
    return t_dev, jitter.delays(np.asarray(clock.host(t_dev)), rng)


def test_clock_estimator_tracks_skew_and_offset_through_one_sided_jitter() -> None:
    clock = DeviceClock(host0=5000.0, skew=120e-6)
    jitter = TransportJitter(min_s=100e-6, mean_s=500e-6, spike_p=0.05, spike_s=8e-3)
    t_dev, t_host = _pairs(clock, 30.0, jitter)
    est = ClockEstimator(window_s=20.0)
    for sl in np.array_split(np.arange(t_dev.size), 60):  # fed in batches, as the reader thread does
        est.update(t_dev[sl], t_host[sl])
    probe = np.linspace(15.0, 30.0, 50)
    err = np.asarray(est.to_host(probe)) - np.asarray(clock.host(probe))
    # Error = the fixed minimum transport delay (100 us) + a little: far below 1 ms.
    assert np.all(err > 0) and np.all(err < 250e-6), err
    # The host clock runs 1/(1+skew) per device second.
    assert est.as_dict()["skew_ppm"] == pytest.approx(-120.0, abs=5.0)
    back = np.asarray(est.to_device(est.to_host(probe)))
    np.testing.assert_allclose(back, probe, atol=1e-9)
    # Plain least squares through every pair would be biased by the mean delay (~0.6 ms late).
    a, b = np.polyfit(t_dev, t_host, 1)
    ls_err = a * probe + b - np.asarray(clock.host(probe))
    assert np.median(ls_err) > 2 * np.median(err)


def test_clock_estimator_follows_drifting_skew_and_rejects_stalls() -> None:
    clock = DeviceClock(host0=0.0, skew=60e-6, drift_per_s=-2e-6)  # skew changes by 120 ppm over 60 s
    jitter = TransportJitter(stall_every_s=1.0, stall_s=0.3)  # 30 % of reports delayed by a stall
    t_dev, t_host = _pairs(clock, 60.0, jitter, seed=3)
    est = ClockEstimator(window_s=10.0)
    worst = 0.0
    for start in range(0, t_dev.size, 500):
        est.update(t_dev[start : start + 500], t_host[start : start + 500])
        now = t_dev[min(start + 499, t_dev.size - 1)]
        if now > 5.0:
            worst = max(worst, abs(float(est.to_host(now)) - float(clock.host(now))))
    assert worst < 0.5e-3


def test_clock_estimator_edges() -> None:
    est = ClockEstimator()
    assert not est.ready and math.isnan(est.to_host(1.0)) and math.isnan(est.to_device(1.0))
    est.update([np.nan, 1.0, np.inf], [2.0, 3.0, 4.0])
    assert (est.rejected_pairs, est.ready) == (2, True)
    assert est.to_host(1.0) == pytest.approx(3.0)  # one pair: offset only
    with pytest.raises(ValueError):
        est.update([1.0, 2.0], [1.0])
    with pytest.raises(ValueError):
        ClockEstimator(window_s=0.1, bin_s=1.0)


def test_clock_estimator_restarts_after_a_device_clock_jump_but_not_for_a_stall() -> None:
    clock = DeviceClock(host0=0.0, skew=50e-6)
    t_dev, t_host = _pairs(clock, 10.0, TransportJitter(stall_every_s=0))
    est = ClockEstimator()
    est.update(t_dev[:5000], t_host[:5000])
    # A 0.6 s stall: every report of 2 bins arrives late, then the reader catches up. Not a jump.
    late = t_host[5000:5600].copy()
    late[:] = np.maximum(late, t_host[5600])
    est.update(t_dev[5000:5600], late)
    est.update(t_dev[5600:7000], t_host[5600:7000])
    assert est.jumps == 0
    assert abs(est.to_host(6.9) - clock.host(6.9)) < 0.5e-3
    # The device clock restarts at 0 (firmware reset) while the host goes on.
    est.update(t_dev[:3000], t_host[7000:10000])
    assert est.jumps == 1
    assert abs(est.to_host(t_dev[2900]) - t_host[7000 + 2900]) < 1e-3
