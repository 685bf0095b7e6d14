"""Extreme and stiff input (docs/tracking.md, extreme inputs): every case stays finite and unit-norm, faults are
counted, and inclination recovers; a property suite feeds random and adversarial streams."""

from __future__ import annotations

import functools
import itertools
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from riftd.core import quat
from riftd.core.sensor import SAMPLE_DTYPE
from riftd.sim import motion as sy
from riftd.tracking import Tracker, frames
from riftd.tracking.params import FloatArray, SampleArray
from riftd.tracking.vqf_filter import VqfFilter

from .helpers import still


@functools.cache
def _case(name: str) -> sy.Stream:
    return sy.extreme_case(name)


def _run(
    name: str, mode: str, batch: int | None = None
) -> tuple[Tracker, FloatArray, FloatArray, FloatArray, sy.Stream]:
    s = _case(name)
    trk = Tracker(mode)
    samples = s.samples
    if batch is None:
        q = trk.process(samples)
    else:
        q = np.concatenate([trk.process(samples[k : k + batch]) for k in range(0, len(samples), batch)])
    qt = s.q_true[samples["sample_count"]]
    t = s.t_true[samples["sample_count"]]
    return trk, q, qt, t, s


def _err_at(t: FloatArray, err: FloatArray, when: float) -> float:
    return float(np.degrees(err[min(int(np.searchsorted(t, when)), len(t) - 1)]))


CASES_COUNTED = {
    "nan_gyro": "gyro_rejected",
    "inf_gyro": "gyro_rejected",
    "nan_accel": "accel_rejected",
    "nan_accel_start": "accel_rejected",
    "freefall": "accel_gated",
    "accel_tiny": "accel_gated",
    "duplicate": "duplicates",
    "dt_zero": "duplicates",
    "out_of_order": "out_of_order",
    "time_wrap": "time_wraps",
    "time_nan": "time_rejected",
    "gap_short": "gaps",
    "gap_long": "long_gaps",
    "clipped_burst": "clipped",
}


@pytest.mark.parametrize("name", sorted(CASES_COUNTED))
def test_extreme_case_finite_unit_counted_6d(name: str) -> None:
    trk, q, qt, t, s = _run(name, "6d")
    assert np.all(np.isfinite(q))
    assert np.max(np.abs(np.linalg.norm(q, axis=1) - 1.0)) < 1e-9
    assert trk.counters[CASES_COUNTED[name]] > 0
    incl = sy.inclination_error(q, qt)
    assert _err_at(t, incl, s.event[1] + 1.0) < 5.0
    if name not in ("gap_long", "clipped_burst"):  # those lose heading that 6D cannot see again
        assert _err_at(t, quat.angle_between(q, qt), s.event[1] + 1.0) < 2.0


@pytest.mark.parametrize("name", ["nan_mag", "nan_all", "mag_zero", "clipped_burst", "gap_long", "inf_gyro"])
def test_extreme_case_9d_recovers_heading_too(name: str) -> None:
    _trk, q, qt, t, s = _run(name, "9d", batch=37)  # odd batch size: fast/slow paths split mid-event
    assert np.all(np.isfinite(q))
    assert np.max(np.abs(np.linalg.norm(q, axis=1) - 1.0)) < 1e-9
    assert _err_at(t, sy.inclination_error(q, qt), s.event[1] + 1.0) < 5.0
    assert _err_at(t, quat.angle_between(q, qt), s.event[1] + 2.0) < 3.0


def test_saturation_recovery_is_fast_and_counted() -> None:
    trk, q, qt, t, s = _run("clipped_burst", "6d", batch=2)  # DK2-like 2-sample batches
    c = trk.counters
    assert c["clipped"] == 300 and c["saturation_events"] == 1 and c["recoveries"] == 1
    incl = np.degrees(sy.inclination_error(q, qt))
    end = s.event[1]
    assert incl[np.searchsorted(t, end) - 1] > 5.0  # the burst did hurt (the test can fail)
    after = (t >= end + 1.0) & (t <= end + 5.0)
    assert np.max(incl[after]) < 5.0  # and stays recovered


def test_saturation_without_recovery_would_stay_wrong() -> None:
    """Control: the same burst through plain VQF keeps a large inclination error at +1 s."""
    s = _case("clipped_burst")
    v = VqfFilter(0.001, nine_d=False)
    gyro, accel = np.ascontiguousarray(s.samples["gyro"]), np.ascontiguousarray(s.samples["accel"])
    r = v.step_batch(gyro, accel, np.zeros_like(gyro))
    q = frames.world_from_enu(r.quat)
    incl = np.degrees(sy.inclination_error(q, s.q_true))
    k = np.searchsorted(s.t_true, s.event[1] + 1.0)
    assert incl[k] > 5.0


