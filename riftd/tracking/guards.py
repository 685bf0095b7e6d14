"""Input guards: each channel of each sample checked on its own, before anything reaches VQF.

  * gyro non-finite or beyond ``implausible_factor`` x the range: rejected, the last valid rate is held.
  * gyro at >= ``clip_fraction`` of the range: clipped (integrated; the tracker's saturation handling).
  * accelerometer non-finite, or |a| outside [``accel_min_ms2``, ``accel_max_ms2``] (free fall, beyond the
    ±16 g range): not passed to VQF (a gyro-only step), so there is no correction toward a meaningless
    gravity vector and no division by a zero norm. An axis of a usable sample at >= 98 % of the Range
    report's full scale is clipped (``riftd.tracking.saturation``; the raw value decides, before any
    host-side calibration).
  * magnetometer non-finite or |m| outside [``mag_min_gauss``, ``mag_max_gauss``]: not passed to VQF.

Two twins give the same verdicts and the same counts: ``check_batch`` (vectorised, for batches) and
``SampleGuard`` (plain floats, for the live link's one or two samples per read, where numpy's fixed cost
per call would dominate). Channels VQF must not see are zeroed: VQF's documented "no sample" marker.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from riftd.tracking import saturation
from riftd.tracking.calibration import ImuCalibration
from riftd.tracking.params import GAUSS_TO_UT, BoolArray, Counters, FloatArray, SampleArray, TrackerParams

_NEEDED_FIELDS = frozenset(("t_device_s", "gyro", "accel", "mag", "temperature_c"))
_NO_CLIP = (False, False, False)


def require_samples(samples: object) -> None:
    """Refuse anything but a SAMPLE_DTYPE array, naming what came instead."""
    names = getattr(getattr(samples, "dtype", None), "names", None)
    if names is None or not _NEEDED_FIELDS.issubset(names):
        raise TypeError(
            f"Tracker.update expects a SAMPLE_DTYPE array (fields {sorted(_NEEDED_FIELDS)}), "
            f"got {type(samples).__name__} with fields {names}"
        )


@dataclass(frozen=True)
class CheckedBatch:
    """A batch after the guards, ready for VQF ([N] or [N, 3] each)."""

    t: FloatArray  # device time, s, as the samples carry it
    gyro: FloatArray  # rad/s (calibrated where the host applies it); rejected rows hold the last valid rate
    accel: FloatArray  # m/s^2; zero where not usable
    mag: FloatArray  # µT; zero where not usable
    regular: BoolArray  # the step from the previous sample is within [Ts/2, 3 Ts/2)
    clipped: BoolArray  # gyro at the range limit
    accel_clipped: BoolArray  # [N, 3] accelerometer axes at the range limit (usable samples only)
    any_accel_clipped: BoolArray
    # m/s^2 as measured wherever finite, gated rows too (near free fall is a measurement for the velocity
    # balance of riftd.tracking.impulse, though not a gravity reference); NaN where not finite or beyond
    # the largest full scale (no sensor measured that)
    accel_seen: FloatArray


def check_batch(
    samples: SampleArray,
    p: TrackerParams,
    calibration: ImuCalibration | None,
    nine_d: bool,
    ts: float,
    last_gyro: FloatArray,
    counters: Counters,
) -> CheckedBatch:
    """Guard a batch (N >= 1); ``last_gyro`` [3] is held over rejected gyro samples at its start."""
    n = len(samples)
    t = np.asarray(samples["t_device_s"], dtype=np.float64)
    gyro = np.array(samples["gyro"], dtype=np.float64, order="C")
    accel = np.array(samples["accel"], dtype=np.float64, order="C")
    mag = np.array(samples["mag"], dtype=np.float64, order="C")
    with np.errstate(all="ignore"):
        if calibration is not None:
            gyro, accel = calibration.apply(gyro, accel, samples["temperature_c"])
        gmax = np.max(np.abs(gyro), axis=1)
        g_ok = np.isfinite(gmax) & (gmax <= p.implausible_factor * p.gyro_range_rad_s)
        clipped = g_ok & (gmax >= p.clip_fraction * p.gyro_range_rad_s)
        a_fin = np.all(np.isfinite(accel), axis=1)
        anorm = np.sqrt(np.sum(accel * accel, axis=1))
        a_ok = a_fin & (anorm >= p.accel_min_ms2) & (anorm <= p.accel_max_ms2)
        m_fin = np.all(np.isfinite(mag), axis=1)
        mnorm = np.sqrt(np.sum(mag * mag, axis=1))
        m_ok = m_fin & (mnorm >= p.mag_min_gauss) & (mnorm <= p.mag_max_gauss)
        dt_raw = np.diff(t, prepend=np.nan)
        regular = (dt_raw >= 0.5 * ts) & (dt_raw < 1.5 * ts)
    aclip = saturation.clipped_axes(samples["accel"], p.accel_range_ms2) & a_ok[:, None]
    any_clip = aclip.any(axis=1)
    counters["gyro_rejected"] += int(n - np.count_nonzero(g_ok))
    counters["clipped"] += int(np.count_nonzero(clipped))
    counters["accel_clipped"] += int(np.count_nonzero(any_clip))
    counters["accel_rejected"] += int(n - np.count_nonzero(a_fin))
    counters["accel_gated"] += int(np.count_nonzero(a_fin & ~a_ok))
    if nine_d:
        counters["mag_rejected"] += int(n - np.count_nonzero(m_fin))
        counters["mag_gated"] += int(np.count_nonzero(m_fin & ~m_ok))
    # Hold the last valid rate over rejected gyro samples (forward fill, vectorised).
    if not np.all(g_ok):
        idx = np.where(g_ok, np.arange(n), -1)
        np.maximum.accumulate(idx, out=idx)
        held = np.where((idx >= 0)[:, None], gyro[np.maximum(idx, 0)], last_gyro)
        gyro = np.ascontiguousarray(held)
    accel_seen = np.where((a_fin & (anorm <= p.accel_max_ms2))[:, None], accel, np.nan)
    accel[~a_ok] = 0.0
    with np.errstate(over="ignore", invalid="ignore"):
        mag = mag * GAUSS_TO_UT
    mag[~m_ok] = 0.0
    return CheckedBatch(t, gyro, accel, mag, regular, clipped, aclip, any_clip, accel_seen)


class SampleLists(NamedTuple):
    """A small batch as plain floats: [N] times and [N][3] vectors (calibrated where the host applies it;
    ``raw_accel`` before calibration, for the clipping test)."""

    t: list[float]
    gyro: list[list[float]]
    accel: list[list[float]]
    mag: list[list[float]]
    raw_accel: list[list[float]]


def sample_lists(samples: SampleArray, calibration: ImuCalibration | None) -> SampleLists:
    gyro_a: FloatArray = samples["gyro"]
    accel_a: FloatArray = samples["accel"]
    if calibration is not None:
        with np.errstate(all="ignore"):
            gyro_a, accel_a = calibration.apply(
                np.asarray(gyro_a, np.float64), np.asarray(accel_a, np.float64), samples["temperature_c"]
            )
    accel = accel_a.tolist()
    raw = samples["accel"].tolist() if calibration is not None else accel
    return SampleLists(samples["t_device_s"].tolist(), gyro_a.tolist(), accel, samples["mag"].tolist(), raw)


class SampleCheck(NamedTuple):
    """One sample's verdicts."""

    gyro_ok: bool
    gyro_clipped: bool
    accel_ok: bool
    mag_ok: bool  # always False in 6D (the magnetometer is not looked at)
    accel_clip: tuple[bool, bool, bool]  # accelerometer axes at the range limit
    any_accel_clip: bool


