"""The tracker's fusion state (``Tracker.fusion_state``, carried on every pose snapshot): VQF's bias
estimate and rest detection after the newest sample fused, the gyro saturation and accelerometer
clipping flags, the same on the scalar (small batch) and vectorised paths."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray

from riftd.core.sensor import SAMPLE_DTYPE, STANDARD_GRAVITY
from riftd.tracking.tracker import SMALL_BATCH, Tracker

OFFSET = np.array([0.01, -0.006, 0.004])  # rad/s: a gyro bias well inside VQF's bias limit (2 deg/s)


def _samples(n: int, t0: float = 0.0, gyro: NDArray[np.float64] = OFFSET) -> NDArray[np.void]:
    rng = np.random.default_rng(7)
    s = np.zeros(n, SAMPLE_DTYPE)
    k = np.arange(n)
    s["t_device_s"] = t0 + k * 1e-3
    s["sample_count"] = round(t0 * 1000) + k
    s["accel"] = np.array([0.0, STANDARD_GRAVITY, 0.0]) + rng.normal(0.0, 0.01, (n, 3))
    s["gyro"] = gyro + rng.normal(0.0, 0.001, (n, 3))
    s["mag"] = [0.2, -0.1, 0.4]
    s["temperature_c"] = 30.0
    return s


def _feed(tr: Tracker, s: NDArray[np.void], per: int) -> None:
    for i in range(0, len(s), per):
        tr.update(s[i : i + per])


@pytest.mark.parametrize("per", [1, SMALL_BATCH + 92])  # the scalar path and the batch path
def test_at_rest_vqf_detects_rest_and_learns_the_bias(per: int) -> None:
    tr = Tracker("6d")
    start = tr.fusion_state()
    assert start.bias == (0.0, 0.0, 0.0) and not start.rest
    _feed(tr, _samples(8000), per)  # 8 s still: rest is detected after VQF's 1.5 s, the bias learnt
    f = tr.fusion_state()
    assert f.rest and not f.mag_disturbed and not f.gyro_saturated and not f.accel_clipped
    np.testing.assert_allclose(f.bias, OFFSET, atol=1.5e-3)
    assert f.to_json()["bias"] == list(f.bias) and f.to_json()["rest"] is True
    turning = _samples(500, 8.0, OFFSET + np.array([0.0, 1.0, 0.0]))  # 1 rad/s about the vertical
    _feed(tr, turning, per)
    assert not tr.fusion_state().rest


@pytest.mark.parametrize("per", [1, SMALL_BATCH + 92])
def test_the_saturation_and_clipping_flags_follow_the_tracker(per: int) -> None:
    tr = Tracker("6d")
    _feed(tr, _samples(1000), per)
    rng = tr.params.gyro_range_rad_s
    burst = _samples(100, 1.0, np.array([0.0, rng, 0.0]))  # a gyro axis at its full range
    _feed(tr, burst, per)
    assert tr.fusion_state().gyro_saturated == tr.saturated is True
    _feed(tr, _samples(1000, 1.1), per)
    assert not tr.fusion_state().gyro_saturated
    clipped = _samples(3, 2.1)
    clipped["accel"][:, 1] = tr.params.accel_range_ms2  # the accelerometer at its range: an episode opens
    tr.update(clipped)
    assert tr.fusion_state().accel_clipped
    assert all(math.isfinite(b) for b in tr.fusion_state().bias)
