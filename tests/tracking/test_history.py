"""Pose history: slerp between samples, clamps, the window a pose may be asked for, compaction."""

from __future__ import annotations

import math

import numpy as np
import pytest

from riftd.core import quat
from riftd.tracking import PoseOutOfWindow, Tracker, prediction
from riftd.tracking.history import PoseHistory

from .helpers import angle_deg, still


def test_history_slerp_and_clamps() -> None:
    w = math.radians(90.0)
    trk = Tracker("6d", history_s=1.0)
    trk.update(still(3000, gyro=(0.0, w, 0.0)))
    t_last = trk.t
    # halfway between samples: the yaw is linear in time
    t_q = t_last - 0.2005
    p = trk.pose_at(t_q)
    assert not p.predicted
    assert (
        angle_deg(p.q, quat.mul(trk.orientation, quat.from_axis_angle(np.array([0, 1, 0]), -w * 0.2005)))
        < 0.01
    )
    assert p.angular_velocity[1] == pytest.approx(w, abs=0.01)
    # the oldest kept pose (about 1 s back) is still answered
    oldest = float(trk.history.t[0])
    assert t_last - 1.01 < oldest < t_last - 0.99
    old = trk.pose_at(oldest)
    assert (
        angle_deg(
            old.q,
            quat.mul(trk.orientation, quat.from_axis_angle(np.array([0, 1, 0]), -w * (t_last - oldest))),
        )
        < 0.01
    )
    # future: prediction, up to the clamp
    assert trk.pose_at(t_last + 0.02).predicted
    assert trk.pose_at(t_last + prediction.MAX_HORIZON_S).predicted


@pytest.mark.parametrize("ahead", [-10.0, -1.5, 0.1001, 5.0])
def test_pose_outside_the_window_is_an_error_that_names_the_window(ahead: float) -> None:
    trk = Tracker("6d", history_s=1.0)
    trk.update(still(3000, gyro=(0.0, 0.5, 0.0), t0=40.0))
    t_last, oldest = trk.t, float(trk.history.t[0])
    with pytest.raises(PoseOutOfWindow) as info:
        trk.pose_at(t_last + ahead)
    e = info.value
    assert e.oldest == pytest.approx(oldest) and e.newest == pytest.approx(t_last)
    assert e.latest == pytest.approx(t_last + prediction.MAX_HORIZON_S)
    assert f"{oldest:.6f}" in str(e) and f"{t_last:.6f}" in str(e)
    assert ("older" in str(e)) == (ahead < 0)
    assert set(e.window()) == {"oldest_t", "newest_t", "latest_at"}


def test_history_extend_compacts_and_keeps_order() -> None:

    h = PoseHistory(5)
    for k in range(23):
        h.extend(np.array([float(k)]), np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3)))
    assert list(h.t) == [18.0, 19.0, 20.0, 21.0, 22.0]
    h.extend(np.arange(100.0, 112.0), np.tile([1.0, 0, 0, 0], (12, 1)), np.zeros((12, 3)))
    assert list(h.t) == [107.0, 108.0, 109.0, 110.0, 111.0]
