"""Head orientation from the DK2 IMU: VQF wrapped with input guards, gap handling and recovery.

VQF (Laidig & Seel 2023, PyPI ``vqf``) does the estimation: exact exponential-map gyro integration,
inclination from the accelerometer low-passed in an almost-inertial frame, gyro bias estimation, and
(9D) heading from the magnetometer with disturbance rejection. It needs a fixed sample time and finite
input, and some inputs break it (docs/tracking.md, extreme inputs: one +Inf gyro sample or one NaN
magnetometer sample is NaN forever, a clipped gyro burst leaves a 150° error for seconds). The tracker is
the guard around it, in parts:

  * ``riftd.tracking.guards``: each channel of each sample checked on its own (rejected, gated, clipped);
  * ``riftd.tracking.timeline``: device time -> VQF steps (skips, bridged gaps, held gaps, wraps, resets);
  * ``riftd.tracking.recovery``: gyro saturation (bias frozen) and inclination re-seeds;
  * ``riftd.tracking.accel_clip``: clipped accelerometer peaks rebuilt, VQF rolled back and re-fed;
  * ``riftd.tracking.impulse``: the clipped impulse left over filled from each block's velocity balance;
  * ``riftd.tracking.vqf_filter``: the typed way into VQF.

Fast path: runs of samples with regular time and no saturation edge go through one batch call of VQF;
only irregular samples take the per-sample path. Batches of up to ``SMALL_BATCH`` samples (the live
link's reads) take a scalar twin of that path in plain floats. Output quaternions are checked: a
non-finite estimate (which the guards should make impossible) restores the last good state and is counted
as ``estimator_resets``.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, overload

import numpy as np

from riftd.core import quat
from riftd.core.contracts import FusionState
from riftd.core.device_info import DeviceInfo, ImuInfo
from riftd.tracking import frames, prediction
from riftd.tracking.accel_clip import ClipEpisodes, Refed
from riftd.tracking.calibration import ImuCalibration
from riftd.tracking.guards import CheckedBatch, SampleGuard, check_batch, require_samples, sample_lists
from riftd.tracking.history import PoseHistory, PoseOutOfWindow
from riftd.tracking.impulse import ImpulseBlocks, Refill
from riftd.tracking.neck import NeckModel
from riftd.tracking.params import (
    COUNTER_NAMES,
    GAUSS_TO_UT,
    GRAVITY_MS2,
    MODES,
    BoolArray,
    FloatArray,
    IntArray,
    SampleArray,
    TrackerParams,
)
from riftd.tracking.recovery import Recovery
from riftd.tracking.timeline import Admit, Timeline, bridge_rates
from riftd.tracking.vqf_filter import VqfFilter

__all__ = ["SMALL_BATCH", "PoseSample", "Tracker"]

#: Batches up to this size take the scalar path: the live link delivers 1-2 samples per read, where the
#: vectorised path's fixed numpy overhead (~60 small-array calls) would dominate. Both paths give the
#: same result (tests/tracking/test_robustness.py checks it).
SMALL_BATCH = 8
_ZERO3 = np.zeros(3)
_NAN3 = (math.nan, math.nan, math.nan)


@dataclass(frozen=True)
class PoseSample:
    t: float  # device seconds
    q: FloatArray  # [4] (w, x, y, z) head -> world (recentered)
    angular_velocity: FloatArray  # [3] rad/s, head frame, bias-corrected
    predicted: bool


class Tracker:
    """Orientation of the headset from SAMPLE_DTYPE batches. Thread-safe: one thread calls ``update``
    while others read ``orientation``, ``pose_at`` or ``predict`` (an internal lock; each call sees the
    state between two batches). ``params`` are fixed at construction."""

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
        p = self.params
        self._nine_d = mode == "9d"
        self._counters = dict.fromkeys(COUNTER_NAMES, 0)
        self._filter = VqfFilter(self.ts, self._nine_d, p.vqf)
        self._timeline = Timeline(self.ts, p.max_bridge_s, self._counters)
        self._recovery = Recovery(rate_hz, p.recover_heading_9d, self._counters)
        self._guard = SampleGuard(p, self._nine_d, self._counters)
        self._clips = ClipEpisodes(
            self.ts, rate_hz, p.accel_range_ms2, p.rebuild_clipped_accel, self._counters
        )
        self._blocks = ImpulseBlocks(
            self.ts, rate_hz, p.accel_range_ms2, p.fill_clipped_impulse, self._counters
        )
        self._history = PoseHistory(math.ceil(history_s * rate_hz) + 2)
        self._n_alpha = max(3, round(p.accel_window_s * rate_hz) + 1)
        self._last_gyro = np.zeros(3)
        self._q_raw = np.array([1.0, 0.0, 0.0, 0.0])  # head -> world before recenter
        self._omega = np.zeros(3)
        self._yaw_ref = np.array([1.0, 0.0, 0.0, 0.0])  # inverse yaw applied on output
        self._reinit_chunk = max(1, int(0.02 * rate_hz))  # run length while a heading re-arm waits

    # ---- read-only state -------------------------------------------------------------------------
    @property
    def orientation(self) -> FloatArray:
        """[4] (w, x, y, z) head -> world, recentered."""
        with self._lock:
            return quat.mul(self._yaw_ref, self._q_raw)

    @property
    def angular_velocity(self) -> FloatArray:
        """[3] rad/s, head frame, bias-corrected."""
        with self._lock:
            return self._omega.copy()

    @property
    def t(self) -> float:
        """Device time of the last accepted sample, on the caller's (sample) timeline."""
        with self._lock:
            t_last = self._timeline.t_last
            return math.nan if t_last is None else self._timeline.caller_time(t_last)

    @property
    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counters)

    @property
    def calibration_source(self) -> str:
        """'host' when this tracker applies the DK2 calibration, else 'device-or-none'."""
        return "host" if self.calibration is not None else "device-or-none"

    @property
    def saturated(self) -> bool:
        return self._recovery.saturated

    def fusion_state(self) -> FusionState:
        """The filter's bias estimate and flags after the newest sample fused (two or three binding
        calls: the reader builds one per batch)."""
        with self._lock:
            f = self._filter
            bx, by, bz = f.bias().tolist()
            return FusionState(
                (bx, by, bz), f.rest, f.mag_disturbed, self._recovery.saturated, self._clips.active
            )

    @property
    def history(self) -> PoseHistory:
        return self._history

    # ---- update ----------------------------------------------------------------------------------
    def update(self, samples: SampleArray) -> None:
        self.process(samples, want_output=False)

    @overload
    def process(self, samples: SampleArray, want_output: Literal[True] = ...) -> FloatArray: ...
    @overload
    def process(self, samples: SampleArray, want_output: Literal[False]) -> None: ...
    @overload
    def process(self, samples: SampleArray, want_output: bool) -> FloatArray | None: ...

    def process(self, samples: SampleArray, want_output: bool = True) -> FloatArray | None:
        """Fuse a batch; with ``want_output`` return the (recentered) orientation after each input
        sample, [N, 4] (a skipped sample repeats the current estimate)."""
        with self._lock:
            require_samples(samples)
            n = len(samples)
            out = np.empty((n, 4)) if want_output else None
            if n == 0:
                return out
            self._counters["samples"] += n
            if n <= SMALL_BATCH:
                self._process_small(samples, out)
            else:
                self._process_batch(samples, out)
            return out

    def _admit(self, t_raw: float, gyro_next: FloatArray, clipped: bool) -> Admit:
        """Device time, gaps, saturation and re-seeds before a sample is fused (both paths)."""
        adm = self._timeline.admit(t_raw)
        rec, filt = self._recovery, self._filter
        if adm.reseed:
            rec.pending_reseed = True
        if adm.kind is Admit.SKIP:
            self._abandon_refeeds()
            return adm.kind
        if adm.kind is Admit.BRIDGE:
            self._abandon_refeeds()
            g = bridge_rates(self._last_gyro, gyro_next, adm.steps)
            zeros = np.zeros_like(g)
            filt.step_batch(g, zeros, zeros)
        if clipped and not rec.saturated:
            self._abandon_refeeds()
            rec.enter_saturation(filt)
        elif not clipped and rec.saturated:
            self._abandon_refeeds()
            rec.leave_saturation(filt)
        if rec.pending_reseed:
            self._abandon_refeeds()
            rec.reseed(filt)
        return adm.kind

    def _abandon_refeeds(self) -> None:
        """Something a re-feed cannot replay happened (a skipped or bridged step, a filter edit)."""
        self._clips.abandon()
        self._blocks.abandon()

    # ---- the vectorised path ---------------------------------------------------------------------
    def _process_batch(self, samples: SampleArray, out: FloatArray | None) -> None:
        b = check_batch(
            samples, self.params, self.calibration, self._nine_d, self.ts, self._last_gyro, self._counters
        )
        starts, onset, resolve = self._run_starts(b)
        n = len(b.t)
        i = 0
        while i < n:
            kind = self._admit(float(b.t[i]), b.gyro[i], bool(b.clipped[i]))
            if kind is Admit.SKIP:
                if out is not None:
                    out[i] = self.orientation
                i += 1
                continue
            k = int(np.searchsorted(starts, i, side="right"))
            j = int(starts[k]) if k < len(starts) else n
            if self._recovery.heading_left > 0:  # short runs while waiting to re-arm the heading
                j = min(j, i + self._reinit_chunk)
            if onset is not None and onset[i]:
                self._clips.open(self._filter, kind is Admit.STEP)
            self._blocks.start(self._filter)
            cut = self._blocks.run_end(i, b.any_accel_clipped)
            j = j if cut is None else min(j, cut)
            q_enu = self._fuse_run(b, i, j, out)
            ends = resolve is not None and bool(resolve[j - 1])
            g, a, m, c = b.gyro[i:j], b.accel[i:j], b.mag[i:j], b.accel_clipped[i:j]
            refed = self._clips.record(self._filter, g, a, m, c, ends)
            self._take_refed(refed)
            seen, rebuilt = b.accel_seen[i:j], None if refed is None else refed.accel
            if self._blocks.record(g, a, m, c, seen, q_enu, rebuilt):
                self._take_refed(self._blocks.resolve(self._filter))
            i = j

    def _run_starts(self, b: CheckedBatch) -> tuple[IntArray, BoolArray | None, BoolArray | None]:
        """Where runs start (irregular time, a gyro saturation edge, a clipping episode's edges: recovery
        acts between samples), and the episodes' onsets and resolutions ([N] bool, None when none)."""
        n = len(b.t)
        edge = np.zeros(n, dtype=bool)
        edge[0] = True
        edge[1:] = ~b.regular[1:] | (b.clipped[1:] != b.clipped[:-1])
        episodes = self._clips.edges(b.any_accel_clipped)
        if episodes is None:
            return np.flatnonzero(edge), None, None
        onset, resolve = episodes
        edge |= onset  # an episode opens at its first sample and resolves after its last
        edge[1:] |= resolve[:-1]
        return np.flatnonzero(edge), onset, resolve

    def _fuse_run(self, b: CheckedBatch, i: int, j: int, out: FloatArray | None) -> FloatArray:
        """One VQF batch call over samples i..j-1, which need no decision between them; returns the
        estimates after each, [j - i, 4] sensor -> ENU."""
        g = b.gyro[i:j]
        r = self._filter.step_batch(g, b.accel[i:j], b.mag[i:j])
        q_enu = r.quat
        if not np.all(np.isfinite(q_enu[-1])) or not np.all(np.isfinite(r.bias[-1])):
            self._restore_good_state()
            q_enu = np.tile(frames.enu_from_world(self._q_raw), (j - i, 1))
            omega = np.tile(self._omega, (j - i, 1))
        else:
            omega = g - r.bias
        if self._recovery.heading_left > 0:
            disturbed = r.mag_disturbed is not None and bool(r.mag_disturbed[-1])
            self._recovery.after_steps(self._filter, j - i, disturbed)
        q_w = frames.world_from_enu(q_enu)
        te = b.t[i:j] + self._timeline.offset
        self._history.extend(te, q_w, omega)
        if out is not None:
            out[i:j] = quat.mul(self._yaw_ref, q_w)
        self._timeline.t_last = float(te[-1])
        self._q_raw = q_w[-1].copy()
        self._omega = omega[-1].copy()
        self._last_gyro = g[-1].copy()
        self._counters["fused"] += j - i
        return q_enu

    # ---- the scalar path -------------------------------------------------------------------------
    def _process_small(self, samples: SampleArray, out: FloatArray | None) -> None:
        """Scalar twin of the vectorised path (same classification, same VQF calls, one sample each)."""
        s = sample_lists(samples, self.calibration)
        guard, clips, blocks = self._guard, self._clips, self._blocks
        last_valid: list[float] | FloatArray = self._last_gyro
        for k in range(len(s.t)):
            chk = guard.check(s.gyro[k], s.accel[k], s.mag[k], s.raw_accel[k])
            if chk.gyro_ok:
                last_valid = s.gyro[k]
            onset, resolve = clips.edge(chk.any_accel_clip)
            g = np.array(last_valid, dtype=np.float64)
            kind = self._admit(s.t[k], g, chk.gyro_clipped)
            if kind is Admit.SKIP:
                if out is not None:
                    out[k] = self.orientation
                continue
            a = np.array(s.accel[k], dtype=np.float64) if chk.accel_ok else _ZERO3
            if onset:
                clips.open(self._filter, kind is Admit.STEP)
            blocks.start(self._filter)
            m = np.array(s.mag[k], dtype=np.float64) * GAUSS_TO_UT if chk.mag_ok else _ZERO3
            q_w, q_enu = self._fuse_one(s.t[k], g, a, m)
            if out is not None:
                out[k] = quat.mul1(self._yaw_ref, q_w)
            refed = None
            if clips.active:
                c = np.array([chk.accel_clip])
                refed = clips.record(self._filter, g[None], a[None], m[None], c, resolve)
                self._take_refed(refed)
            else:
                clips.push_tail(a, chk.accel_clip)
            if blocks.enabled:
                seen: Sequence[float] = s.accel[k]
                if not math.hypot(*seen) <= self.params.accel_max_ms2:  # NaN compares False
                    seen = _NAN3  # as the batch path's accel_seen
                rebuilt = None if refed is None else refed.accel
                if blocks.record_one(g, a, m, chk.accel_clip, seen, q_enu, rebuilt):
                    self._take_refed(blocks.resolve(self._filter))

    def _fuse_one(
        self, t_raw: float, g: FloatArray, a: FloatArray, m: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """One VQF step; returns the new orientation head -> world [4] (before recenter) and VQF's
        estimate [4] sensor -> ENU."""
        isfinite = math.isfinite
        q_enu, bias = self._filter.step(g, a, m)
        if not all(map(isfinite, q_enu)) or not all(map(isfinite, bias)):
            self._restore_good_state()
            q_w, omega = self._q_raw.copy(), self._omega.copy()
            q_enu = frames.enu_from_world(q_w)
        else:
            q_w, omega = quat.mul1(frames.Q_WORLD_FROM_ENU, q_enu), g - bias
        rec = self._recovery
        if rec.heading_left > 0:
            rec.after_steps(self._filter, 1, self._filter.mag_disturbed)
        te = t_raw + self._timeline.offset
        self._history.append(te, q_w, omega)
        self._timeline.t_last = te
        self._q_raw, self._omega, self._last_gyro = q_w, omega, g
        self._counters["fused"] += 1
        return q_w, q_enu

    # ---- faults ----------------------------------------------------------------------------------
    def _take_refed(self, refed: Refed | Refill | None) -> None:
        """A clipping episode or impulse block was re-fed: its estimate replaces the provisional one
        (history keeps the provisional poses)."""
        if refed is None:
            return
        if refed.estimate is None:
            self._restore_good_state()
            return
        q_enu, omega = refed.estimate
        self._q_raw = quat.mul1(frames.Q_WORLD_FROM_ENU, q_enu)
        self._omega = omega

    def _restore_good_state(self) -> None:
        """Last resort: rebuild VQF at the last good orientation (the guards make this unreachable in
        every case we know; it exists so that an unknown one cannot poison the estimate forever)."""
        self._abandon_refeeds()
        self._counters["estimator_resets"] += 1
        self._filter.reset(frames.enu_from_world(self._q_raw))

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
            off = self._timeline.offset
            t_last = self._timeline.t_last
            ti = t + off  # internal (unwrapped, monotonic) timeline
            h = self._history
            if t_last is not None and len(h):
                oldest, newest = float(h.t[0]), t_last
                if not (oldest <= ti <= newest + prediction.MAX_HORIZON_S):
                    raise PoseOutOfWindow(t, oldest - off, newest - off, prediction.MAX_HORIZON_S)
            if t_last is not None and ti > t_last:
                return self.predict(t)
            if len(h) == 0:
                return PoseSample(t, self.orientation, self.angular_velocity, False)
            q, w = h.at(ti)
            return PoseSample(t, quat.mul(self._yaw_ref, q), w, False)

    def angular_acceleration(self) -> FloatArray:
        """[3] rad/s^2: least-squares slope of the bias-corrected rate over the last ``accel_window_s``."""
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
            t_last = self._timeline.t_last
            t_now = 0.0 if t_last is None else self._timeline.caller_time(t_last)
            h = float(prediction.clamp_horizon(float(t_display) - t_now, self._omega, speed_scaled))
            alpha = self.angular_acceleration() if method == "constant_acceleration" else None
            q = prediction.predict(self._q_raw, self._omega, h, method, alpha)
            w = self._omega + (alpha * h if alpha is not None else 0.0)
            return PoseSample(t_now + h, quat.mul(self._yaw_ref, q), w, h > 0)

    def eye_positions(self, q: FloatArray, ipd_m: float | None = None) -> tuple[FloatArray, FloatArray]:
        """World (left, right) eye positions [3] each for orientation ``q`` [4] (``NeckModel``)."""
        return self.neck.eye_positions(q, ipd_m)
