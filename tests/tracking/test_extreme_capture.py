"""Acceptance, end to end: a synthetic DK2 capture full of the extreme cases (gyro saturation,
free fall and a 6 g catch, a 2 s USB stall, timestamp and counter wraparound, duplicates, garbage,
NumSamples > 2) -> `riftd replay CAPTURE --speed 0 --trace` (the CLI, in a subprocess) -> the trace
against the capture's ground truth: finite, unit norm, one row per delivered sample, inclination back
under 5 deg within 1 s of the end of saturation and of the stall, and no integrated step across the stall.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from riftd.core import quat
from riftd.sim import dk2_capture as synth
from riftd.sim import head_motion
from riftd.sim import motion as sy
from riftd.tracking.params import FloatArray
from riftd.tracking.trace import read_trace

RECOVERY_S = 1.0  # inclination error back under 5 deg within 1 s
INCLINATION_LIMIT_DEG = 5.0
# The trace prints 9 decimals: rounding moves |q| by at most 5e-10 * sum|q_i| <= 1e-9 (the unit-norm bound).
NORM_TOL = 1e-9


def _riftd(*args: str) -> str:
    proc = subprocess.run([sys.executable, "-m", "riftd", *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"riftd {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}"
    return proc.stdout


Capture = tuple[Path, synth.SynthResult]
Replayed = tuple[str, synth.SynthResult, FloatArray]


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> Capture:
    path = tmp_path_factory.mktemp("extreme") / "extreme.pcapng"
    return path, synth.synth_capture(path, **synth.EXTREME_ARGS)


def test_pulses_are_exact_integrals() -> None:
    """Wave pulses: value and rate are the integrals of the second derivative (spin and drop shapes)."""
    w = head_motion.Wave(
        pulses=head_motion.spin_pulses(0.2, 1.0, 40.0, 0.05) + head_motion.drop_pulses(1.5, 0.3, 0.06),
        edge_s=0.05,
    )
    t = np.linspace(0.0, 2.5, 250_001)
    v, d1, d2 = w.eval(t)
    h = t[1] - t[0]
    integral = np.cumsum(d2[1:] + d2[:-1]) * h / 2  # trapezoid
    assert np.allclose(integral, d1[1:] - d1[0], atol=1e-6)  # rate = integral of the second derivative
    assert np.allclose(np.gradient(v, h), d1, atol=1e-3)
    assert abs(d1[np.searchsorted(t, 0.7)] - 40.0) < 1e-9 and abs(d1[np.searchsorted(t, 1.25)]) < 1e-9
    assert abs(d2[np.searchsorted(t, 1.7)] + head_motion.GRAVITY) < 1e-9  # free fall part of the drop
    assert abs(d1[-1]) < 1e-9  # the catch brings the head back to rest


def test_capture_holds_every_extreme_case(capture: Capture) -> None:
    """The capture really contains what the replay test relies on (else that test proves nothing)."""
    _, res = capture
    rng = res.features[4]
    assert rng[3] == 8 and int.from_bytes(rng[4:6], "little") == 2000  # Range report = the clipping ramps
    lim = round(math.radians(2000.0) * 1e4)
    assert res.gyro_clipped_samples > 500
    assert np.abs(res.encoded["gyro"]).max() == lim  # clipped samples sit at the range limit
    assert np.degrees(np.linalg.norm(res.truth.omega, axis=1).max()) > 2700  # the motion: 2800 deg/s
    a = np.linalg.norm(res.truth.accel, axis=1) / head_motion.GRAVITY
    assert a.min() < 0.01 and 5.5 < a.max() < 8 and res.accel_clipped_samples == 0  # free fall, 6 g in range
    n = len(res.truth)
    assert res.timestamp_start_us < 2**32 < res.timestamp_start_us + n * 1000
    assert res.sample_count_start < 2**16 < res.sample_count_start + n
    assert res.duplicates == 25 and res.garbage == 25 and len(res.garbage_kinds) == 5
    assert res.stall_reports and res.cap_events > 0  # NumSamples > 2 after the stall, the 254 cap struck
    assert np.any(res.encoded["num_samples"] == 2)


@pytest.fixture(scope="module", params=["6d", "9d"])
def replayed(request: pytest.FixtureRequest, capture: Capture) -> Replayed:
    path, res = capture
    mode = str(request.param)
    trace = path.with_name(f"trace_{mode}.csv")
    _riftd("replay", str(path), "--speed", "0", "--trace", str(trace), "--tracking", mode)
    return mode, res, read_trace(trace)


def test_trace_finite_unit_and_one_row_per_sample(replayed: Replayed, capture: Capture) -> None:
    _, res, d = replayed
    assert np.all(np.isfinite(d))
    assert np.max(np.abs(np.linalg.norm(d[:, 1:], axis=1) - 1.0)) <= NORM_TOL
    t = d[:, 0]
    assert np.all(np.diff(t) > 0)  # across the wraparound, duplicates and the stall
    summary = json.loads(_riftd("dump", "--summary", "--json", str(capture[0])))
    assert len(d) == res.samples == summary["samples"]
    plain = ~res.encoded["averaged"]  # an averaged slot is stamped at its span's centre by the decoder
    assert np.allclose(t[plain], res.encoded["t_device_s"][plain], atol=1e-6)


def _inclination_deg(d: FloatArray, res: synth.SynthResult) -> FloatArray:
    k = np.clip(np.rint(d[:, 0] * head_motion.SAMPLE_RATE_HZ).astype(int), 0, len(res.truth) - 1)
    incl: FloatArray = np.degrees(sy.inclination_error(d[:, 1:], res.truth.q[k]))
    return incl


def test_inclination_recovers_after_saturation_and_stall(replayed: Replayed) -> None:
    _, res, d = replayed
    t, incl = d[:, 0], _inclination_deg(d, res)
    assert res.gyro_clipped is not None
    clip_end = res.truth.t[np.flatnonzero(res.gyro_clipped)[-1]]
    stall_start, _ = synth.EXTREME_ARGS["stalls"][0]
    spin = (t >= head_motion.EXTREME_EVENTS["spin"][0]) & (t <= clip_end)
    assert incl[spin].max() > INCLINATION_LIMIT_DEG  # the clipped burst really costs inclination
    settled = (t >= clip_end + RECOVERY_S) & (t < stall_start)  # includes the free fall and the catch
    assert settled.sum() > 3000 and incl[settled].max() < INCLINATION_LIMIT_DEG
    resume = t[np.searchsorted(t, stall_start + 0.5)]  # first sample delivered after the stall
    after = t >= resume + RECOVERY_S
    assert after.sum() > 1500 and incl[after].max() < INCLINATION_LIMIT_DEG


def test_no_integrated_step_across_the_stall(replayed: Replayed) -> None:
    """The gap is held, not integrated with the stale rate: the estimate moves no more than the head."""
    _, res, d = replayed
    t = d[:, 0]
    i = int(np.flatnonzero(np.diff(t) > 0.5)[0])
    k0, k1 = (round(x * head_motion.SAMPLE_RATE_HZ) for x in t[i : i + 2])
    jump = math.degrees(float(quat.angle_between(d[i, 1:], d[i + 1, 1:])))
    true_change = math.degrees(float(quat.angle_between(res.truth.q[k0], res.truth.q[k1])))
    stale_step = math.degrees(float(np.linalg.norm(res.truth.omega[k0])) * (t[i + 1] - t[i]))
    assert stale_step > true_change + 20.0  # the capture can tell holding from stale integration
    assert jump <= true_change + 1.0
