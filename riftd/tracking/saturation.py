"""Accelerometer saturation: rebuild the peaks the ADC clipped, so the gravity estimate is not biased.

Why: VQF takes inclination from the accelerometer low-passed (tau 3 s) in an almost-inertial frame, which
works because translational acceleration integrates to the velocity change, about zero over seconds. A
clipped peak breaks that: the part beyond the range is missing, so the low-pass sees a net push opposite to
it, and fast, jerky motion (a sharp start, a slower stop) tilts the estimate by degrees. Skipping the
clipped samples is worse: it removes the whole peak, not just its top. Excluding whole motion episodes
works for short bursts but starves the filter during continuous shaking (gyro-only drift).

Two stages, each applied by rolling VQF back to a snapshot and re-feeding it (the live pose never waits):

1. Short peaks (``reconstruct``): each clipped run of one axis up to ``DECLIP_MAX_S`` is rebuilt as the
   parabola whose slopes at the level crossings match the measured entry and exit slopes (their mean),
   which for a smooth, short peak (half-sine jab, shake reversal) recovers about 90 % of the clipped
   impulse. The tracker re-feeds it two unclipped samples after the run (``riftd.tracking.accel_clip``).
2. Everything stage 1 leaves as measured (runs longer than ``DECLIP_MAX_S``: the broad, asymmetric peaks
   of real hand-held translation, often on two axes; runs with no usable slope), ``fill_shape`` and
   ``impulse_gains``: the clipped samples are censored measurements (the true value is at least the
   level), and the impulse lost beyond the level is estimated from a physical constraint, that the
   world-frame velocity of a hand or head returns (sum of R a - g over a block of ``IMPULSE_BLOCK_S``,
   rotated with the gyro-driven estimate, is about zero). The fill goes on the clipped axes only; the
   tracker re-feeds each block once it is complete (``riftd.tracking.impulse``). On real fast
   translation (BROAD trial 15 clipped at 2 g) a parabola from the slopes misses most of the impulse: the
   slopes of a broad peak say little about its height (docs/tracking.md has the figures).
"""

from __future__ import annotations

import numpy as np

from riftd.core import quat
from riftd.tracking.params import BoolArray, FloatArray

#: An axis at or beyond this fraction of the Range report's full scale counts as clipped (the ADC saturates
#: at full scale; quantisation and calibration put a clipped value just below or at it).
ACCEL_CLIP_FRACTION = 0.98
#: A clipped run longer than this is a plateau, not a peak: left as measured (see module docstring).
DECLIP_MAX_S = 0.1
#: A clipped sample reads at most this fraction of full scale (quantisation, calibration); one beyond it
#: is a measurement, not a censored one (only a range set below what the sensor reports produces it).
AT_LEVEL_FRACTION = 1.02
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


_E = np.eye(3)
#: The look-back of the impulse fill: a block of this many seconds is re-fed once its velocity balance
#: is known. About one stroke of hand-held translation; the carry below links the blocks, so a shorter
#: block mostly shortens how long the live pose runs on an unfilled clip (chosen on BROAD trial 15 and
#: the synthetic strokes of tests/tracking/test_impulse.py: 0.5, 1, 1.5, 2 and 3 s measured).
IMPULSE_BLOCK_S = 1.0
#: The velocity balance is carried from block to block with this time constant: the world-frame velocity
#: of hand-held or head motion stays bounded, so what one block's balance leaves open is owed by the next
#: ones, while an error of the gravity estimate (it adds g x tilt to the balance) is forgotten. VQF's own
#: accelerometer low-pass time constant (tauAcc, 3 s): the carry remembers what the low-pass still holds
#: (3, 5, 8, 15 and 30 s measured on BROAD 15, 30 and the synthetic strokes; 3 s best on all three).
IMPULSE_CARRY_TAU_S = 3.0
#: How much steeper than the steepest measured slope the fill may leave the level: a parabola fitted to a
#: rounded peak (a half-sine) leaves it about 10 % steeper than the peak does; 2 leaves room for that and
#: still bounds a one-sample run's fill to a fraction of a g.
SLOPE_MARGIN = 2.0