def test_long_gap_is_not_integrated_with_a_stale_rate() -> None:
    # 200 °/s yaw, then a 2 s stall, then still: bridging would add 400° of made-up yaw.
    a = still(500, gyro=(0.0, math.radians(200.0), 0.0))
    b = still(500, t0=2.5)
    trk = Tracker("6d")
    trk.update(a)
    yaw_before = float(frames.yaw_of(trk.orientation))
    trk.update(b)
    assert trk.counters["long_gaps"] == 1
    assert abs(float(frames.yaw_of(trk.orientation)) - yaw_before) < math.radians(1.0)


def test_short_gap_bridged_with_interpolated_rate() -> None:
    rate = math.radians(100.0)
    s = still(1000, gyro=(0.0, rate, 0.0))
    s = np.concatenate([s[:300], s[700:]])  # 0.4 s of samples lost while turning
    trk = Tracker("6d")
    trk.update(s)
    assert trk.counters["bridged_samples"] == 400
    assert math.degrees(float(frames.yaw_of(trk.orientation))) == pytest.approx(100.0, abs=0.2)


def test_backward_time_reset_is_a_gap_not_a_stall() -> None:
    s = still(2000)
    s["t_device_s"][1000:] -= 50.0  # timeline restarts (not a 2^32 µs wrap)
    trk = Tracker("6d")
    trk.update(s)
    c = trk.counters
    assert c["time_resets"] == 1 and c["fused"] == 2000  # later samples are not all skipped


def test_high_rate_exact_and_unit_norm_over_1e7_samples() -> None:
    """1800 °/s about head +Y for 10^7 samples at 1 kHz: the exponential map keeps the heading exact
    (to float rounding) and the norm within 1e-9."""
    w = math.radians(1800.0)
    n = 250_000
    s = still(n, gyro=(0.0, w, 0.0))
    base = s["t_device_s"].copy()
    trk = Tracker("6d")
    worst = 0.0
    for c in range(40):
        s["t_device_s"] = base + c * n / 1000.0
        q = trk.process(s)
        worst = max(worst, float(np.max(np.abs(np.linalg.norm(q, axis=1) - 1.0))))
    assert trk.counters["fused"] == 10_000_000
    assert worst < 1e-9
    expected = (w * 10_000.0) % (2 * math.pi)
    got = float(frames.yaw_of(trk.orientation)) % (2 * math.pi)
    diff = abs((got - expected + math.pi) % (2 * math.pi) - math.pi)
    assert diff < math.radians(1e-3)


# ---- property-based --------------------------------------------------------------------------------

_floats = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.floats(-50.0, 50.0),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, -1e300, math.radians(2000.0), -math.radians(2000.0)]),
)
_dts = st.one_of(
    st.just(0.001),
    st.sampled_from(
        [0.0, -0.001, 0.0004, 0.002, 0.3, 2.0, -100.0, 2.0**32 * 1e-6, float("nan"), float("inf")]
    ),
    st.floats(-10.0, 10.0),
)


@st.composite
def _streams(draw: st.DrawFn) -> SampleArray:
    n = draw(st.integers(1, 60))
    s = np.zeros(n, SAMPLE_DTYPE)
    dts = draw(st.lists(_dts, min_size=n, max_size=n))
    with np.errstate(all="ignore"):
        s["t_device_s"] = np.cumsum(dts)
    for ch in ("gyro", "accel", "mag"):
        vals = draw(st.lists(_floats, min_size=3 * n, max_size=3 * n))
        s[ch] = np.asarray(vals).reshape(n, 3)
    s["temperature_c"] = draw(st.sampled_from([30.0, float("nan")]))
    return s


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mode=st.sampled_from(["6d", "9d"]), batches=st.lists(_streams(), min_size=1, max_size=4))
def test_property_adversarial_streams_stay_finite_and_unit(mode: str, batches: list[SampleArray]) -> None:
    trk = Tracker(mode)
    trk.update(still(200))  # a sane start, then garbage
    total = 200
    for b in batches:
        q = trk.process(b)
        total += len(b)
        assert q.shape == (len(b), 4)
        assert np.all(np.isfinite(q))
        assert np.all(np.abs(np.linalg.norm(q, axis=1) - 1.0) < 1e-9)
        assert np.all(np.isfinite(trk.angular_velocity))
    c = trk.counters
    assert c["samples"] == total
    assert c["fused"] <= total
    p = trk.predict(trk.t + 0.05, method="constant_acceleration")
    assert np.all(np.isfinite(p.q)) and abs(np.linalg.norm(p.q) - 1.0) < 1e-9
    t_before = trk.t
    fused_before = c["fused"]
    trk.update(still(1500, t0=(trk.t if math.isfinite(trk.t) else 0.0) + 0.001))
    assert np.all(np.isfinite(trk.orientation))
    # whatever the garbage did to the time base, a clean stream afterwards is fused, not skipped
    assert trk.counters["fused"] - fused_before == 1500
    assert trk.t > t_before
    # (inclination after in-band garbage accelerations is VQF's low-pass business, seconds to settle;
    # known-truth error bounds are the next property)


