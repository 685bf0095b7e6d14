"""Device time as VQF needs it: a fixed step ``Ts = 1/rate_hz``, so the sample times decide how many steps
each sample is.

  * dt = t - t_last (last accepted sample). round(dt/Ts) == 1: one VQF step (jitter within ±Ts/2).
  * dt <= 0 (duplicate, out of order) or round(dt/Ts) == 0 (early): the sample is skipped and counted.
  * 2..N steps and dt <= ``max_bridge_s`` (dropped samples, USB hiccup): the missing steps are bridged
    with gyro-only steps at rates interpolated between the samples either side (``bridge_rates``), then
    the sample is fused.
  * dt > ``max_bridge_s`` (a stall of seconds): a gap. Nothing is integrated across it (no huge step with a
    stale rate); the orientation is held and the inclination is re-seeded from the accelerometer.
  * a backward jump larger than ``max_bridge_s``: a 32-bit µs wrap (unwrapped by +2^32 µs) if that makes
    it a short forward step, otherwise a timeline reset handled like a gap. Drivers already unwrap; this
    is the guard.

Internally times stay monotonic (the caller's time plus ``offset``); callers always see their own.
"""

from __future__ import annotations

import enum
import math
from typing import NamedTuple

import numpy as np

from riftd.tracking.params import WRAP_S, Counters, FloatArray


class Admit(enum.Enum):
    SKIP = "skip"  # not fused
    STEP = "step"  # one VQF step
    BRIDGE = "bridge"  # ``steps - 1`` bridging steps, then the sample


class Admission(NamedTuple):
    kind: Admit
    steps: int  # VQF steps the sample stands for (0 when skipped)
    reseed: bool  # a long gap or a timeline reset: re-seed the inclination before fusing


_SKIP = Admission(Admit.SKIP, 0, False)
_STEP = Admission(Admit.STEP, 1, False)
_STEP_RESEED = Admission(Admit.STEP, 1, True)


class Timeline:
    """The device-time decisions for each sample, and the offset that keeps the internal time monotonic.

    ``t_last`` (internal timeline) is set by the caller once a sample is fused."""

    def __init__(self, ts: float, max_bridge_s: float, counters: Counters):
        self.ts = ts
        self.max_bridge_s = max_bridge_s
        self._counters = counters
        self.t_last: float | None = None
        self.offset = 0.0  # internal time = the caller's + offset

    def admit(self, t_raw: float) -> Admission:
        """What a sample at the caller's time ``t_raw`` does; may move the offset (wrap, reset)."""
        c = self._counters
        if not math.isfinite(t_raw):
            c["time_rejected"] += 1
            return _SKIP
        te = t_raw + self.offset
        if self.t_last is None:
            return _STEP
        dt = te - self.t_last
        if dt < -self.max_bridge_s:
            wrapped = dt + WRAP_S
            if 0.5 * self.ts <= wrapped <= self.max_bridge_s:
                self.offset += WRAP_S
                c["time_wraps"] += 1
                dt = wrapped
            else:
                self.offset += self.t_last + self.ts - te
                c["time_resets"] += 1
                return _STEP_RESEED
        if dt <= 0:
            c["duplicates" if dt == 0 else "out_of_order"] += 1
            return _SKIP
        steps = round(dt / self.ts)
        if steps == 0:
            c["early"] += 1
            return _SKIP
        if steps == 1:
            return _STEP
        if dt <= self.max_bridge_s:
            c["gaps"] += 1
            c["bridged_samples"] += steps - 1
            return Admission(Admit.BRIDGE, steps, False)
        c["long_gaps"] += 1
        return _STEP_RESEED

    def caller_time(self, t_internal: float) -> float:
        return t_internal - self.offset


def bridge_rates(last: FloatArray, following: FloatArray, steps: int) -> FloatArray:
    """Rates [steps - 1, 3] for the missing samples between ``last`` and ``following`` ([3] each),
    interpolated linearly (exact for a constant rate)."""
    u = (np.arange(1, steps) / steps)[:, None]
    return np.ascontiguousarray((1.0 - u) * last + u * following)
