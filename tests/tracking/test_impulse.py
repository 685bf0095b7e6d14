"""The impulse fill (stage 2 of accelerometer saturation): clipped samples are censored measurements, and
the impulse lost beyond the level is fitted from the velocity balance of each block, then re-fed.

Cases: the fit on a block with exact truth; its bounds (never negative, never a spike on a one-sample run);
a tracker on broad, sharp strokes (the shape real hand-held translation has, where the short-peak rebuild
leaves the runs as measured) with exact truth; the same stream fed a sample at a time; an unknown sample
abandoning a block; and BROAD trial 15 through a 1 kHz DK2 capture clipped at 2 g (the issue's target)."""

from __future__ import annotations

import itertools
import tempfile
from pathlib import Path

import numpy as np
import pytest

from riftd.core import quat
from riftd.core.sensor import SAMPLE_DTYPE
from riftd.sim import motion as sy
from riftd.tracking import Tracker, TrackerParams, saturation
from riftd.tracking.params import FloatArray, SampleArray

G = 9.80665
TS = 1e-3


def _strokes(seconds: float = 30.0, period: float = 0.8, peak_g: float = 4.0) -> FloatArray:
    """[N] world-frame acceleration along one axis (m/s^2): per period a sharp 200 ms half-sine push of
    ``peak_g`` and a 500 ms half-sine pull of equal impulse, so the velocity returns every stroke; 3 s of
    rest first."""
    n = round(seconds / TS)
    t = np.arange(n) * TS
    a = np.zeros(n)
    push, pull = 0.2, 0.5
    for t0 in np.arange(3.0, seconds - period, period):
        k = (t >= t0) & (t < t0 + push)
        a[k] += peak_g * G * np.sin(np.pi * (t[k] - t0) / push)
        k = (t >= t0 + push) & (t < t0 + push + pull)
        a[k] -= peak_g * G * push / pull * np.sin(np.pi * (t[k] - t0 - push) / pull)
    return a


def _stroke_stream(clip_g: float | None) -> tuple[SampleArray, FloatArray]:
    """Samples of a head held still, tilted 15 deg, moved by ``_strokes`` along world +X; the truth
    head -> world [4]."""
    q_true = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.radians(15.0))
    acc_w = np.zeros((len(a := _strokes()), 3))
    acc_w[:, 0] = a
    acc_w[:, 1] = G  # specific force: world +Y up
    f = quat.rotate(quat.conj(q_true), acc_w)
    if clip_g is not None:
        f = np.clip(f, -clip_g * G, clip_g * G)
    s = np.zeros(len(f), SAMPLE_DTYPE)
    s["t_device_s"] = np.arange(len(f)) * TS
    s["sample_count"] = np.arange(len(f)) & 0xFFFF
    s["accel"] = np.rint(f * 1e4) * 1e-4  # the DK2's report unit
    s["mag"] = quat.rotate(quat.conj(q_true), np.array([0.0, -0.4, -0.2]))
    s["temperature_c"] = 30.0
    return s, q_true


def _incl_rmse(q: FloatArray, q_true: FloatArray, skip_s: float = 3.0) -> float:
    e = np.degrees(sy.inclination_error(q, np.tile(q_true, (len(q), 1))))[round(skip_s / TS) :]
    return float(np.sqrt(np.mean(e * e)))


def test_fill_shape_is_zero_at_the_crossings_signed_and_only_on_candidates() -> None:
    acc = np.zeros((20, 3))
    cand = np.zeros((20, 3), bool)
    acc[5:10, 1], cand[5:10, 1] = -4 * G, True
    w = saturation.fill_shape(acc, cand, TS)
    assert np.all(w[~cand] == 0.0) and np.all(w[5:10, 1] < 0.0)
    assert np.argmin(w[:, 1]) == 7  # the middle of the run
    assert abs(w[5, 1]) == pytest.approx(abs(w[9, 1]))
    assert abs(w[5, 1]) < abs(w[7, 1])