def fill_shape(accel: FloatArray, candidates: BoolArray, ts: float) -> FloatArray:
    """[N, 3] the excess shape of each candidate run (``candidates`` [N, 3] bool) of ``accel`` [N, 3]:
    tau (T - tau), zero at the run's two crossings of the level, signed by the run's sign (m/s^2 per
    unit gain ``k`` of ``impulse_gains``, times s^2); zero elsewhere.

    A censored measurement says only that the true value is beyond the level: the shape spreads the
    lost impulse over the run the way a smooth peak does, and the gain sets its size from the velocity
    balance, not from the entry and exit slopes (which real, asymmetric peaks do not share)."""
    w = np.zeros_like(accel, dtype=np.float64)
    for ax in range(w.shape[1] if w.ndim == 2 else 0):
        c = candidates[:, ax]
        if not c.any():
            continue
        edges = np.diff(np.concatenate(([0], c.astype(np.int8), [0])))
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
            tau = (np.arange(b - a) + 0.5) * ts
            w[a:b, ax] = np.sign(accel[a, ax]) * tau * ((b - a) * ts - tau)  # crossings half a sample out
    return w


def gain_bounds(accel: FloatArray, clipped: BoolArray, candidates: BoolArray, ts: float) -> FloatArray:
    """[3] the largest gain per axis that ``impulse_gains`` may give: the fill of the longest candidate
    run of an axis leaves the level no steeper than the steepest slope measured on that axis in the block
    (unclipped sample pairs), times ``SLOPE_MARGIN``. A sensor's bandwidth bounds its slope; without this
    a run of one or two samples, the only candidate in a block, would take the whole block's velocity
    balance."""
    both = ~clipped[1:] & ~clipped[:-1]
    with np.errstate(invalid="ignore"):
        slopes = np.where(both, np.abs(np.diff(accel, axis=0)), 0.0) / ts
    s_max = np.nan_to_num(slopes.max(axis=0, initial=0.0))
    longest = np.zeros(3)
    for ax in range(3):
        c = candidates[:, ax]
        if c.any():
            edges = np.diff(np.concatenate(([0], c.astype(np.int8), [0])))
            longest[ax] = float(np.max(np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)) + 1) * ts
    with np.errstate(over="ignore"):
        return np.where(longest > 0.0, SLOPE_MARGIN * s_max / np.maximum(longest, ts), 0.0)


def impulse_gains(
    q_enu: FloatArray,
    accel: FloatArray,
    shape: FloatArray,
    carry: FloatArray,
    ts: float,
    gravity: float,
    cap: float,
    bounds: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """The censored-impulse fill of one block: (gain per axis [3], >= 0; the block's velocity balance
    [3] m/s with the fill).

    ``q_enu`` [N, 4] sensor -> ENU (the provisional estimate), ``accel`` [N, 3] as fed, ``shape`` [N, 3]
    from ``fill_shape``, ``carry`` [3] the balance owed from earlier blocks, ``gravity`` the measured
    gravity (m/s^2; an accelerometer's scale error would otherwise read as a steady climb), ``cap`` the
    largest excess over the level (m/s^2), ``bounds`` [3] the largest gains (``gain_bounds``). The gains are the
    non-negative least-squares fit of ``sum(R a + k R shape - g) ts = -carry`` (the world-frame velocity
    returns), one per clipped axis: the fill lies on the clipped axes, beyond the level, and nowhere
    else, so the unclipped axes keep all their say about the tilt."""
    up = np.array([0.0, 0.0, gravity])
    n = len(accel)
    if n == 0:
        return np.zeros(3), np.zeros(3)
    cols = [ax for ax in range(3) if np.any(shape[:, ax] != 0.0)]
    # one rotate call for the block: the rows as fed and each clipped axis's shape column
    vecs = np.concatenate([accel, *(shape[:, ax : ax + 1] * _E[ax] for ax in cols)])
    world = quat.rotate(np.tile(q_enu, (1 + len(cols), 1)), vecs).reshape(1 + len(cols), n, 3).sum(axis=1)
    dv = world[0] * ts - up * (n * ts)
    fill = world[1:] * ts  # [k, 3] the velocity change per unit gain of each clipped axis
    gains = np.zeros(3)
    active = list(range(len(cols)))
    while active:
        sol, *_ = np.linalg.lstsq(fill[active].T, -(dv + carry), rcond=None)
        if np.all(sol >= 0.0) or len(active) == 1:
            for c, s in zip(active, sol, strict=True):
                peak = float(np.max(np.abs(shape[:, cols[c]])))
                top = min(cap / peak, float(bounds[cols[c]]))
                gains[cols[c]] = min(max(float(s), 0.0), top) if np.isfinite(s) else 0.0
            break
        active = [c for c, s in zip(active, sol, strict=True) if s > 0.0]  # active set: drop negative gains
    return gains, (dv + fill.T @ gains[cols]) if cols else dv
