"""Accelerometer impulse blocks: the clipped impulse that the short-peak rebuild leaves open, filled from
the velocity balance of each block and applied by rolling VQF back and re-feeding the block
(``riftd.tracking.saturation``, stage 2).

A block is ``IMPULSE_BLOCK_S`` of fused samples. VQF is snapshotted before its first sample; every sample
fed is recorded with the estimate it gave (the live pose). A block ends at the first sample, once it is
long enough, that follows two unclipped samples (so no short-peak episode is open and the end does not
depend on how the samples were batched). If it holds clipped samples that stage 1 left as measured, the
fill is fitted (``saturation.impulse_gains``), VQF is restored to the snapshot and re-fed the block with
it. The balance the block leaves is carried to the next one. Irregular time, gyro saturation, a re-seed,
an estimator reset or a non-finite accelerometer sample abandons a block (counted) and clears the carry: the
velocity balance needs every sample of the block.

Counters (``Tracker.counters``): ``accel_impulse_blocks`` (blocks re-fed with a fill),
``accel_impulse_filled`` (samples changed), ``accel_impulse_abandoned``; ``refeed_delay_max_ms`` (the
longest look-back of any re-feed, this one or a short-peak episode's: how late a correction arrives) and
``refeed_correction_max_mdeg`` (the largest change of the estimate a re-feed made, millidegrees).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from riftd.core import quat
from riftd.tracking import saturation
from riftd.tracking.params import GRAVITY_MS2, BoolArray, Counters, FloatArray
from riftd.tracking.vqf_filter import VqfFilter, VqfState

#: How far one unclipped block moves the gravity measurement (an exponential mean over about 5 blocks).
_GRAVITY_GAIN = 0.2


#: A recorded chunk: [k, 3] / [k, 4] rows from the batch path, or one row ([3] / [4]) from the per-sample
#: path (``np.vstack`` joins both).
Rows = FloatArray | Sequence[float]
ClipRows = BoolArray | tuple[bool, bool, bool]


@dataclass
class _Block:
    """A block in progress: VQF's state before it and what it was fed since (chunks of ``Rows``)."""

    state: VqfState
    gyro: list[Rows] = field(default_factory=list)
    meas: list[Rows] = field(default_factory=list)  # accelerometer as first fed
    fed: list[Rows] = field(default_factory=list)  # as finally fed (short peaks rebuilt)
    seen: list[Rows] = field(default_factory=list)  # as measured, gated rows too; NaN: unknown
    mag: list[Rows] = field(default_factory=list)
    clip: list[ClipRows] = field(default_factory=list)
    q_enu: list[Rows] = field(default_factory=list)  # the live estimate after each sample
    rows: int = 0
    clipped: bool = False


@dataclass(frozen=True)
class Refill:
    """A block re-fed: VQF's estimate after its last sample, (orientation [4] sensor -> ENU,
    bias-corrected rate [3]); None where VQF went non-finite (the caller restores its last good state)."""

    estimate: tuple[FloatArray, FloatArray] | None


def note_refeed(counters: Counters, rows: int, ts: float, before: FloatArray, after: FloatArray) -> None:
    """Record a re-feed's look-back (``rows`` samples of ``ts``) and the change of the estimate it made
    (``before`` / ``after`` [4]) in the ``refeed_*_max`` counters."""
    delay_ms = round(rows * ts * 1e3)
    change = quat.angle_between(before, after)
    mdeg = round(math.degrees(float(change)) * 1e3) if np.isfinite(change) else 0
    counters["refeed_delay_max_ms"] = max(counters["refeed_delay_max_ms"], delay_ms)
    counters["refeed_correction_max_mdeg"] = max(counters["refeed_correction_max_mdeg"], mdeg)


