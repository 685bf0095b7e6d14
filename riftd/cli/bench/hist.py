"""A fixed-memory latency histogram for benchmarks that record millions of events (every request a
server handles, every shared-memory read): log-spaced bins 2% wide from 100 ns to 10 s, so recording
never grows the memory being measured and percentiles are exact to within one bin."""

from __future__ import annotations

import math


class Histogram:
    LO, STEP = 1e-7, 1.02

    def __init__(self) -> None:
        self.bins = [0] * (int(math.log(1e8) / math.log(self.STEP)) + 2)
        self.n = 0
        self._log_step = math.log(self.STEP)

    def append(self, seconds: float) -> None:
        k = 0 if seconds <= self.LO else int(math.log(seconds / self.LO) / self._log_step) + 1
        self.bins[min(k, len(self.bins) - 1)] += 1
        self.n += 1

    def merge(self, bins: list[int]) -> None:
        """Add another histogram's bins (e.g. from a load process)."""
        for k, c in enumerate(bins):
            self.bins[k] += c
        self.n += sum(bins)

    def percentile(self, p: float) -> float:
        """Upper edge of the bin holding the p-th percentile (within 2%), NaN when empty."""
        if not self.n:
            return float("nan")
        want, seen = p / 100 * self.n, 0
        for k, c in enumerate(self.bins):
            seen += c
            if seen >= want and c:
                return self.LO * self.STEP**k
        return float("nan")

    def summary_ms(self) -> dict[str, float]:
        return {"p50": self.percentile(50) * 1e3, "p99": self.percentile(99) * 1e3, "n": self.n}
