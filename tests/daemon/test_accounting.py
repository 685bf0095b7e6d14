"""Sample accounting: what the source delivered against what the tracker consumed."""

from __future__ import annotations

import numpy as np

from riftd.core.sensor import REPORT_DTYPE, SampleBatch
from riftd.daemon.accounting import CounterGaps, SampleAccounting
from tests.support.daemon import Fakes


def test_loss_between_source_and_tracker_is_detected(fakes: Fakes) -> None:
    """The accounting the bench relies on: a sample that the source delivered but the tracker
    never saw shows up as lost, even where the source itself had no gap."""
    src = fakes["source"](seconds=0.1)
    acc = SampleAccounting()
    batch = SampleBatch(src.all[:50], np.zeros(0, REPORT_DTYPE))
    acc.delivered(batch)
    acc.consumed(SampleBatch(src.all[:20], batch.reports))
    acc.consumed(SampleBatch(src.all[21:50], batch.reports))  # sample 20 went missing inside the pipeline
    c = acc.continuity(reader_done=True)
    assert c["sample_gaps"] == 0 and c["lost_in_pipeline"] >= 1
    assert c["samples_read"] == 50 and c["samples_fed"] == 49 and c["in_flight"] == 1


def test_counter_gaps_agree_for_short_and_long_arrays() -> None:
    """Short arrays (a real-time read) are checked in plain Python, long ones in numpy: the same counts."""
    counts = np.array([0, 1, 2, 5, 6, 6, 9, 10], dtype=np.int64)
    short, long = CounterGaps(), CounterGaps()
    for i in range(len(counts)):
        short.check(counts[i : i + 1])
    long.check(np.concatenate([counts, counts[-1] + 1 + np.arange(20)]))
    assert (short.gaps, short.missing) == (3, 4)  # 2->5 (2 missing), 6->6, 6->9 (2 missing)
    assert (long.gaps, long.missing) == (3, 4) and long.last == int(counts[-1]) + 20
