"""Accelerometer clipping episodes: VQF fed provisionally through a clipped peak, then rolled back and
re-fed with the peak rebuilt (``riftd.tracking.saturation``).

An episode opens at a clipped sample after an unclipped one: VQF is snapshotted just before it. Every
sample fused from then on is recorded. It resolves at the second unclipped sample in a row (two unclipped
samples give the exit slope): the clipped runs are rebuilt, VQF is rolled back to the snapshot and re-fed,
so the gravity low-pass sees (nearly) the true impulse and the state stays that of a filter that never
saw the clip. An irregular sample (skipped, bridged), a saturation edge, a re-seed, a gated sample or an
episode longer than a plateau's worth of samples abandons it: the samples stay as measured (counted).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from riftd.tracking import saturation
from riftd.tracking.impulse import note_refeed
from riftd.tracking.params import BoolArray, Counters, FloatArray
from riftd.tracking.vqf_filter import VqfFilter, VqfState

#: One fed sample remembered for an episode's entry slope: (accelerometer [3] as fed, clipped axes [3]).
TailRow = tuple[FloatArray, BoolArray | tuple[bool, bool, bool]]


@dataclass
class _Episode:
    """An episode in progress: VQF's state before it and what it was fed since ([k, 3] blocks)."""

    state: VqfState
    pre_acc: FloatArray  # [<=2, 3] the samples before it (entry slopes)
    pre_clip: BoolArray  # [<=2, 3]
    gyro: list[FloatArray] = field(default_factory=list)
    acc: list[FloatArray] = field(default_factory=list)
    mag: list[FloatArray] = field(default_factory=list)
    clip: list[BoolArray] = field(default_factory=list)
    rows: int = 0


@dataclass(frozen=True)
class Refed:
    """An episode re-fed with its rebuilt peaks: VQF's estimate after its last sample, as (orientation
    [4] sensor -> ENU, bias-corrected rate [3]); None where VQF went non-finite (the caller restores its
    last good state). ``accel`` [k, 3]: what the episode's k samples were re-fed with."""

    estimate: tuple[FloatArray, FloatArray] | None
    accel: FloatArray


class ClipEpisodes:
    """The open episode (at most one), the last two fed samples and the last two clip flags."""

    def __init__(self, ts: float, rate_hz: float, range_ms2: float, enabled: bool, counters: Counters):
        self._ts = ts
        self._range_ms2 = range_ms2
        self.enabled = enabled
        self._counters = counters
        self._tail: list[TailRow] = []
        self._episode: _Episode | None = None
        self._flag_tail = (False, False)  # were the last two samples clipped (any axis)?
        self._max_rows = 2 * round(saturation.DECLIP_MAX_S * rate_hz) + 2

    @property
    def active(self) -> bool:
        return self._episode is not None

    def edges(self, any_clip: BoolArray) -> tuple[BoolArray, BoolArray] | None:
        """Where episodes open and resolve in a batch ([N] each), None when none can; every sample counts,
        fused or not."""
        edges = None
        if self.enabled and (any_clip.any() or self._flag_tail[-1] or self._flag_tail[-2]):
            flags = np.concatenate((np.array(self._flag_tail), any_clip))
            edges = any_clip & ~flags[1:-1], ~any_clip & ~flags[1:-1] & flags[:-2]
        if len(any_clip) >= 2:
            self._flag_tail = (bool(any_clip[-2]), bool(any_clip[-1]))
        else:
            self._flag_tail = (self._flag_tail[-1], bool(any_clip[-1]))
        return edges

    def edge(self, any_clip: bool) -> tuple[bool, bool]:
        """``edges`` for one sample: (an episode opens here, one resolves here)."""
        prev2, prev1 = self._flag_tail
        self._flag_tail = (prev1, any_clip)
        onset = self.enabled and any_clip and not prev1
        resolve = self.enabled and not any_clip and not prev1 and prev2
        return onset, resolve

    def open(self, filt: VqfFilter, adjacent: bool) -> None:
        """Snapshot VQF before the first clipped sample; ``adjacent``: the tail samples lead up to it."""
        if self._episode is None:
            pre = self._tail if adjacent else []
            self._episode = _Episode(
                filt.snapshot(),
                np.array([r[0] for r in pre], dtype=np.float64).reshape(-1, 3),
                np.array([r[1] for r in pre], dtype=bool).reshape(-1, 3),
            )

    def abandon(self) -> None:
        if self._episode is not None:
            self._episode = None
            self._counters["accel_rebuild_abandoned"] += 1

    def push_tail(self, a: FloatArray, clip: tuple[bool, bool, bool]) -> None:
        """One fed sample while no episode is open (the scalar path's cheap ``record``)."""
        tail = self._tail
        tail.append((a, clip))
        if len(tail) > 2:
            del tail[0]

    def record(
        self, filt: VqfFilter, g: FloatArray, a: FloatArray, m: FloatArray, clip: BoolArray, resolve: bool
    ) -> Refed | None:
        """Rows VQF was just fed ([k, 3] each) into the open episode; resolve it at its end (``resolve``).
        Returns the re-fed estimate when VQF was rolled back and re-fed."""
        ep = self._episode
        refed = None
        if ep is not None:
            ep.gyro.append(g)
            ep.acc.append(a)
            ep.mag.append(m)
            ep.clip.append(clip)
            ep.rows += len(g)
            if ep.rows > self._max_rows:  # a plateau, not a peak: left as measured
                self.abandon()
            elif resolve:
                self._episode = None
                a, refed = self._resolve(filt, ep)
                clip = np.concatenate(ep.clip)
        self._tail = [*self._tail, *zip(a[-2:], clip[-2:], strict=True)][-2:]
        return refed

    def _resolve(self, filt: VqfFilter, ep: _Episode) -> tuple[FloatArray, Refed | None]:
        """Rebuild the clipped peaks, roll VQF back and re-feed the episode: (the accel fed, the result)."""
        acc, clip = np.concatenate(ep.acc), np.concatenate(ep.clip)
        if not np.all(np.any(acc != 0.0, axis=1)):  # a gated sample inside: nothing sound to rebuild
            self._counters["accel_rebuild_abandoned"] += 1
            return acc, None
        k = len(ep.pre_acc)
        rebuilt = saturation.reconstruct(
            np.concatenate((ep.pre_acc, acc)), np.concatenate((ep.pre_clip, clip)), self._ts, self._range_ms2
        )[k:]
        changed = int(np.count_nonzero(np.any(rebuilt != acc, axis=1)))
        if changed == 0:
            self._counters["accel_rebuild_abandoned"] += 1
            return acc, None
        gyro = np.concatenate(ep.gyro)
        before = filt.quat()
        filt.restore(ep.state)
        r = filt.step_batch(gyro, rebuilt, np.ascontiguousarray(np.concatenate(ep.mag)))
        q_enu, bias = r.quat[-1], r.bias[-1]
        if not (np.all(np.isfinite(q_enu)) and np.all(np.isfinite(bias))):
            return acc, Refed(None, rebuilt)
        self._counters["accel_rebuilt"] += changed
        note_refeed(self._counters, ep.rows, self._ts, before, q_enu)
        return rebuilt, Refed((q_enu, gyro[-1] - bias), rebuilt)
