"""Head orientation from the DK2 IMU: VQF wrapped with input guards, gap handling and recovery.

VQF (Laidig & Seel 2023, PyPI ``vqf``) does the estimation: exact exponential-map gyro integration,
inclination from the accelerometer low-passed in an almost-inertial frame, gyro bias estimation, and
(9D) heading from the magnetometer with disturbance rejection. It needs a fixed sample time and finite
input, and some inputs break it (docs/tracking.md, extreme inputs: one +Inf gyro sample or one NaN magnetometer sample is NaN
forever, a clipped gyro burst leaves a 150° error for seconds). This module is the guard around it:

Time (VQF steps are a fixed ``Ts = 1/rate_hz``; device time decides how many steps a sample is):
  * dt = t - t_last (last accepted sample). round(dt/Ts) == 1: one VQF step (jitter within ±Ts/2).
  * dt <= 0 (duplicate, out of order) or round(dt/Ts) == 0 (early): the sample is skipped and counted.
  * 2..N steps and dt <= ``max_bridge_s`` (dropped samples, USB hiccup): the missing steps are bridged
    with gyro-only steps at rates interpolated between the samples either side, then the sample is fused.
  * dt > ``max_bridge_s`` (a stall of seconds): a gap. Nothing is integrated across it (no huge step with a
    stale rate); the orientation is held and the inclination is re-seeded from the accelerometer.
  * a backward jump larger than ``max_bridge_s``: a 32-bit µs wrap (unwrapped by +2^32 µs) if that makes
    it a short forward step, otherwise a timeline reset handled like a gap. Drivers already unwrap; this
    is the guard.
Channels (each checked per sample, rejected independently, counted):
  * gyro non-finite or beyond 4x the range: rejected, the last valid rate is held for that step.
  * gyro at >= 98 % of the range (``clip_fraction``): clipped. Clipped samples are integrated
    (the best rate there is), the bias estimate is frozen, and when the gyro is back in range the
    inclination is re-seeded from the accelerometer (VQF's accelerometer low-pass restarts its averaging,
    so the next samples pull inclination to gravity at once) and, in 9D with an undisturbed field,
    heading re-converges quickly from the magnetometer (VQF's start-up gain).
  * accelerometer axis at >= 98 % of the Range report's full scale: clipped. Each clipped run is rebuilt
    (``riftd.tracking.saturation``): VQF is snapshotted at the run's first sample, fed provisionally, and
    once two unclipped samples give the exit slope it is rolled back and re-fed with the rebuilt peak, so the
    gravity low-pass sees (nearly) the true impulse and the state stays that of a filter that never saw the
    clip. Skipping clipped samples instead removes whole peaks and biases inclination far more.
  * accelerometer non-finite, or |a| outside [``accel_min_ms2``, ``accel_max_ms2``] (free fall, beyond the ±16 g range): not passed to
    VQF for that sample (gyro-only step), so there is no correction toward a meaningless gravity vector
    and no division by a zero norm.
  * magnetometer non-finite or |m| outside [mag_min, mag_max] gauss: not passed to VQF (9D only).
Fast path: runs of samples with regular time and no saturation edge go through ``VQF.updateBatch`` in one
call (missing acc/mag marked as VQF's documented ``[0, 0, 0]``); only irregular samples take the per-sample
path. Output quaternions are checked: a non-finite estimate (which the guards should make impossible)
restores the last good state and is counted as ``estimator_resets``.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from vqf import VQF

from riftd.core import quat
from riftd.core.sensor import DeviceInfo, ImuInfo
from riftd.tracking import frames, prediction, saturation
from riftd.tracking.calibration import ImuCalibration
from riftd.tracking.history import PoseHistory, PoseOutOfWindow
from riftd.tracking.neck import NeckModel

GRAVITY_MS2 = 9.80665
GAUSS_TO_UT = 100.0  # VQF is unit-agnostic for mag (relative thresholds); µT keeps values O(10)
WRAP_S = 2.0**32 * 1e-6  # DK2 32-bit µs timestamp period (docs/dk2-protocol.md §7)
MODES = ("6d", "9d")
#: Batches up to this size take the scalar path: the live link delivers 1-2 samples per read, where the
#: vectorised path's fixed numpy overhead (~60 small-array calls) would dominate. Both paths give the
#: same result (tests/tracking/test_robustness.py checks it).
SMALL_BATCH = 8
_ZERO3 = np.zeros(3)
_NO_CLIP = (False, False, False)
_NEEDED_FIELDS = frozenset(("t_device_s", "gyro", "accel", "mag", "temperature_c"))

COUNTER_NAMES = (
    "samples",  # samples given to update()
    "fused",  # samples that advanced the estimator
    "gyro_rejected",  # non-finite or implausible gyro (last valid rate held)
    "accel_rejected",  # non-finite accelerometer
    "accel_gated",  # finite but |a| far from g: gyro-only step
    "mag_rejected",  # non-finite magnetometer
    "mag_gated",  # zero or implausible field norm
    "clipped",  # gyro samples at the range limit
    "accel_clipped",  # accelerometer samples with an axis at the range limit
    "accel_rebuilt",  # of those, samples re-fed with the rebuilt peak
    "accel_rebuild_abandoned",  # clipped episodes left as measured (irregular time, plateau, gated sample)
    "saturation_events",
    "recoveries",  # inclination re-seeds (after saturation or a long gap)
    "duplicates",  # dt == 0
    "out_of_order",  # dt < 0 (small)
    "early",  # 0 < dt < Ts/2
    "time_rejected",  # non-finite timestamp
    "gaps",  # bridged short gaps
    "bridged_samples",  # gyro-only steps inserted for them
    "long_gaps",  # gaps held, not integrated
    "time_wraps",
    "time_resets",
    "estimator_resets",
)


@dataclass
class TrackerParams:
    """Guard thresholds; VQF's own parameters go in ``vqf`` (VQF defaults otherwise)."""

    gyro_range_rad_s: float = math.radians(
        2000.0
    )  # the DK2 firmware's default ramp (docs/dk2-protocol.md §3.4)
    # The DK2's power-on accelerometer Range is +-4 g (docs/dk2-protocol.md §3.4); the device's Range report
    # overrides it.
    accel_range_ms2: float = 4.0 * GRAVITY_MS2
    rebuild_clipped_accel: bool = True
    clip_fraction: float = 0.98  # |ω_axis| >= this x range counts as clipped
    implausible_factor: float = 4.0  # |ω_axis| beyond this x range is garbage, not motion
    # Accept |a| in [min, max]. VQF low-passes the vector in an almost-inertial frame, so transient
    # accelerations average out and a narrow band only throws information away (on BROAD's hand-held
    # trials a g ± 0.75 g band rejected 16 % of trial 30 and tripled its error). The gate removes what is
    # meaningless as gravity: near free fall, and beyond the DK2's ±16 g ramp.
    accel_min_ms2: float = 0.2 * GRAVITY_MS2
    accel_max_ms2: float = 16.5 * GRAVITY_MS2
    mag_min_gauss: float = 0.01
    mag_max_gauss: float = 20.0
    # Gaps up to this are bridged with rates interpolated between the samples either side (exact for
    # constant rate, e.g. a 0.4 s stall while turning); longer ones are held: head motion reverses within
    # about half a second, so extrapolating further is a guess, not a measurement.
    max_bridge_s: float = 0.5
    accel_window_s: float = 0.014  # angular-acceleration LS window (5 samples at BROAD's 285.7 Hz)
    recover_heading_9d: bool = True
    vqf: dict = field(default_factory=dict)


