"""Frame slots: slot times from a base, the latch queue between the threads, and the pose latched."""

from __future__ import annotations

import numpy as np
import pytest

from riftd.daemon.config import Config
from riftd.daemon.frame_slots import Latch, LatchQueue, Settings, SlotClock, frames_expected, latch_pose
from tests.support.daemon import FakeTracker


def test_slot_clock_changes_rate_at_a_slot_and_does_not_drift() -> None:
    c = SlotClock()
    c.start(100.0, 0, 75)
    assert c.time(1_000_000, 75) == 100.0 + 1_000_000 / 75  # from the base, not summed periods
    assert c.time(10, 75) == 100.0 + 10 / 75
    # slot 10 keeps its place (its interval was scheduled at 75 Hz); 30 Hz from there on
    assert c.time(10, 30) == 100.0 + 10 / 75
    assert c.time(13, 30) == pytest.approx(100.0 + 10 / 75 + 3 / 30, abs=1e-12)
    c.reset()
    assert not c.started
    with pytest.raises(RuntimeError):
        c.time(0, 75)


def test_a_host_clock_jump_moves_the_slot_instead_of_latching_across_it() -> None:
    c = SlotClock()
    c.start(100.0, 0, 75)
    assert not c.rebase_on_jump(100.5, 3, 75)  # an ordinary gap
    assert c.rebase_on_jump(1e6, 3, 75)  # a day later: slot 3 moves there
    assert c.time(3, 75) == 1e6 and c.time(4, 75) == pytest.approx(1e6 + 1 / 75)


def _latch(i: int, config: Config) -> Latch:
    return Latch(i, float(i), np.array([1.0, 0, 0, 0]), 0.0, 0.0, 0, 0.0, 0.0, config, 0)


def test_latch_queue_catch_up_overflow_and_end(config: Config) -> None:
    overflows: list[int] = []
    q = LatchQueue(on_overflow=lambda: overflows.append(1), max_pending=3)
    for i in range(5):
        q.put(_latch(i, config))
    assert q.dropped == 2 and len(overflows) == 2  # the two oldest went, counted

    def first(latch: Latch | None) -> int:
        assert latch is not None
        return latch.index

    assert first(q.take(catch_up=False, interrupt=lambda: False)) == 2
    assert first(q.take(catch_up=True, interrupt=lambda: False)) == 4 and q.skipped == 1
    assert q.take(catch_up=False, interrupt=lambda: True, timeout=0.01) is None  # e.g. a snapshot to serve
    q.close()
    assert q.take(catch_up=False, interrupt=lambda: False) is None and q.drained()


def test_frames_expected_counts_the_slots_a_replay_latches() -> None:
    assert frames_expected(1.0, 75) == 75
    assert frames_expected(1.0 + 1e-12, 75) == 75  # float noise is not one more slot
    assert frames_expected(0.0, 75) == 0


def test_latch_pose_predicts_to_the_display_time_with_the_slots_settings(config: Config) -> None:
    tracker = FakeTracker()
    s = np.zeros(2, dtype=[("t_device_s", "f8"), ("gyro", "f8", (3,))])
    s["t_device_s"], s["gyro"][:, 1] = [1.0, 1.001], 2.0
    tracker.update(s)
    config.set({"tracking.display_delay_s": 0.01})
    latch = latch_pose(
        tracker, 7, 10.004, Settings(config.snapshot(), 3), t_arrival=10.0, samples=2, t_latch_host=10.005
    )
    # display time: the newest sample's device time + the time since it arrived + the display delay
    assert latch.t_display == pytest.approx(1.001 + 0.004 + 0.01)
    assert latch.index == 7 and latch.t == 10.004 and latch.samples == 2 and latch.config_version == 3
    assert np.allclose(latch.q, tracker.predict(latch.t_display).q)  # the prediction, not the newest pose
    config.set({"tracking.prediction": "off"})
    off = latch_pose(
        tracker, 8, 10.02, Settings(config.snapshot(), 4), t_arrival=10.0, samples=2, t_latch_host=0
    )
    assert np.allclose(off.q, tracker.orientation)
