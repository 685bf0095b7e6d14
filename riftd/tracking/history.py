"""Pose history: the last few seconds of (t, q, ω) for slerp lookups at any recent time.

A linear buffer of twice the capacity with compaction keeps the valid window contiguous and
time-ordered, so a lookup is one ``searchsorted`` (no modular index juggling) and appends are amortised
O(1) per sample.
"""

from __future__ import annotations

import numpy as np

from riftd.core import quat
from riftd.tracking.params import FloatArray


class PoseOutOfWindow(ValueError):
    """A pose was asked for at a time the tracker cannot answer honestly: older than the history it holds,
    or further ahead than prediction reaches. Carries the window (device seconds, the caller's timeline)."""

    def __init__(self, t: float, oldest: float, newest: float, max_ahead_s: float) -> None:
        self.t, self.oldest, self.newest, self.max_ahead_s = t, oldest, newest, max_ahead_s
        self.latest = newest + max_ahead_s
        when = "older than the pose history" if t < oldest else "beyond the prediction horizon"
        super().__init__(
            f"at={t:.6f} is {when}: the history holds t {oldest:.6f} .. {newest:.6f} and prediction reaches "
            f"{max_ahead_s:g} s past the newest (up to {self.latest:.6f})"
        )

    def window(self) -> dict[str, float]:
        """The window as JSON-friendly numbers (the socket API's error data)."""
        return {"oldest_t": self.oldest, "newest_t": self.newest, "latest_at": self.latest}


class PoseHistory:
    """Up to ``capacity`` poses: times [N] (strictly increasing), orientations [N, 4] (w, x, y, z),
    rates [N, 3] rad/s."""

    def __init__(self, capacity: int) -> None:
        self.capacity = max(2, int(capacity))
        size = 2 * self.capacity
        self._t = np.zeros(size)
        self._q = np.zeros((size, 4))
        self._w = np.zeros((size, 3))
        self._lo = 0
        self._hi = 0

    def __len__(self) -> int:
        return self._hi - self._lo

    def clear(self) -> None:
        self._lo = self._hi = 0

    def extend(self, t: FloatArray, q: FloatArray, w: FloatArray) -> None:
        """Append samples in time order ([N], [N, 4], [N, 3]; the tracker guarantees strictly increasing t)."""
        n = len(t)
        if n == 0:
            return
        if n >= self.capacity:
            t, q, w = t[-self.capacity :], q[-self.capacity :], w[-self.capacity :]
            n = self.capacity
            self._lo = self._hi = 0
        elif self._hi + n > len(self._t):
            keep = min(len(self), self.capacity - n)
            src = slice(self._hi - keep, self._hi)
            self._t[:keep], self._q[:keep], self._w[:keep] = self._t[src], self._q[src], self._w[src]
            self._lo, self._hi = 0, keep
        end = self._hi + n
        self._t[self._hi : end], self._q[self._hi : end], self._w[self._hi : end] = t, q, w
        self._hi = end
        if len(self) > self.capacity:
            self._lo = self._hi - self.capacity

    def append(self, t: float, q: FloatArray, w: FloatArray) -> None:
        """One sample (q [4], w [3]; the scalar path's cheap twin of ``extend``)."""
        if self._hi == len(self._t):
            keep = self.capacity - 1
            src = slice(self._hi - keep, self._hi)
            self._t[:keep], self._q[:keep], self._w[:keep] = self._t[src], self._q[src], self._w[src]
            self._lo, self._hi = 0, keep
        h = self._hi
        self._t[h] = t
        self._q[h] = q
        self._w[h] = w
        self._hi = h + 1
        if self._hi - self._lo > self.capacity:
            self._lo = self._hi - self.capacity

    @property
    def t(self) -> FloatArray:
        return self._t[self._lo : self._hi]

    @property
    def q(self) -> FloatArray:
        return self._q[self._lo : self._hi]

    @property
    def w(self) -> FloatArray:
        return self._w[self._lo : self._hi]

    def at(self, t: float) -> tuple[FloatArray, FloatArray]:
        """(q [4], ω [3]) at time t by slerp / linear interpolation; clamped to the oldest/newest entry."""
        ts = self.t
        if len(ts) == 0:
            raise LookupError("pose history is empty")
        if t <= ts[0]:
            return self.q[0].copy(), self.w[0].copy()
        if t >= ts[-1]:
            return self.q[-1].copy(), self.w[-1].copy()
        k = int(np.searchsorted(ts, t, side="right")) - 1
        span = ts[k + 1] - ts[k]
        u = (t - ts[k]) / span if span > 0 else 0.0
        a, b = self.q[k], self.q[k + 1]
        rel = quat.mul1(quat.conj(a), b if float(a @ b) >= 0 else -b)
        rv = quat.log_map(rel) * u  # shorter arc, fraction u
        q = quat.mul1(a, quat.exp1(*rv.tolist()))
        q /= np.sqrt(q @ q)
        w = (1.0 - u) * self.w[k] + u * self.w[k + 1]
        return q, w
