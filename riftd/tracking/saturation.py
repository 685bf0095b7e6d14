"""Accelerometer saturation: rebuild the peaks the ADC clipped, so the gravity estimate is not biased.

Why: VQF takes inclination from the accelerometer low-passed (tau 3 s) in an almost-inertial frame, which
works because translational acceleration integrates to the velocity change, about zero over seconds. A
clipped peak breaks that: the part beyond the range is missing, so the low-pass sees a net push opposite to
it, and fast, jerky motion (a sharp start, a slower stop) tilts the estimate by degrees. Skipping the
clipped samples is worse: it removes the whole peak, not just its top. Excluding whole motion episodes
works for short bursts but starves the filter during continuous shaking (gyro-only drift).

So each clipped run of one axis is rebuilt: between the level crossings the signal is modelled as the
parabola whose slopes at the crossings match the measured entry and exit slopes (mean of the two), which for
a smooth peak (half-sine impact, shake reversal) recovers about 90 % of the clipped impulse. Runs longer than
``max_s`` are plateaus (sustained centripetal acceleration), not peaks; the parabola overshoots those, so
they are left as measured. The tracker rolls VQF back to the start of the run and re-feeds it once the run
has ended (two unclipped samples give the exit slope), so the reconstruction needs no look-ahead.
"""

from __future__ import annotations

import numpy as np

from riftd.tracking.params import BoolArray, FloatArray

#: An axis at or beyond this fraction of the Range report's full scale counts as clipped (the ADC saturates
#: at full scale; quantisation and calibration put a clipped value just below or at it).
ACCEL_CLIP_FRACTION = 0.98
#: A clipped run longer than this is a plateau, not a peak: left as measured (see module docstring).
DECLIP_MAX_S = 0.1
#: The rebuilt excess over the clip level is at most this multiple of the level (16 g at the 4 g range).
MAX_EXCESS_FACTOR = 3.0


def clipped_axes(accel: FloatArray, range_ms2: float, fraction: float = ACCEL_CLIP_FRACTION) -> BoolArray:
    """[N, 3] bool: which axes of which samples (``accel`` [N, 3] m/s^2) sit at the range limit (non-finite
    counts as not clipped)."""
    with np.errstate(invalid="ignore"):
        return np.abs(np.asarray(accel, np.float64)) >= fraction * range_ms2


def reconstruct(
    accel: FloatArray, clipped: BoolArray, ts: float, range_ms2: float, fraction: float = ACCEL_CLIP_FRACTION
) -> FloatArray:
    """``accel`` [N, 3] with every clipped run of each axis replaced by the parabola through its crossings.

    ``clipped`` [N, 3] marks the clipped axes (``clipped_axes`` with the same ``range_ms2`` and
    ``fraction``), ``ts`` is the sample time. The parabola starts and ends at the detection level
    (``fraction`` x range), where the run starts and ends; a rebuilt value is never below the measured one.
    A run needs an unclipped sample pair of the same sign on at least one side for its slope; runs without
    one, or longer than ``DECLIP_MAX_S``, are returned as measured.
    """
    out = np.array(accel, np.float64, copy=True)
    n = len(out)
    max_len = round(DECLIP_MAX_S / ts)
    level = fraction * range_ms2
    cap = MAX_EXCESS_FACTOR * level
    for ax in range(out.shape[1] if out.ndim == 2 else 0):
        c = clipped[:, ax]
        if not c.any():
            continue
        x = out[:, ax]
        edges = np.diff(np.concatenate(([0], c.astype(np.int8), [0])))
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
            if b - a > max_len:
                continue
            sign = np.sign(x[a])
            slopes = []
            if a >= 2 and not c[a - 2] and np.sign(x[a - 1]) == sign:
                slopes.append((abs(x[a - 1]) - abs(x[a - 2])) / ts)
            if b + 1 < n and not c[b + 1] and np.sign(x[b]) == sign:
                slopes.append((abs(x[b]) - abs(x[b + 1])) / ts)
            slopes = [s for s in slopes if np.isfinite(s) and s > 0]
            if not slopes or sign == 0:
                continue
            s = float(np.mean(slopes))
            tc = (b - a + 1) * ts  # the crossings lie about half a sample outside the run
            tau = (np.arange(b - a) + 0.5) * ts
            rebuilt = level + np.minimum(s * tau * (1.0 - tau / tc), cap)
            x[a:b] = sign * np.maximum(np.abs(x[a:b]), rebuilt)
    return out
