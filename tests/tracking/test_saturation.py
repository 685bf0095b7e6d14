"""Accelerometer saturation: clipped peaks are rebuilt and VQF is re-fed, so a clipped fast translation does
not tilt the gravity estimate (issue: 6.9 deg at +-4 g on real data, 0.7 deg unclipped)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from riftd.drivers.dk2.codec import Range
from riftd.drivers.dk2.features import Dk2Reports

from riftd.sim import motion as sy
from riftd.tracking import Tracker, TrackerParams, saturation
from riftd.tracking.params import FloatArray

G = 9.80665
LIMIT_DEG = 1.5  # the target for fast translation clipped at 4 g


def _half_sine(n: int = 200, peak: float = 10 * G, dur_ms: int = 30) -> FloatArray:
    x = np.zeros((n, 3))
    x[50 : 50 + dur_ms, 0] = peak * np.sin(np.pi * (np.arange(dur_ms) + 0.5) / dur_ms)
    return x


def test_reconstruct_recovers_most_of_a_clipped_impulse() -> None:
    true = _half_sine()
    lim = 4 * G
    clipped = np.clip(true, -lim, lim)
    mask = saturation.clipped_axes(clipped, lim)
    rebuilt = saturation.reconstruct(clipped, mask, 1e-3, lim)
    lost = np.sum(true - clipped)
    recovered = np.sum(rebuilt - clipped)
    assert lost > 0 and 0.8 * lost <= recovered <= 1.1 * lost
    assert np.all(np.abs(rebuilt) >= np.abs(clipped))  # never below what was measured
    assert np.array_equal(rebuilt[:, 1:], clipped[:, 1:])  # unclipped axes untouched


def test_reconstruct_leaves_plateaus_and_unsloped_runs_as_measured() -> None:
    lim = 4 * G
    plateau = np.zeros((400, 3))
    plateau[50:300, 2] = -lim  # 250 ms at the limit: sustained, not a peak
    plateau[48:50, 2] = [-0.5 * lim, -0.9 * lim]
    assert np.array_equal(
        saturation.reconstruct(plateau, saturation.clipped_axes(plateau, lim), 1e-3, lim), plateau
    )
    flat = np.full((10, 3), lim)  # clipped from the first sample: no slope anywhere
    assert np.array_equal(saturation.reconstruct(flat, saturation.clipped_axes(flat, lim), 1e-3, lim), flat)


def _incl_rmse_deg(tracker: Tracker, stream: sy.Stream, accel: FloatArray) -> float:
    s = stream.samples.copy()
    s["accel"] = accel
    q = tracker.process(s)
    err = np.degrees(sy.inclination_error(q, stream.q_true))
    keep = stream.t_true >= 3.0
    return float(np.sqrt(np.mean(err[keep] ** 2)))


@pytest.fixture(scope="module")
def jabs() -> sy.Stream:
    return sy.fast_translation(25.0, seed=4)


def test_clipped_fast_translation_meets_the_target_and_the_guard_is_what_does_it(jabs: sy.Stream) -> None:
    lim = 4 * G
    accel = jabs.samples["accel"]
    clipped = np.clip(accel, -lim, lim)
    assert np.count_nonzero(saturation.clipped_axes(clipped, lim).any(axis=1)) > 500  # the case is real
    dev = Dk2Reports(range=Range(accel_range_g=4)).device_info()
    trk = Tracker("6d", device=dev)
    assert trk.params.accel_range_ms2 == pytest.approx(lim)  # from the Range report
    err = _incl_rmse_deg(trk, jabs, clipped)
    c = trk.counters
    assert c["accel_clipped"] > 500 and c["accel_rebuilt"] > 0.9 * c["accel_clipped"]
    assert err <= LIMIT_DEG
    off = TrackerParams(rebuild_clipped_accel=False, fill_clipped_impulse=False)
    assert _incl_rmse_deg(Tracker("6d", params=off), jabs, clipped) > 2 * LIMIT_DEG  # what clipping does
    assert _incl_rmse_deg(Tracker("6d"), jabs, accel) <= LIMIT_DEG  # and unclipped


def test_small_batches_and_one_big_batch_agree_on_clipped_data(jabs: sy.Stream) -> None:
    lim = 4 * G
    s = jabs.samples[:6000].copy()
    s["accel"] = np.clip(s["accel"], -lim, lim)
    a, b = Tracker("9d"), Tracker("9d")
    qa = a.process(s)
    qb = np.concatenate([b.process(s[i : i + 3]) for i in range(0, len(s), 3)])
    np.testing.assert_allclose(qa, qb, atol=1e-12)
    assert a.counters == b.counters and a.counters["accel_rebuilt"] > 0


def test_an_irregular_sample_inside_a_clipped_run_abandons_the_rebuild_and_stays_finite(
    jabs: sy.Stream,
) -> None:
    lim = 4 * G
    s = jabs.samples[:8000].copy()
    s["accel"] = np.clip(s["accel"], -lim, lim)
    runs = np.flatnonzero(saturation.clipped_axes(s["accel"], lim).any(axis=1))
    s["t_device_s"][runs[3]] = np.nan  # a sample with no usable time in the middle of an episode
    trk = Tracker("6d")
    q = trk.process(s)
    assert np.all(np.isfinite(q)) and trk.counters["accel_rebuild_abandoned"] >= 1


def test_real_trial_clipped_at_2g_stays_as_good_as_unclipped_and_the_naive_skip_does_not(
    broad_dir: Path,
) -> None:
    """BROAD trial 30 (hand-held, moved about a magnet) has sustained centripetal peaks past 2 g: riftd
    with the range known stays within 0.1 deg of its unclipped inclination; withholding the clipped
    samples' accelerometer (the naive guard) is several times worse."""
    pytest.importorskip("h5py")
    from riftd.cli.bench import fusion_estimators as bf
    from riftd.core import quat
    from riftd.tracking import evaluation as ev

    trial = ev.load_broad(broad_dir / "30_disturbed_stationary_magnet_C.hdf5")
    gyr, acc, mag, t = bf.broad_inputs(trial, None)
    lim = 2 * G
    clipped = np.clip(acc, -lim, lim)
    assert np.count_nonzero(saturation.clipped_axes(clipped, lim).any(axis=1)) > 1000

    def incl(est: bf.Estimator, a: FloatArray) -> float:
        q, _ = bf.timed(est, gyr.copy(), a.copy(), mag.copy(), t.copy(), trial.rate_hz)
        err = ev.broad_errors(quat.mul(q, ev.Q_HEAD_FROM_SENSOR), trial.q_ref, trial.movement, True)
        return err["inclination"]

    riftd, naive = bf.saturation_estimators(2, with_peers=False)[0], bf.saturation_estimators(2, False)[3]
    assert riftd.name == "riftd 6D" and naive.name == "vqf 6D, clipped skipped"
    ok = incl(riftd, clipped)
    assert ok <= incl(riftd, acc) + 0.1
    assert incl(naive, clipped) > 3 * ok
