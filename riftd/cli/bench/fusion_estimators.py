"""The estimators ``riftd bench fusion`` runs, riftd's and the peers', each returning q(sensor -> ENU) per
input sample, and how their inputs are cut from samples and BROAD trials."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from riftd.cli.bench import peers
from riftd.core.sensor import SAMPLE_DTYPE, STANDARD_GRAVITY
from riftd.tracking import Tracker, TrackerParams, frames, saturation
from riftd.tracking import evaluation as ev

F64 = NDArray[np.float64]
#: (gyro rad/s, accel m/s^2, mag µT, t s, rate Hz) -> [N, 4] q sensor -> ENU (NaN rows once it failed)
EstimatorFn = Callable[[F64, F64, F64, F64, float], F64]
Inputs = tuple[F64, F64, F64, F64]


def progress(msg: str) -> None:
    print(f"[bench fusion] {msg}", file=sys.stderr, flush=True)


@dataclass
class Estimator:
    name: str
    run: EstimatorFn
    heading_free: bool  # 6D: heading offset removed before scoring


def riftd_estimator(mode: str, params: TrackerParams | None = None) -> EstimatorFn:
    def run(gyr: F64, acc: F64, mag: F64, t: F64, rate_hz: float) -> F64:
        s = np.zeros(len(gyr), SAMPLE_DTYPE)
        s["t_device_s"], s["gyro"], s["accel"], s["mag"] = t, gyr, acc, mag * ev.UT_TO_GAUSS
        trk = Tracker(mode, rate_hz=rate_hz, params=params)
        q = trk.process(s)
        assert q is not None  # want_output (the default): one orientation per sample
        return frames.enu_from_world(q)

    return run


def vqf_direct(mode: str) -> EstimatorFn:
    def run(gyr: F64, acc: F64, mag: F64, t: F64, rate_hz: float) -> F64:
        from vqf import VQF

        v = VQF(1.0 / rate_hz)
        c = np.ascontiguousarray
        if mode == "9d":
            out = v.updateBatch(c(gyr, dtype=float), c(acc, dtype=float), c(mag, dtype=float))["quat9D"]
        else:
            out = v.updateBatch(c(gyr, dtype=float), c(acc, dtype=float))["quat6D"]
        return np.asarray(out, dtype=np.float64)

    return run


def vqf_skip_clipped(range_ms2: float) -> EstimatorFn:
    """Plain VQF with clipped samples' accelerometer withheld: the naive guard, for comparison."""

    def run(gyr: F64, acc: F64, mag: F64, t: F64, rate_hz: float) -> F64:
        from vqf import VQF

        a = np.array(acc, dtype=float)
        a[saturation.clipped_axes(a, range_ms2).any(axis=1)] = 0.0  # VQF's "no sample" marker
        out = VQF(1.0 / rate_hz).updateBatch(np.ascontiguousarray(gyr, dtype=float), a)["quat6D"]
        return np.asarray(out, dtype=np.float64)

    return run


#: The peers: (name, estimator, the package it needs).
_PEERS: tuple[tuple[str, EstimatorFn, str], ...] = (
    ("imufusion", peers.imufusion_ahrs, "imufusion"),
    ("ahrs Madgwick", peers.madgwick, "ahrs"),
    ("ahrs Mahony", peers.mahony, "ahrs"),
)


def estimators(with_peers: bool = True) -> list[Estimator]:
    ests = [
        Estimator("riftd 6D", riftd_estimator("6d"), True),
        Estimator("riftd 9D", riftd_estimator("9d"), False),
        Estimator("vqf 6D (direct)", vqf_direct("6d"), True),
        Estimator("vqf 9D (direct)", vqf_direct("9d"), False),
    ]
    if with_peers:
        for name, fn, mod in _PEERS:
            if not peers.installed(mod):
                progress(f"{name}: not installed (pip install 'riftd[bench]'), skipped")
                continue
            ests.append(Estimator(name, fn, False))
    return ests


def saturation_estimators(range_g: float, with_peers: bool) -> list[Estimator]:
    """riftd told the range (as the Range report does), both its saturation stages off, the naive guard,
    then the peers."""
    on = TrackerParams(accel_range_ms2=range_g * STANDARD_GRAVITY)
    off = TrackerParams(
        accel_range_ms2=range_g * STANDARD_GRAVITY, rebuild_clipped_accel=False, fill_clipped_impulse=False
    )
    return [
        Estimator("riftd 6D", riftd_estimator("6d", on), True),
        Estimator("riftd 9D", riftd_estimator("9d", on), False),
        Estimator("riftd 6D, no rebuild", riftd_estimator("6d", off), True),
        Estimator("vqf 6D, clipped skipped", vqf_skip_clipped(range_g * STANDARD_GRAVITY), True),
        *(e for e in estimators(with_peers) if e.name not in ("riftd 6D", "riftd 9D")),
    ]


def timed(est: Estimator, gyr: F64, acc: F64, mag: F64, t: F64, rate_hz: float) -> tuple[F64, float]:
    """The estimator's output and the process CPU time it took."""
    c0 = time.process_time()
    q = est.run(gyr, acc, mag, t, rate_hz)
    return q, time.process_time() - c0


def estimator_inputs(s: NDArray[np.void]) -> Inputs:
    """An estimator's (gyro, accel, mag, t) from SAMPLE_DTYPE rows: own copies (an estimator may write
    into them), the magnetometer converted from gauss to the µT the peers take."""
    return s["gyro"].copy(), s["accel"].copy(), s["mag"] / ev.UT_TO_GAUSS, s["t_device_s"].copy()


def broad_inputs(trial: ev.Trial, stop: int | None) -> Inputs:
    """Sensor-frame inputs in the head mounting of riftd.tracking.evaluation (riftd and peers alike get
    head-frame vectors; outputs are mapped back to sensor -> ENU for BROAD's metric)."""
    return estimator_inputs(ev.to_head_samples(trial, stop))
