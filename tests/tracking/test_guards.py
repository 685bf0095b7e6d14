"""The input guards: the batch checks and the per-sample checks are twins (same verdicts, same counts),
and anything but a SAMPLE_DTYPE array is refused with a clear error."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from riftd.core.sensor import SAMPLE_DTYPE
from riftd.tracking.guards import SampleGuard, check_batch, require_samples, sample_lists
from riftd.tracking.params import COUNTER_NAMES, GAUSS_TO_UT, GRAVITY_MS2, SampleArray, TrackerParams

from .helpers import still

P = TrackerParams()


def _garbage(seed: int, n: int = 400) -> SampleArray:
    """Samples mixing good values, limits, non-finite values and zeros on every channel."""
    rng = np.random.default_rng(seed)
    s = still(n, gyro=(0.1, -0.2, 0.3))
    specials = np.array(
        [
            math.nan,
            math.inf,
            -math.inf,
            0.0,
            P.gyro_range_rad_s,
            0.99 * P.gyro_range_rad_s,
            5.0 * P.gyro_range_rad_s,
            0.981 * P.accel_range_ms2,
            0.1,
            20.0 * GRAVITY_MS2,
            25.0,
            1e-3,
        ]
    )
    for ch in ("gyro", "accel", "mag"):
        pick = rng.random((n, 3)) < 0.15
        s[ch] = np.where(pick, rng.choice(specials, size=(n, 3)), s[ch] * rng.uniform(0.5, 1.5, (n, 3)))
    return s


@pytest.mark.parametrize("nine_d", [False, True])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_batch_and_sample_guards_are_twins(nine_d: bool, seed: int) -> None:
    s = _garbage(seed)
    c_batch = dict.fromkeys(COUNTER_NAMES, 0)
    b = check_batch(s, P, None, nine_d, 0.001, np.zeros(3), c_batch)
    c_one = dict.fromkeys(COUNTER_NAMES, 0)
    guard = SampleGuard(P, nine_d, c_one)
    lists = sample_lists(s, None)
    checks = [
        guard.check(lists.gyro[k], lists.accel[k], lists.mag[k], lists.raw_accel[k]) for k in range(len(s))
    ]
    assert c_one == c_batch
    assert sum(c_batch.values()) > 50  # the stream really is garbage
    assert [c.gyro_clipped for c in checks] == b.clipped.tolist()
    assert [c.any_accel_clip for c in checks] == b.any_accel_clipped.tolist()
    assert [list(c.accel_clip) for c in checks] == b.accel_clipped.tolist()
    accel_ok = np.array([c.accel_ok for c in checks])
    assert np.all(b.accel[~accel_ok] == 0.0)  # VQF's "no sample" marker
    np.testing.assert_array_equal(b.accel[accel_ok], s["accel"][accel_ok])
    if nine_d:
        mag_ok = np.array([c.mag_ok for c in checks])
        assert np.all(b.mag[~mag_ok] == 0.0)
        np.testing.assert_array_equal(b.mag[mag_ok], s["mag"][mag_ok] * GAUSS_TO_UT)
    else:
        assert not any(c.mag_ok for c in checks)  # 6D does not look at the magnetometer


def test_rejected_gyro_holds_the_last_valid_rate() -> None:
    s = still(6, gyro=(0.5, 0.0, 0.0))
    s["gyro"][0] = math.nan  # before any valid rate in the batch: the one carried in
    s["gyro"][3] = (math.inf, 0.0, 0.0)
    s["gyro"][4] = (0.0, 0.0, 10.0 * P.gyro_range_rad_s)
    s["gyro"][2] = (0.7, 0.0, 0.0)
    counters = dict.fromkeys(COUNTER_NAMES, 0)
    b = check_batch(s, P, None, False, 0.001, np.array([0.0, 0.0, 0.25]), counters)
    np.testing.assert_array_equal(b.gyro[:, 0], [0.0, 0.5, 0.7, 0.7, 0.7, 0.5])
    assert b.gyro[0, 2] == 0.25 and counters["gyro_rejected"] == 3


def test_regular_marks_steps_within_half_a_sample() -> None:
    s = still(5)
    s["t_device_s"] = [0.0, 0.001, 0.0025, 0.003, 0.0031]
    b = check_batch(s, P, None, False, 0.001, np.zeros(3), dict.fromkeys(COUNTER_NAMES, 0))
    assert b.regular.tolist() == [False, True, False, True, False]


def test_anything_but_sample_dtype_is_refused() -> None:
    require_samples(np.zeros(3, SAMPLE_DTYPE))
    wrong: list[Any] = [np.zeros((3, 10)), [1, 2, 3], np.zeros(3, [("t_device_s", "f8")]), None]
    for bad in wrong:
        with pytest.raises(TypeError, match="SAMPLE_DTYPE"):
            require_samples(bad)