class SampleGuard:
    """``check_batch``'s twin for one sample at a time, in plain floats; counts into ``counters``."""

    def __init__(self, p: TrackerParams, nine_d: bool, counters: Counters):
        self._p = p
        self._nine_d = nine_d
        self._counters = counters
        self._g_lim = p.implausible_factor * p.gyro_range_rad_s
        self._g_clip = p.clip_fraction * p.gyro_range_rad_s
        self._a_lim = saturation.ACCEL_CLIP_FRACTION * p.accel_range_ms2

    def check(self, g: list[float], a: list[float], m: list[float], raw_a: list[float]) -> SampleCheck:
        p, c, isfinite, sqrt = self._p, self._counters, math.isfinite, math.sqrt
        gx, gy, gz = g
        gmax = max(abs(gx), abs(gy), abs(gz))
        g_ok = isfinite(gx) and isfinite(gy) and isfinite(gz) and gmax <= self._g_lim
        clipped = g_ok and gmax >= self._g_clip
        if not g_ok:
            c["gyro_rejected"] += 1
        if clipped:
            c["clipped"] += 1
        ax, ay, az = a
        a_fin = isfinite(ax) and isfinite(ay) and isfinite(az)
        a_ok = a_fin and p.accel_min_ms2 <= sqrt(ax * ax + ay * ay + az * az) <= p.accel_max_ms2
        if not a_fin:
            c["accel_rejected"] += 1
        elif not a_ok:
            c["accel_gated"] += 1
        m_ok = False
        if self._nine_d:
            mx, my, mz = m
            m_fin = isfinite(mx) and isfinite(my) and isfinite(mz)
            m_ok = m_fin and p.mag_min_gauss <= sqrt(mx * mx + my * my + mz * mz) <= p.mag_max_gauss
            if not m_fin:
                c["mag_rejected"] += 1
            elif not m_ok:
                c["mag_gated"] += 1
        if a_ok:
            lim = self._a_lim
            rx, ry, rz = raw_a
            a_clip = (abs(rx) >= lim, abs(ry) >= lim, abs(rz) >= lim)
            any_clip = a_clip[0] or a_clip[1] or a_clip[2]
        else:
            a_clip, any_clip = _NO_CLIP, False
        c["accel_clipped"] += any_clip
        return SampleCheck(g_ok, clipped, a_ok, m_ok, a_clip, any_clip)