class ImpulseBlocks:
    """The open block (at most one), the carried velocity balance and the last sample's clip flag."""

    def __init__(self, ts: float, rate_hz: float, range_ms2: float, enabled: bool, counters: Counters):
        self._ts = ts
        self._cap = saturation.MAX_EXCESS_FACTOR * saturation.ACCEL_CLIP_FRACTION * range_ms2
        self._at_level = saturation.AT_LEVEL_FRACTION * range_ms2
        self._gravity = GRAVITY_MS2  # the measured vertical mean of unclipped blocks, from the first one
        self.enabled = enabled
        self._counters = counters
        self._len = max(2, round(saturation.IMPULSE_BLOCK_S * rate_hz))
        self._decay = math.exp(-saturation.IMPULSE_BLOCK_S / saturation.IMPULSE_CARRY_TAU_S)
        self._carry = np.zeros(3)
        self._block: _Block | None = None
        self._last_clip = False  # was the last recorded sample clipped (any axis)?

    def start(self, filt: VqfFilter) -> None:
        """Snapshot VQF before the next sample fused, unless a block is open."""
        if self.enabled and self._block is None:
            self._block = _Block(filt.snapshot())

    def abandon(self) -> None:
        if self._block is not None:
            if self._block.clipped:
                self._counters["accel_impulse_abandoned"] += 1
            self._block = None
        self._carry = np.zeros(3)
        self._last_clip = False

    def run_end(self, i: int, any_clip: BoolArray) -> int | None:
        """Where a run of the batch that starts at ``i`` must end (exclusive index into ``any_clip`` [N]) so
        that the open block ends where a sample at a time would end it; None when it does not end here."""
        blk = self._block
        if not self.enabled or blk is None:
            return None
        e = i + max(0, self._len - blk.rows - 1)  # the first index where the block is long enough
        if e >= len(any_clip):
            return None
        prev = any_clip[e - 1] if e > i else self._last_clip
        quiet = ~any_clip[e:] & ~np.concatenate(([prev], any_clip[e:-1]))
        k = int(np.argmax(quiet))
        return e + k + 1 if quiet[k] else None

    def record(
        self,
        g: FloatArray,
        a: FloatArray,
        m: FloatArray,
        clip: BoolArray,
        seen: FloatArray,
        q_enu: FloatArray,
        rebuilt: FloatArray | None,
    ) -> bool:
        """Rows VQF was just fed ([k, 3] each), the accelerometer as measured (``seen`` [k, 3], gated
        rows too, NaN where not finite) and the estimates they gave (``q_enu`` [k, 4] sensor -> ENU);
        ``rebuilt``: a short-peak episode that ended with them was
        re-fed with these values for its last rows. Returns whether the block is due (``resolve``)."""
        blk = self._block
        if blk is None:
            return False
        blk.gyro.append(g)
        blk.meas.append(a)
        blk.mag.append(m)
        blk.clip.append(clip)
        blk.seen.append(seen)
        blk.q_enu.append(q_enu)
        if rebuilt is not None and len(rebuilt):
            fed = np.vstack([*blk.fed, a])
            k = min(len(rebuilt), len(fed))
            fed[-k:] = rebuilt[-k:]
            blk.fed = [fed]
        else:
            blk.fed.append(a)
        blk.rows += len(g)
        any_clip: BoolArray = np.any(clip, axis=1)
        blk.clipped = blk.clipped or bool(any_clip.any())
        prev = any_clip[-2] if len(any_clip) >= 2 else self._last_clip
        self._last_clip = bool(any_clip[-1])
        return blk.rows >= self._len and not any_clip[-1] and not prev

    def record_one(
        self,
        g: FloatArray,
        a: FloatArray,
        m: FloatArray,
        clip: tuple[bool, bool, bool],
        seen: Sequence[float],
        q_enu: FloatArray,
        rebuilt: FloatArray | None,
    ) -> bool:
        """``record`` for one sample ([3] each, ``q_enu`` [4]), without building arrays (the live link's
        per-sample path)."""
        blk = self._block
        if blk is None:
            return False
        if rebuilt is not None:
            seen_a = np.array([seen], dtype=np.float64)
            return self.record(g[None], a[None], m[None], np.array([clip]), seen_a, q_enu[None], rebuilt)
        blk.gyro.append(g)
        blk.meas.append(a)
        blk.fed.append(a)
        blk.mag.append(m)
        blk.clip.append(clip)
        blk.seen.append(seen)
        blk.q_enu.append(q_enu)
        blk.rows += 1
        c = clip[0] or clip[1] or clip[2]
        blk.clipped = blk.clipped or c
        prev, self._last_clip = self._last_clip, c
        return blk.rows >= self._len and not c and not prev

    def resolve(self, filt: VqfFilter) -> Refill | None:
        """Fit the block's fill and re-feed it; None when nothing was changed."""
        blk, self._block = self._block, None
        if blk is None:
            return None
        fed, meas = np.vstack(blk.fed).astype(np.float64), np.vstack(blk.meas).astype(np.float64)
        seen = np.vstack(blk.seen).astype(np.float64)
        if not np.all(np.isfinite(seen)):  # a sample with no measurement: the balance is unknown
            if blk.clipped:
                self._counters["accel_impulse_abandoned"] += 1
            self._carry = np.zeros(3)
            return None
        clip = np.vstack(blk.clip).astype(bool)
        # censored: flagged, left by stage 1, and reading at the level (a value beyond it was measured)
        candidates = clip & (fed == meas) & (np.abs(meas) <= self._at_level)
        shape = saturation.fill_shape(fed, candidates, self._ts)
        q_enu = np.vstack(blk.q_enu).astype(np.float64)
        balance = np.where(fed != meas, fed, seen)  # the short peaks as rebuilt
        if not np.any(shape != 0.0):  # nothing to fill: the block measures gravity (scale error included)
            up = float(np.mean(quat.rotate(q_enu, balance)[:, 2]))
            if np.isfinite(up) and 0.5 * GRAVITY_MS2 < up < 1.5 * GRAVITY_MS2:
                self._gravity += _GRAVITY_GAIN * (up - self._gravity)
        gains, dv = saturation.impulse_gains(
            q_enu,
            balance,
            shape,
            self._carry,
            self._ts,
            self._gravity,
            self._cap,
            saturation.gain_bounds(balance, clip, candidates, self._ts),
        )
        self._carry = (self._carry + dv) * self._decay
        if not np.any(gains > 0.0):
            return None
        filled = fed + shape * gains
        gyro = np.ascontiguousarray(np.vstack(blk.gyro), dtype=np.float64)
        mag = np.ascontiguousarray(np.vstack(blk.mag), dtype=np.float64)
        before = filt.quat()
        filt.restore(blk.state)
        r = filt.step_batch(gyro, filled, mag)
        q_end, bias = r.quat[-1], r.bias[-1]
        if not (np.all(np.isfinite(q_end)) and np.all(np.isfinite(bias))):
            return Refill(None)
        self._counters["accel_impulse_blocks"] += 1
        self._counters["accel_impulse_filled"] += int(np.count_nonzero(np.any(filled != fed, axis=1)))
        note_refeed(self._counters, blk.rows, self._ts, before, q_end)
        return Refill((q_end, gyro[-1] - bias))