@settings(max_examples=40, deadline=None)
@given(
    axis=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
        lambda a: math.sqrt(sum(x * x for x in a)) > 0.1
    ),
    dps=st.floats(0.0, 1800.0),
    seconds=st.floats(0.01, 0.5),
)
def test_property_known_truth_constant_rate_bounded_error(
    axis: tuple[float, float, float], dps: float, seconds: float
) -> None:
    """Noise-free constant rate from level rest, consistent accelerometer: error stays tiny."""
    n = max(1, int(seconds * 1000))
    ax = np.asarray(axis) / np.linalg.norm(axis)
    omega = np.tile(ax * math.radians(dps), (n, 1))
    q_true = sy.integrate_truth(omega, 0.001)
    t = 0.5 + np.arange(n) / 1000.0
    s = sy.make_samples(t, omega, q_true, noise=False)
    trk = Tracker("6d")
    trk.update(still(500))
    q = trk.process(s)
    assert np.all(np.isfinite(q))
    assert math.degrees(float(np.max(quat.angle_between(q, q_true)))) < 0.5


def test_times_stay_on_the_callers_timeline_after_a_reset() -> None:
    s = still(2000, gyro=(0.0, 0.5, 0.0))
    s["t_device_s"][1000:] -= 50.0  # timeline restarts
    trk = Tracker("6d")
    trk.update(s)
    assert trk.t == pytest.approx(s["t_device_s"][-1])
    assert trk.pose_at(s["t_device_s"][-1]).q == pytest.approx(trk.orientation)
    past = trk.pose_at(s["t_device_s"][-101])  # 0.1 s earlier at 0.5 rad/s yaw
    assert math.degrees(float(quat.angle_between(past.q, trk.orientation))) == pytest.approx(
        math.degrees(0.05), abs=0.05
    )
    assert trk.predict(s["t_device_s"][-1] + 0.02).t == pytest.approx(s["t_device_s"][-1] + 0.02)


def _messy_stream(seed: int, n: int = 3000) -> SampleArray:
    rng = np.random.default_rng(seed)
    st_ = sy.motion(n / 1000.0, seed=seed, scale_dps=200.0)
    s = st_.samples.copy()
    k = rng.choice(np.arange(50, n - 50), size=12, replace=False)
    s["gyro"][k[0]] = np.nan
    s["accel"][k[1]] = np.inf
    s["mag"][k[2]] = np.nan
    s["accel"][k[3] : k[3] + 30] = 0.0  # free fall
    s["gyro"][k[4] : k[4] + 40, 1] = math.radians(2000.0)  # clipped
    s["t_device_s"][k[5]] = s["t_device_s"][k[5] - 1]  # duplicate time
    s["t_device_s"][k[6] :] += 0.02  # 20 ms stall: bridged
    s["t_device_s"][k[7] :] += 0.8  # long stall: held
    s["t_device_s"][k[8]] = np.nan
    s["mag"][k[9] : k[9] + 5] = 0.0
    s["t_device_s"][k[10] :] -= 5.0  # timeline reset
    return s


@pytest.mark.parametrize("mode", ["6d", "9d"])
@pytest.mark.parametrize("seed", [1, 2])
def test_scalar_and_vector_paths_agree(mode: str, seed: int) -> None:
    """The small-batch scalar path and the vectorised path are twins: same estimates, same counters."""
    s = _messy_stream(seed)
    whole = Tracker(mode)
    q_whole = whole.process(s)
    rng = np.random.default_rng(seed)
    parts = Tracker(mode)
    steps = np.cumsum(rng.integers(1, 12, size=len(s)))
    cuts = [0, *[int(c) for c in steps if c < len(s)], len(s)]
    q_parts = np.concatenate([parts.process(s[a:b]) for a, b in itertools.pairwise(cuts)])
    assert whole.counters == parts.counters
    assert whole.counters["saturation_events"] == 1 and whole.counters["long_gaps"] == 1
    assert np.max(quat.angle_between(q_whole, q_parts)) < 1e-9
    assert whole.t == parts.t


def test_wrong_input_type_is_a_clear_error() -> None:
    trk = Tracker()
    plain: Any = np.zeros((3, 10))  # what a caller outside the type checker may pass
    with pytest.raises(TypeError, match="SAMPLE_DTYPE"):
        trk.update(plain)
    listed: Any = [1, 2, 3]
    with pytest.raises(TypeError, match="SAMPLE_DTYPE"):
        trk.update(listed)
    assert trk.counters["samples"] == 0
