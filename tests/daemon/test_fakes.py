"""The daemon tests' doubles (tests/support/daemon.py) keep the contracts they stand in for."""

from __future__ import annotations

import numpy as np

from riftd.core.contracts import Tracker
from riftd.core.sensor import SAMPLE_DTYPE
from tests.support.daemon import FakeTracker


def test_fake_tracker_process_returns_the_orientation_after_each_sample() -> None:
    s = np.zeros(3, SAMPLE_DTYPE)
    s["t_device_s"], s["gyro"][:, 1] = [1.0, 1.5, 2.0], 0.2
    tracker: Tracker = FakeTracker()  # the Protocol, checked by mypy
    q = tracker.process(s)
    assert q.shape == (3, 4)
    # yaw 0 at the first sample (no step before it), then 0.1 rad per half second about +Y
    yaws = np.array([0.0, 0.1, 0.2])
    assert np.allclose(q, np.stack([np.cos(yaws / 2), 0 * yaws, np.sin(yaws / 2), 0 * yaws], axis=1))
    assert np.allclose(q[-1], tracker.orientation) and tracker.t == 2.0
    again = FakeTracker()
    again.update(s)  # update is process without the output
    assert np.allclose(again.orientation, tracker.orientation)