def test_the_fit_restores_the_lost_impulse_of_a_block_with_exact_truth() -> None:
    a = _strokes(seconds=5.0)[3000:5000]  # two whole strokes: the true velocity balance is zero
    true = np.column_stack((a, np.full(len(a), G), np.zeros(len(a))))  # sensor = world (ENU: z up)
    true = true[:, [0, 2, 1]]
    lim = 2 * G
    clipped = np.clip(true, -lim, lim)
    clip = saturation.clipped_axes(clipped, lim)
    shape = saturation.fill_shape(clipped, clip, TS)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(a), 1))
    bounds = saturation.gain_bounds(clipped, clip, clip, TS)
    gains, dv = saturation.impulse_gains(q, clipped, shape, np.zeros(3), TS, G, 3 * lim, bounds)
    lost = np.sum(true[:, 0] - clipped[:, 0]) * TS
    assert lost > 0.5  # m/s: the case is real
    filled = np.sum(shape[:, 0] * gains[0]) * TS
    assert filled == pytest.approx(lost, rel=0.05)
    assert np.all(np.abs(dv) < 0.05 * lost) and gains[1] == gains[2] == 0.0


def test_the_fit_never_removes_what_was_measured_and_a_lone_sample_gets_no_spike() -> None:
    n = 2000
    acc = np.tile([0.0, 0.0, G], (n, 1))
    acc[1000:1100, 0] = 2 * G  # clipped high, yet the balance asks for less: the gain stays 0, not < 0
    clip = saturation.clipped_axes(acc, 2 * G)
    shape = saturation.fill_shape(acc, clip, TS)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    carry = np.array([10.0, 0.0, 0.0])
    bounds = saturation.gain_bounds(acc, clip, clip, TS)
    gains, _ = saturation.impulse_gains(q, acc, shape, carry, TS, G, 6 * G, bounds)
    assert gains[0] == 0.0
    lone = np.tile([0.0, 0.0, G], (n, 1))
    lone[480:521, 0] = 2 * G * (1.0 - np.abs(np.arange(-20, 21)) / 20.0)  # a 40 ms ramp up and down
    lone[500, 0] = 2 * G  # touches the level for one sample
    c1 = saturation.clipped_axes(lone, 2 * G)
    s1 = saturation.fill_shape(lone, c1, TS)
    b1 = saturation.gain_bounds(lone, c1, c1, TS)
    g1, _ = saturation.impulse_gains(q, lone, s1, -carry, TS, G, 6 * G, b1)
    assert np.max(np.abs(s1 * g1)) < 0.1 * G  # bounded by the measured slopes, not by the 6 g cap


@pytest.fixture(scope="module")
def strokes() -> tuple[SampleArray, SampleArray, FloatArray]:
    clipped, q_true = _stroke_stream(2.0)
    return clipped, _stroke_stream(None)[0], q_true


def test_broad_strokes_clipped_at_2g_are_tracked_and_the_fill_is_what_does_it(
    strokes: tuple[SampleArray, SampleArray, FloatArray],
) -> None:
    clipped, unclipped, q_true = strokes
    lim = 2 * G
    runs = saturation.clipped_axes(clipped["accel"], lim)[:, 0]
    assert np.count_nonzero(runs) > 3000  # 130 ms runs: longer than the short-peak rebuild takes
    trk = Tracker("6d", params=TrackerParams(accel_range_ms2=lim))
    err = _incl_rmse(trk.process(clipped), q_true)
    c = trk.counters
    assert c["accel_impulse_blocks"] >= 10 and c["accel_impulse_filled"] > 2000
    assert 1000 <= c["refeed_delay_max_ms"] <= 1600  # a block, and at most the deferral to a quiet pair
    assert c["refeed_correction_max_mdeg"] > 0
    short_only = TrackerParams(accel_range_ms2=lim, fill_clipped_impulse=False)
    err_short = _incl_rmse(Tracker("6d", params=short_only).process(clipped), q_true)
    err_true = _incl_rmse(
        Tracker("6d", params=TrackerParams(accel_range_ms2=16 * G)).process(unclipped), q_true
    )
    assert err_short > 3.0  # what clipping does when the runs are left as measured
    assert err_true < 1.5  # VQF's own error on this motion, unclipped
    assert err <= min(err_true + 1.0, 0.25 * err_short)


