"""Host <-> device clock mapping from the (device time, host arrival) pairs of the IN reports."""

from __future__ import annotations

import itertools
import logging
import math
from typing import overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from riftd.core.contracts import JsonObject

log = logging.getLogger("riftd.latency")


class ClockEstimator:
    """Drift-tracking map between the DK2's microsecond clock and the host clock.

    Every IN report gives a pair (device time of its newest sample, host arrival time). The host time is the
    device time plus an offset, plus the drift of the two crystals (tens of ppm, slowly changing with
    temperature), plus a transport delay that is never negative and has a long one-sided tail (USB polling,
    scheduling, a busy reader thread). A least-squares fit through all pairs would be pulled late by that
    tail. So:

    1. min filter: per ``bin_s`` of device time keep only the pair with the smallest host-minus-device
       offset: the report that waited least, whose delay is close to the transport's fixed minimum;
    2. line fit: the line under all bin minima of the last ``window_s`` seconds that lies as high as
       possible at their mean time (the linear program of Moon, Skelly & Towsley, "Estimation and
       removal of clock skew from network delay measurements", INFOCOM 1999): it is an edge of the
       minima's lower convex hull. A bin whose every report was delayed (the reader stalled) lies above
       the line and cannot pull it, which a least-squares fit would; skew is tracked and old history
       (before a temperature change) is forgotten with the window;
    3. until the minima span ``min_skew_span_s`` the slope is not trusted: offset only.

    The fixed minimum transport delay cannot be observed from one-way timing; it stays in the offset
    (host times map to "when a report would have arrived with no queueing"), typically well under 1 ms.
    """

    def __init__(
        self,
        window_s: float = 20.0,
        bin_s: float = 0.25,
        max_bins: int = 4096,
        min_skew_span_s: float = 2.0,
        max_skew: float = 1e-3,
        jump_s: float = 0.25,
    ) -> None:
        if not (window_s > 0 and bin_s > 0 and window_s >= bin_s):
            raise ValueError("ClockEstimator needs window_s >= bin_s > 0")
        self.window_s = float(window_s)
        self.bin_s = float(bin_s)
        self.max_bins = int(max_bins)
        self.min_skew_span_s = float(min_skew_span_s)
        self.max_skew = float(max_skew)  # crystals differ by ~100 ppm; a fit beyond 1000 ppm is noise
        self.jump_s = float(jump_s)  # a bin minimum this far off the line, twice in a row, is a clock jump
        self._suspects: list[tuple[int, float, float]] = []
        self.jumps = 0
        self._bins: dict[int, tuple[float, float]] = {}  # bin -> (t_device, host - device) at the minimum
        self._fit: tuple[float, float, float] | None = None  # (t_ref, offset at t_ref, skew)
        self._residual_s = math.nan
        self._dirty = False
        self.pairs = 0
        self.rejected_pairs = 0  # non-finite input
        self.outlier_bins = 0

    def update(self, t_device: ArrayLike, t_host: ArrayLike) -> None:
        """Pairs (device time of a report's newest sample, host arrival), s: scalars or [N] each; pairs
        with a non-finite time are counted and dropped."""
        d = np.atleast_1d(np.asarray(t_device, dtype=float))
        h = np.atleast_1d(np.asarray(t_host, dtype=float))
        if d.shape != h.shape:
            raise ValueError(f"t_device {d.shape} and t_host {h.shape} differ in shape")
        ok = np.isfinite(d) & np.isfinite(h)
        self.rejected_pairs += int(np.count_nonzero(~ok))
        d, h = d[ok], h[ok]
        if d.size == 0:
            return
        self.pairs += int(d.size)
        off = h - d
        bins = np.floor(d / self.bin_s).astype(np.int64)
        order = np.lexsort((off, bins))  # by bin, then offset ascending: the first of each bin is its min
        bins_sorted = bins[order]
        first = np.ones(bins_sorted.size, dtype=bool)
        first[1:] = bins_sorted[1:] != bins_sorted[:-1]
        for i in order[first]:
            b, t_b, off_b = int(bins[i]), float(d[i]), float(off[i])
            if self._is_jump(t_b, off_b):
                # Two bins in a row off the line by more than jump_s (or device time gone backwards): the
                # device clock restarted or jumped. Start the fit afresh from those bins.
                self._suspects.append((b, t_b, off_b))
                if len({sb for sb, _, _ in self._suspects}) >= 2:
                    self._bins = {}
                    for sb, st, so in self._suspects:
                        if sb not in self._bins or so < self._bins[sb][1]:
                            self._bins[sb] = (st, so)
                    self._suspects = []
                    self._fit = None
                    self.jumps += 1
                    log.warning("device clock jumped (offset or time base changed): clock fit restarted")
                continue
            self._suspects = []
            old = self._bins.get(b)
            if old is None or off_b < old[1]:
                self._bins[b] = (t_b, off_b)
        if not self._bins:
            return
        newest = max(self._bins)
        oldest_kept = newest - math.ceil(self.window_s / self.bin_s)
        if len(self._bins) > self.max_bins or min(self._bins) < oldest_kept:
            self._bins = {
                b: v for b, v in self._bins.items() if b >= max(oldest_kept, newest - self.max_bins + 1)
            }
        self._dirty = True

    def _is_jump(self, t_dev: float, off: float) -> bool:
        if not self._bins:
            return False
        newest_t = max(t for t, _ in self._bins.values())
        if t_dev < newest_t - self.window_s:
            return True  # device time went backwards by more than the window: a restarted clock
        fit = self._solve()  # the fit as of the last update: fine for a 0.25 s threshold
        if fit is None:
            return False
        t_ref, a, s = fit
        return abs(off - (a + s * (t_dev - t_ref))) > self.jump_s

    @property
    def ready(self) -> bool:
        return bool(self._bins)

    def span(self) -> tuple[float, float] | None:
        """Device times (oldest, newest) of the minima the fit stands on; None before the first pair."""
        if not self._bins:
            return None
        times = [t for t, _ in self._bins.values()]
        return min(times), max(times)

    def _solve(self) -> tuple[float, float, float] | None:
        if not self._dirty:
            return self._fit
        self._dirty = False
        if not self._bins:
            self._fit = None
            return None
        pts = np.array(sorted(self._bins.values()))
        t, off = pts[:, 0], pts[:, 1]
        t_ref = float(t[-1])  # centre on the newest point: the mapping is used near "now"
        x = t - t_ref
        if float(np.ptp(x)) < self.min_skew_span_s:
            # Too short a baseline for a slope (two minima 0.25 s apart with 0.1 ms of delay noise
            # between them would say 400 ppm): offset only, the lowest minimum.
            a, s = float(np.min(off)), 0.0
        else:
            a, s = _lower_hull_line(x, off)
            if abs(s) > self.max_skew:
                a, s = float(np.min(off)), 0.0
        resid = off - (a + s * x)
        self.outlier_bins = int(np.count_nonzero(resid > 200e-6))  # bins whose every report was delayed
        self._residual_s = float(np.median(resid)) if resid.size else math.nan
        self._fit = (t_ref, a, s)
        return self._fit

    @overload
    def to_host(self, t_device: float) -> float: ...
    @overload
    def to_host(self, t_device: NDArray[np.float64]) -> NDArray[np.float64] | float: ...

    def to_host(self, t_device: NDArray[np.float64] | float) -> NDArray[np.float64] | float:
        """Host time(s) of device time(s) (NaN until the first pair arrived); an array in (any shape), an
        array out, except a 0-d array, which gives a float."""
        fit = self._solve()
        d = np.asarray(t_device, dtype=float)
        if fit is None:
            return np.full_like(d, np.nan) if d.ndim else math.nan
        t_ref, a, s = fit
        out: NDArray[np.float64] = d + a + s * (d - t_ref)
        return out if d.ndim else float(out)

    @overload
    def to_device(self, t_host: float) -> float: ...
    @overload
    def to_device(self, t_host: NDArray[np.float64]) -> NDArray[np.float64] | float: ...

    def to_device(self, t_host: NDArray[np.float64] | float) -> NDArray[np.float64] | float:
        """Device time(s) of host time(s) (NaN until the first pair arrived), shaped as ``to_host``."""
        fit = self._solve()
        h = np.asarray(t_host, dtype=float)
        if fit is None:
            return np.full_like(h, np.nan) if h.ndim else math.nan
        t_ref, a, s = fit
        # h = d + a + s (d - t_ref)  =>  d = (h - a + s t_ref) / (1 + s); |s| is ~1e-4, never near -1.
        out: NDArray[np.float64] = (h - a + s * t_ref) / (1.0 + s)
        return out if h.ndim else float(out)

    def as_dict(self) -> JsonObject:
        """The fit as the socket API's ``latency.clock`` object."""
        fit = self._solve()
        if fit is None:
            return {"ready": False, "pairs": self.pairs}
        t_ref, a, s = fit
        return {
            "ready": True,
            "offset_s": a,
            "at_device_s": t_ref,
            "skew_ppm": s * 1e6,
            "residual_us": self._residual_s * 1e6,
            "bins": len(self._bins),
            "outlier_bins": self.outlier_bins,
            "jumps": self.jumps,
            "pairs": self.pairs,
        }


def _lower_hull_line(x: NDArray[np.float64], y: NDArray[np.float64]) -> tuple[float, float]:
    """(intercept at x=0, slope) of the lower-convex-hull edge of points ([N] each, x sorted) spanning
    mean(x)."""
    hull: list[int] = []
    for i in range(x.size):  # Andrew's monotone chain, lower half
        while len(hull) >= 2:
            j, k = hull[-2], hull[-1]
            cross = (x[k] - x[j]) * (y[i] - y[j]) - (y[k] - y[j]) * (x[i] - x[j])
            if cross <= 0:
                hull.pop()
            else:
                break
        hull.append(i)
    xm = float(np.mean(x))
    for j, k in itertools.pairwise(hull):
        if x[k] >= xm and x[k] > x[j]:
            s = float((y[k] - y[j]) / (x[k] - x[j]))
            return float(y[j] - s * x[j]), s
    return float(np.min(y)), 0.0
