"""Sample accounting: what the source delivered against what the tracker consumed.

Two views of the unwrapped sample counter are kept, one at the source's output and one at the
tracker's input. Gaps the source already had (link drops, which the stream counts too) are the
baseline; anything beyond them was lost inside the pipeline, which must never happen (and which
``riftd bench ingest`` checks).
"""

from __future__ import annotations

import threading

import numpy as np

from riftd.core.sensor import SampleBatch

#: Arrays up to this long are checked in plain Python (numpy's per-call cost dominates below it).
_SCALAR_MAX = 16


class CounterGaps:
    """Discontinuities of the unwrapped sample counter over a sequence of arrays."""

    def __init__(self) -> None:
        self.last: int | None = None
        self.gaps = 0  # places where the counter did not step by exactly 1
        self.missing = 0  # samples the counter skipped over at those places

    def check(self, counts: np.ndarray) -> None:
        if not len(counts):
            return
        if len(counts) <= _SCALAR_MAX:  # a real-time read: a report or two, cheaper in plain ints
            prev = self.last
            for c in counts.tolist():
                if prev is not None and c - prev != 1:
                    self.gaps += 1
                    self.missing += max(0, c - prev - 1)
                prev = c
            self.last = prev
            return
        c = counts.astype(np.int64)
        if self.last is not None:
            c = np.concatenate(([self.last], c))
        steps = np.diff(c)
        bad = steps != 1
        if bad.any():
            self.gaps += int(bad.sum())
            self.missing += int(np.clip(steps[bad] - 1, 0, None).sum())
        self.last = int(counts[-1])


class SampleAccounting:
    """Counters written by the reader thread, read from any thread.

    ``read``/``fed``/``in_flight`` change together under one short lock so that a reader of
    ``continuity`` never sees a sample counted in neither or both.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.read = 0  # samples the source delivered
        self.fed = 0  # samples the tracker consumed
        self.in_flight = 0  # read from the source, not yet through the tracker
        self.source_gaps = CounterGaps()  # counter continuity as the source delivered it
        self.fed_gaps = CounterGaps()  # ... and as the tracker received it
        self.t_host_last: float | None = None  # arrival (source clock) of the newest sample fed
        self.t_device_last: float | None = None  # device time of the newest sample fed
        self.count_last: int | None = None  # sample counter of the newest sample fed

    def delivered(self, batch: SampleBatch) -> None:
        """A batch came out of the source."""
        with self._lock:
            self.read += len(batch)
            self.in_flight += len(batch)
        self.source_gaps.check(batch.samples["sample_count"])

    def consumed(self, sub: SampleBatch) -> None:
        """The tracker has consumed ``sub`` (part or all of a delivered batch)."""
        with self._lock:
            self.fed += len(sub)
            self.in_flight -= len(sub)
        self.fed_gaps.check(sub.samples["sample_count"])
        if len(sub):
            last = sub.samples[-1]
            self.t_host_last = float(last["t_host_s"])
            self.t_device_last = float(last["t_device_s"])
            self.count_last = int(last["sample_count"])

    def continuity(self, reader_done: bool) -> dict[str, int]:
        """``lost_in_pipeline`` counts samples that the source delivered but the tracker never saw in
        sequence: extra counter gaps at the tracker's input over those at the source's output, plus
        (once the reader is done) samples read but never fed."""
        with self._lock:
            read, fed, flight = self.read, self.fed, self.in_flight
        src, trk = self.source_gaps, self.fed_gaps
        lost = max(0, trk.missing - src.missing) + abs(trk.gaps - src.gaps)
        if reader_done:
            lost += read - fed
        return {
            "samples_read": read,
            "samples_fed": fed,
            "in_flight": flight,
            "lost_in_pipeline": lost,
            "sample_gaps": src.gaps,
            "gap_samples": src.missing,
        }