@dataclass(frozen=True)
class PoseSample:
    t: float  # device seconds
    q: np.ndarray  # (w, x, y, z) head -> world (recentered)
    angular_velocity: np.ndarray  # rad/s, head frame, bias-corrected
    predicted: bool


_SKIP, _STEP, _BRIDGE = 0, 1, 2


@dataclass
class _ClipEpisode:
    """An accelerometer clipping episode in progress: VQF's state before it and what it was fed since."""

    state: dict
    pre_acc: np.ndarray  # [<=2, 3] the samples before it (entry slopes)
    pre_clip: np.ndarray
    gyro: list[np.ndarray] = field(default_factory=list)
    acc: list[np.ndarray] = field(default_factory=list)
    mag: list[np.ndarray] = field(default_factory=list)
    clip: list[np.ndarray] = field(default_factory=list)
    rows: int = 0


class Tracker:
    """Orientation of the headset from SAMPLE_DTYPE batches. Thread-safe: one thread calls ``update``
    while others read ``orientation``, ``pose_at`` or ``predict`` (an internal lock; each call sees the
    state between two batches)."""

    def __init__(
        self,
        mode: str = "6d",
        history_s: float = 2.0,
        neck: NeckModel | None = None,
        device: DeviceInfo | None = None,
        rate_hz: float = 1000.0,
        params: TrackerParams | None = None,
    ):
        if mode not in MODES:
            raise ValueError(f"tracker mode must be one of {MODES}, got {mode!r}")
        rate_hz = float(rate_hz)
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
        history_s = float(history_s)
        if not (math.isfinite(history_s) and history_s >= 0):
            raise ValueError(f"history_s must be a non-negative number, got {history_s!r}")
        self.mode = mode
        self._lock = threading.RLock()  # update() on the reader thread, predict()/pose_at() from others
        self.rate_hz = rate_hz
        self.ts = 1.0 / rate_hz
        self.params = params or TrackerParams()
        imu = device.imu if device is not None else ImuInfo()
        rng_dps = imu.gyro_range_dps
        if rng_dps is not None and math.isfinite(rng_dps) and rng_dps > 0:
            # the ramp the headset reports decides where clipping starts (docs/dk2-protocol.md §3.4)
            self.params = dataclasses.replace(self.params, gyro_range_rad_s=math.radians(rng_dps))
        rng_g = imu.accel_range_g
        if rng_g is not None and math.isfinite(rng_g) and rng_g > 0:
            self.params = dataclasses.replace(self.params, accel_range_ms2=float(rng_g) * GRAVITY_MS2)
        self.neck = neck or NeckModel()
        self.calibration = ImuCalibration.from_device(device)
        self._vqf = VQF(self.ts, **self.params.vqf)
        self._history = PoseHistory(math.ceil(history_s * rate_hz) + 2)
        self._n_alpha = max(3, round(self.params.accel_window_s * rate_hz) + 1)
        self._counters = dict.fromkeys(COUNTER_NAMES, 0)
        self._t_last: float | None = None
        self._t_offset = 0.0
        self._last_gyro = np.zeros(3)
        self._q_raw = np.array([1.0, 0.0, 0.0, 0.0])  # head -> world before recenter
        self._omega = np.zeros(3)
        self._yaw_ref = np.array([1.0, 0.0, 0.0, 0.0])  # inverse yaw applied on output
        self._saturated = False
        self._bias_snapshot: tuple[np.ndarray, np.ndarray] | None = None
        self._pending_reseed = False
        self._heading_reinit_left = 0
        self._reinit_chunk = max(1, int(0.02 * rate_hz))
        # accelerometer clipping: the last two fed samples (accel, clipped axes) and the open episode
        self._tail: list[tuple[Any, Any]] = []  # the last two fed samples: (accel row, clipped-axes row)
        self._episode: _ClipEpisode | None = None
        self._flag_tail = (False, False)  # were the last two samples clipped (any axis)?
        self._episode_max = 2 * round(saturation.DECLIP_MAX_S * rate_hz) + 2

    # ---- read-only state -------------------------------------------------------------------------
    @property
    def orientation(self) -> np.ndarray:
        with self._lock:
            return quat.mul(self._yaw_ref, self._q_raw)

    @property
    def angular_velocity(self) -> np.ndarray:
        with self._lock:
            return self._omega.copy()

    @property
    def t(self) -> float:
        """Device time of the last accepted sample, on the caller's (sample) timeline."""
        with self._lock:
            return float("nan") if self._t_last is None else self._t_last - self._t_offset

    @property
    def counters(self) -> dict:
        with self._lock:
            return dict(self._counters)

    @property
    def calibration_source(self) -> str:
        """'host' when this tracker applies the DK2 calibration, else 'device-or-none'."""
        return "host" if self.calibration is not None else "device-or-none"

    @property
    def saturated(self) -> bool:
        return self._saturated

    @property
    def history(self) -> PoseHistory:
        return self._history

    # ---- update ----------------------------------------------------------------------------------
    def update(self, samples: np.ndarray) -> None:
        self.process(samples, want_output=False)

    def process(self, samples: np.ndarray, want_output: bool = True) -> np.ndarray | None:
        """Fuse a batch; with ``want_output`` return the (recentered) orientation after each input
        sample, [N, 4] (a skipped sample repeats the current estimate)."""
        with self._lock:
            return self._process(samples, want_output)

    def _process(self, samples: np.ndarray, want_output: bool) -> np.ndarray | None:
        names = getattr(getattr(samples, "dtype", None), "names", None)
        if names is None or not _NEEDED_FIELDS.issubset(names):
            raise TypeError(
                f"Tracker.update expects a SAMPLE_DTYPE array (fields {sorted(_NEEDED_FIELDS)}), "
                f"got {type(samples).__name__} with fields {names}"
            )
        n = len(samples)
        out = np.empty((n, 4)) if want_output else None
        if n == 0:
            return out
        if n <= SMALL_BATCH:
            self._process_small(samples, out)
            return out
        p = self.params
        c = self._counters
        c["samples"] += n
        t = np.asarray(samples["t_device_s"], dtype=np.float64)
        gyro = np.array(samples["gyro"], dtype=np.float64, order="C")
        accel = np.array(samples["accel"], dtype=np.float64, order="C")
        mag = np.array(samples["mag"], dtype=np.float64, order="C")
        with np.errstate(all="ignore"):
            if self.calibration is not None:
                gyro, accel = self.calibration.apply(gyro, accel, samples["temperature_c"])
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
            regular = (dt_raw >= 0.5 * self.ts) & (dt_raw < 1.5 * self.ts)
        aclip = saturation.clipped_axes(samples["accel"], p.accel_range_ms2) & a_ok[:, None]
        any_clip = aclip.any(axis=1)
        c["gyro_rejected"] += int(n - np.count_nonzero(g_ok))
        c["clipped"] += int(np.count_nonzero(clipped))
        c["accel_clipped"] += int(np.count_nonzero(any_clip))
        c["accel_rejected"] += int(n - np.count_nonzero(a_fin))
        c["accel_gated"] += int(np.count_nonzero(a_fin & ~a_ok))
        if self.mode == "9d":
            c["mag_rejected"] += int(n - np.count_nonzero(m_fin))
            c["mag_gated"] += int(np.count_nonzero(m_fin & ~m_ok))
        # Hold the last valid rate over rejected gyro samples (forward fill, vectorised).
        if not np.all(g_ok):
            idx = np.where(g_ok, np.arange(n), -1)
            np.maximum.accumulate(idx, out=idx)
            held = np.where((idx >= 0)[:, None], gyro[np.maximum(idx, 0)], self._last_gyro)
            gyro = np.ascontiguousarray(held)
        accel[~a_ok] = 0.0  # VQF's documented "no sample" marker
        with np.errstate(over="ignore", invalid="ignore"):
            mag = mag * GAUSS_TO_UT
        mag[~m_ok] = 0.0
        # Run boundaries: irregular time, or a saturation edge (recovery acts between samples).
        edge = np.zeros(n, dtype=bool)
        edge[0] = True
        edge[1:] = ~regular[1:] | (clipped[1:] != clipped[:-1])
        onset = resolve = None
        if self.params.rebuild_clipped_accel and (
            any_clip.any() or self._flag_tail[-1] or self._flag_tail[-2]
        ):
            # accelerometer clipping episodes open at a clipped sample after an unclipped one and resolve at
            # the second unclipped sample in a row: both must be run boundaries
            flags = np.concatenate((self._flag_tail, any_clip))
            onset = any_clip & ~flags[1:-1]
            resolve = ~any_clip & ~flags[1:-1] & flags[:-2]
            edge |= onset
            edge[1:] |= resolve[:-1]
        if len(any_clip) >= 2:
            self._flag_tail = (bool(any_clip[-2]), bool(any_clip[-1]))
        else:
            self._flag_tail = (self._flag_tail[-1], bool(any_clip[-1]))
        starts = np.flatnonzero(edge)
        i = 0
        while i < n:
            kind, steps = self._admit(t[i])
            if kind == _SKIP:
                self._abandon_episode()
                if out is not None:
                    out[i] = self.orientation
                i += 1
                continue
            if kind == _BRIDGE:
                self._abandon_episode()
                self._bridge(gyro[i], steps)
            if clipped[i] and not self._saturated:
                self._enter_saturation()
            elif not clipped[i] and self._saturated:
                self._leave_saturation()
            if self._pending_reseed:
                self._reseed()
            k = int(np.searchsorted(starts, i, side="right"))
            j = int(starts[k]) if k < len(starts) else n
            if self._heading_reinit_left > 0:  # short runs while waiting to re-arm the heading
                j = min(j, i + self._reinit_chunk)
            if onset is not None and onset[i]:
                self._open_episode(kind == _STEP)
            self._fuse_run(t, gyro, accel, mag, i, j, out)
            self._after_fused(
                gyro[i:j], accel[i:j], mag[i:j], aclip[i:j], resolve is not None and resolve[j - 1]
            )
            i = j
        return out

    # ---- accelerometer clipping episodes (riftd.tracking.saturation) --------------------------------
    def _open_episode(self, adjacent: bool) -> None:
        """Snapshot VQF before the first clipped sample; ``adjacent``: the tail samples lead up to it."""
        if self._episode is None:
            pre = self._tail if adjacent else []
            self._episode = _ClipEpisode(
                self._vqf.state,
                np.array([r[0] for r in pre], dtype=np.float64).reshape(-1, 3),
                np.array([r[1] for r in pre], dtype=bool).reshape(-1, 3),
            )

    def _abandon_episode(self) -> None:
        if self._episode is not None:
            self._episode = None
            self._counters["accel_rebuild_abandoned"] += 1

    def _after_fused(
        self, g: np.ndarray, a: np.ndarray, m: np.ndarray, clip: np.ndarray, resolve: bool
    ) -> None:
        """Record rows VQF was just fed ([k, 3] each) in the open episode; resolve it at its end."""
        ep = self._episode
        if ep is not None:
            ep.gyro.append(g)
            ep.acc.append(a)
            ep.mag.append(m)
            ep.clip.append(clip)
            ep.rows += len(g)
            if ep.rows > self._episode_max:  # a plateau, not a peak: left as measured
                self._abandon_episode()
            elif resolve:
                a, clip = self._resolve_episode(), np.concatenate(ep.clip)
        self._tail = [*self._tail, *zip(a[-2:], clip[-2:], strict=True)][-2:]

    def _resolve_episode(self) -> np.ndarray:
        """Rebuild the clipped peaks, roll VQF back and re-feed the episode; returns the accel fed."""
        ep = self._episode
        assert ep is not None
        self._episode = None
        acc, clip = np.concatenate(ep.acc), np.concatenate(ep.clip)
        if not np.all(np.any(acc != 0.0, axis=1)):  # a gated sample inside: nothing sound to rebuild
            self._counters["accel_rebuild_abandoned"] += 1
            return acc
        k = len(ep.pre_acc)
        rebuilt = saturation.reconstruct(
            np.concatenate((ep.pre_acc, acc)),
            np.concatenate((ep.pre_clip, clip)),
            self.ts,
            self.params.accel_range_ms2,
        )[k:]
        changed = int(np.count_nonzero(np.any(rebuilt != acc, axis=1)))
        if changed == 0:
            self._counters["accel_rebuild_abandoned"] += 1
            return acc
        gyro = np.concatenate(ep.gyro)
        self._vqf.state = ep.state
        if self.mode == "9d":
            r = self._vqf.updateBatch(gyro, rebuilt, np.ascontiguousarray(np.concatenate(ep.mag)))
            q_enu = r["quat9D"][-1]
        else:
            r = self._vqf.updateBatch(gyro, rebuilt)
            q_enu = r["quat6D"][-1]
        bias = r["bias"][-1]
        if not (np.all(np.isfinite(q_enu)) and np.all(np.isfinite(bias))):
            self._restore_good_state()
            return acc
        self._q_raw = quat.mul1(frames.Q_WORLD_FROM_ENU, q_enu)
        self._omega = gyro[-1] - bias
        self._counters["accel_rebuilt"] += changed
        return rebuilt

    def _process_small(self, samples: np.ndarray, out: np.ndarray | None) -> None:
        """Scalar twin of the vectorised path (same classification, same VQF calls, one sample each)."""
        p = self.params
        c = self._counters
        n = len(samples)
        c["samples"] += n
        gyro_a = samples["gyro"]
        accel_a = samples["accel"]
        if self.calibration is not None:
            with np.errstate(all="ignore"):
                gyro_a, accel_a = self.calibration.apply(
                    np.asarray(gyro_a, np.float64), np.asarray(accel_a, np.float64), samples["temperature_c"]
                )
        ts = samples["t_device_s"].tolist()
        gs, as_, ms = gyro_a.tolist(), accel_a.tolist(), samples["mag"].tolist()
        raw_acc = samples["accel"].tolist() if self.calibration is not None else as_
        a_lim = saturation.ACCEL_CLIP_FRACTION * p.accel_range_ms2
        rebuild = p.rebuild_clipped_accel
        tail = self._tail
        g_lim, clip = p.implausible_factor * p.gyro_range_rad_s, p.clip_fraction * p.gyro_range_rad_s
        isfinite, sqrt = math.isfinite, math.sqrt
        nine = self.mode == "9d"
        last_valid = self._last_gyro
        for k in range(n):
            gx, gy, gz = gs[k]
            gmax = max(abs(gx), abs(gy), abs(gz))
            g_ok = isfinite(gx) and isfinite(gy) and isfinite(gz) and gmax <= g_lim
            clipped = g_ok and gmax >= clip
            if g_ok:
                last_valid = gs[k]
            else:
                c["gyro_rejected"] += 1
            if clipped:
                c["clipped"] += 1
            ax, ay, az = as_[k]
            a_fin = isfinite(ax) and isfinite(ay) and isfinite(az)
            a_ok = a_fin and p.accel_min_ms2 <= sqrt(ax * ax + ay * ay + az * az) <= p.accel_max_ms2
            if not a_fin:
                c["accel_rejected"] += 1
            elif not a_ok:
                c["accel_gated"] += 1
            m_ok = False
            if nine:
                mx, my, mz = ms[k]
                m_fin = isfinite(mx) and isfinite(my) and isfinite(mz)
                m_ok = m_fin and p.mag_min_gauss <= sqrt(mx * mx + my * my + mz * mz) <= p.mag_max_gauss
                if not m_fin:
                    c["mag_rejected"] += 1
                elif not m_ok:
                    c["mag_gated"] += 1
            if a_ok:
                rx, ry, rz = raw_acc[k]
                a_clip = (abs(rx) >= a_lim, abs(ry) >= a_lim, abs(rz) >= a_lim)
                any_clip = a_clip[0] or a_clip[1] or a_clip[2]
            else:
                a_clip, any_clip = _NO_CLIP, False
            c["accel_clipped"] += any_clip
            prev2, prev1 = self._flag_tail
            self._flag_tail = (prev1, any_clip)
            onset = rebuild and any_clip and not prev1
            resolve = rebuild and not any_clip and not prev1 and prev2
            kind, steps = self._admit(ts[k])
            if kind == _SKIP:
                self._abandon_episode()
                if out is not None:
                    out[k] = self.orientation
                continue
            g = np.array(last_valid, dtype=np.float64)
            if kind == _BRIDGE:
                self._abandon_episode()
                self._bridge(g, steps)
            if clipped and not self._saturated:
                self._enter_saturation()
            elif not clipped and self._saturated:
                self._leave_saturation()
            if self._pending_reseed:
                self._reseed()
            a = np.array(as_[k], dtype=np.float64) if a_ok else _ZERO3
            if onset:
                self._open_episode(kind == _STEP)
            m = np.array(ms[k], dtype=np.float64) * GAUSS_TO_UT if nine and m_ok else _ZERO3
            if nine:
                self._vqf.update(g, a, m)
                q_enu = self._vqf.getQuat9D()
            else:
                self._vqf.update(g, a)
                q_enu = self._vqf.getQuat6D()
            bias = self._vqf.getBiasEstimate()[0]
            if not all(map(isfinite, q_enu)) or not all(map(isfinite, bias)):
                self._restore_good_state()
                q_w, omega = self._q_raw.copy(), self._omega.copy()
            else:
                q_w, omega = quat.mul1(frames.Q_WORLD_FROM_ENU, q_enu), g - bias
            if self._heading_reinit_left > 0:
                self._heading_reinit_left -= 1
                if not self._vqf.getMagDistDetected():
                    self._rearm_heading()
            te = ts[k] + self._t_offset
            self._history.append(te, q_w, omega)
            if out is not None:
                out[k] = quat.mul1(self._yaw_ref, q_w)
            self._t_last = te
            self._q_raw, self._omega, self._last_gyro = q_w, omega, g
            c["fused"] += 1
            if self._episode is not None:
                self._after_fused(g[None], a[None], m[None], np.array([a_clip]), resolve)
                tail = self._tail
            else:
                tail.append((a, a_clip))
                if len(tail) > 2:
                    del tail[0]

    def _admit(self, t_raw: float) -> tuple[int, int]:
        """Decide what a sample at device time t_raw (before offset) does; may adjust the offset."""
        c = self._counters
        if not math.isfinite(t_raw):
            c["time_rejected"] += 1
            return _SKIP, 0
        te = t_raw + self._t_offset
        if self._t_last is None:
            return _STEP, 1
        dt = te - self._t_last
        p = self.params
        if dt < -p.max_bridge_s:
            wrapped = dt + WRAP_S
            if 0.5 * self.ts <= wrapped <= p.max_bridge_s:
                self._t_offset += WRAP_S
                c["time_wraps"] += 1
                dt = wrapped
            else:
                self._t_offset += self._t_last + self.ts - te
                c["time_resets"] += 1
                self._pending_reseed = True
                return _STEP, 1
        if dt <= 0:
            c["duplicates" if dt == 0 else "out_of_order"] += 1
            return _SKIP, 0
        steps = round(dt / self.ts)
        if steps == 0:
            c["early"] += 1
            return _SKIP, 0
        if steps == 1:
            return _STEP, 1
        if dt <= p.max_bridge_s:
            c["gaps"] += 1
            c["bridged_samples"] += steps - 1
            return _BRIDGE, steps
        c["long_gaps"] += 1
        self._pending_reseed = True
        return _STEP, 1

    def _bridge(self, gyro_next: np.ndarray, steps: int) -> None:
        """Gyro-only steps for the steps - 1 missing samples, rates interpolated linearly."""
        u = (np.arange(1, steps) / steps)[:, None]
        g = np.ascontiguousarray((1.0 - u) * self._last_gyro + u * gyro_next)
        zeros = np.zeros_like(g)
        if self.mode == "9d":
            self._vqf.updateBatch(g, zeros, zeros)
        else:
            self._vqf.updateBatch(g, zeros)

    def _enter_saturation(self) -> None:
        self._abandon_episode()
        self._saturated = True
        self._counters["saturation_events"] += 1
        s = self._vqf.state
        self._bias_snapshot = (np.array(s["bias"]), np.array(s["biasP"]))

    def _leave_saturation(self) -> None:
        self._abandon_episode()
        self._saturated = False
        s = self._vqf.state
        if self._bias_snapshot is not None:  # bias learnt from a wrong inclination is worse than none
            s["bias"], s["biasP"] = self._bias_snapshot
            self._bias_snapshot = None
        self._vqf.state = s
        self._pending_reseed = True

    def _reseed(self) -> None:
        """Restart VQF's accelerometer low-pass: its averaging start-up makes the next samples define
        the inclination (full correction), heading untouched. In 9D with an undisturbed field, re-arm
        VQF's fast initial heading convergence too."""
        self._abandon_episode()
        self._pending_reseed = False
        self._counters["recoveries"] += 1
        s = self._vqf.state
        s["accLpState"] = np.full(np.shape(s["accLpState"]), np.nan)
        self._vqf.state = s
        if self.mode == "9d" and self.params.recover_heading_9d:
            # The field looks disturbed while the inclination is still wrong (dip mismatch); re-arm the
            # fast heading convergence as soon as VQF sees it undisturbed again, within a few seconds.
            self._heading_reinit_left = int(3.0 * self.rate_hz)

    def _fuse_run(self, t, gyro, accel, mag, i: int, j: int, out) -> None:
        g = gyro[i:j]
        if self.mode == "9d":
            r = self._vqf.updateBatch(g, accel[i:j], mag[i:j])
            q_enu = r["quat9D"]
        else:
            r = self._vqf.updateBatch(g, accel[i:j])
            q_enu = r["quat6D"]
        if not np.all(np.isfinite(q_enu[-1])) or not np.all(np.isfinite(r["bias"][-1])):
            self._restore_good_state()
            q_enu = np.tile(frames.enu_from_world(self._q_raw), (j - i, 1))
            omega = np.tile(self._omega, (j - i, 1))
        else:
            omega = g - r["bias"]
        if self._heading_reinit_left > 0:
            self._maybe_reinit_heading(r, j - i)
        q_w = frames.world_from_enu(q_enu)
        te = t[i:j] + self._t_offset
        self._history.extend(te, q_w, omega)
        if out is not None:
            out[i:j] = quat.mul(self._yaw_ref, q_w)
        self._t_last = float(te[-1])
        self._q_raw = q_w[-1].copy()
        self._omega = omega[-1].copy()
        self._last_gyro = g[-1].copy()
        self._counters["fused"] += j - i

    def _maybe_reinit_heading(self, r: dict, n: int) -> None:
        self._heading_reinit_left -= n
        if not bool(r["magDistDetected"][-1]):
            self._rearm_heading()

    def _rearm_heading(self) -> None:
        s = self._vqf.state
        s["kMagInit"] = 1.0
        self._vqf.state = s
        self._heading_reinit_left = 0

    def _restore_good_state(self) -> None:
        """Last resort: rebuild VQF at the last good orientation (the guards make this unreachable in
        every case we know; it exists so that an unknown one cannot poison the estimate forever)."""
        self._abandon_episode()
        self._counters["estimator_resets"] += 1
        self._vqf = VQF(self.ts, **self.params.vqf)
        s = self._vqf.state
        s["gyrQuat"] = frames.enu_from_world(self._q_raw)
        self._vqf.state = s

    # ---- outputs ---------------------------------------------------------------------------------
    def recenter(self) -> None:
        """Zero the yaw now: the current forward direction becomes world -Z (pitch and roll kept)."""
        with self._lock:
            self._yaw_ref = frames.yaw_quat(-float(frames.yaw_of(self._q_raw)))

    def pose_at(self, t: float) -> PoseSample:
        """Pose at device time t (the samples' timeline): slerp from history for past times, prediction
        for future times up to the prediction clamp. Outside that window it raises ``PoseOutOfWindow``
        (naming the window) rather than answer with a pose from another time. Internally times are kept
        monotonic across a wrap or timeline reset; callers always use the times their samples carry."""
        t = float(t)
        with self._lock:
            ti = t + self._t_offset  # internal (unwrapped, monotonic) timeline
            h = self._history
            if self._t_last is not None and len(h):
                oldest, newest = float(h.t[0]), self._t_last
                if not (oldest <= ti <= newest + prediction.MAX_HORIZON_S):
                    off = self._t_offset
                    raise PoseOutOfWindow(t, oldest - off, newest - off, prediction.MAX_HORIZON_S)
            if self._t_last is not None and ti > self._t_last:
                return self.predict(t)
            if len(h) == 0:
                return PoseSample(t, self.orientation, self.angular_velocity, False)
            q, w = h.at(ti)
            return PoseSample(t, quat.mul(self._yaw_ref, q), w, False)

    def angular_acceleration(self) -> np.ndarray:
        """Least-squares slope of the bias-corrected rate over the last ``accel_window_s``."""
        with self._lock:
            h = self._history
            m = min(len(h), self._n_alpha)
            if m < 3:
                return np.zeros(3)
            return prediction.ls_slope(h.t[-m:], h.w[-m:])

    def predict(
        self, t_display: float, method: str = "constant_velocity", speed_scaled: bool = False
    ) -> PoseSample:
        """Pose at a future display time; horizon = t_display - t, clamped to [0, 0.1] s."""
        if method not in prediction.METHODS:
            raise ValueError(f"unknown prediction method {method!r}; expected one of {prediction.METHODS}")
        with self._lock:
            t_now = 0.0 if self._t_last is None else self._t_last - self._t_offset  # caller's timeline
            h = float(prediction.clamp_horizon(float(t_display) - t_now, self._omega, speed_scaled))
            alpha = self.angular_acceleration() if method == "constant_acceleration" else None
            q = prediction.predict(self._q_raw, self._omega, h, method, alpha)
            w = self._omega + (alpha * h if alpha is not None else 0.0)
            return PoseSample(t_now + h, quat.mul(self._yaw_ref, q), w, h > 0)

    def eye_positions(self, q: np.ndarray, ipd_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        return self.neck.eye_positions(q, ipd_m)