def test_a_sample_at_a_time_gives_the_same_result_with_blocks_re_fed(
    strokes: tuple[SampleArray, SampleArray, FloatArray],
) -> None:
    s = strokes[0][:9000]
    p = TrackerParams(accel_range_ms2=2 * G)
    a, b = Tracker("9d", params=p), Tracker("9d", params=p)
    qa = a.process(s)
    rng = np.random.default_rng(5)
    cuts = np.unique(np.concatenate(([0], rng.integers(1, len(s), 900), [len(s)])))
    qb = np.concatenate([b.process(s[i:j]) for i, j in itertools.pairwise(cuts)])
    np.testing.assert_allclose(qa, qb, atol=1e-12)
    assert a.counters == b.counters and a.counters["accel_impulse_blocks"] > 0


def test_an_unknown_sample_abandons_its_block_and_clears_the_carry(
    strokes: tuple[SampleArray, SampleArray, FloatArray],
) -> None:
    s = strokes[0][:12000].copy()
    s["accel"][6500] = np.nan  # inside the fourth block, which holds clipped strokes
    trk = Tracker("6d", params=TrackerParams(accel_range_ms2=2 * G))
    q = trk.process(s)
    assert np.all(np.isfinite(q))
    assert trk.counters["accel_impulse_abandoned"] == 1 and trk.counters["accel_impulse_blocks"] >= 3


def test_switched_off_the_blocks_change_nothing(strokes: tuple[SampleArray, SampleArray, FloatArray]) -> None:
    s = strokes[0][:8000]
    p = TrackerParams(accel_range_ms2=2 * G, fill_clipped_impulse=False)
    trk = Tracker("6d", params=p)
    trk.process(s)
    assert trk.counters["accel_impulse_blocks"] == trk.counters["refeed_delay_max_ms"] // 1000 == 0


def test_broad_trial_15_as_a_dk2_capture_clipped_at_2g_meets_the_target(broad_dir: Path) -> None:
    """Real hand-held fast translation (BROAD 15; the issue's development trial), written as a 1 kHz DK2
    capture clipped at the +-2 g ramp and decoded back: inclination RMSE <= 1.5 deg, where the short-peak
    rebuild alone leaves more than twice that."""
    pytest.importorskip("h5py")
    from riftd.cli.bench.fusion_clipped import _decode
    from riftd.cli.bench.fusion_replay import broad_to_capture
    from riftd.tracking import evaluation as ev

    trial = ev.load_broad(broad_dir / "15_undisturbed_fast_translation_A.hdf5")
    with tempfile.TemporaryDirectory() as d:
        cap = Path(d) / "15.pcapng"
        truth = broad_to_capture(trial, cap, clip_g=2)
        samples, device = _decode(cap)
    assert device.imu.accel_range_g == 2.0  # from the capture's Range report
    idx = np.rint(samples["t_device_s"] * 1000).astype(int)
    q_ref, mv = truth["q_ref"][idx], truth["movement"][idx].astype(bool)

    def incl(params: TrackerParams | None) -> float:
        trk = Tracker("6d", device=device, params=params)
        q = ev.enu_sensor_from_world_head(trk.process(samples))
        return ev.broad_errors(q, q_ref, mv, remove_heading=True)["inclination"]

    assert incl(None) <= 1.5
    assert incl(TrackerParams(fill_clipped_impulse=False)) > 3.0
