"""The servo line protocol of docs/rig-protocol.md against its simulator."""

from __future__ import annotations

import time

import pytest
from riftd.drivers.rig import RigCommandError, RigLinkError, RigRangeError, open_rig


def test_move_and_read_back(servo_sim):
    rig = open_rig(f"servo:{servo_sim.path}")
    try:
        rig.connect()
        rig.move_to((20.0, -10.0, 5.0), 100.0)
        assert servo_sim.lines[-1].startswith("MOVE 20.00 -10.00 5.00 ")
        ms = int(servo_sim.lines[-1].split()[-1])
        assert ms == pytest.approx(1000 * (20**2 + 10**2 + 5**2) ** 0.5 / 100, abs=2)
        time.sleep(0.05)
        st = rig.wait_idle(5.0)
        assert st.pos == pytest.approx((20.0, -10.0, 5.0), abs=0.02)
    finally:
        rig.close()


def test_range_and_error_replies(servo_sim):
    rig = open_rig(f"servo:{servo_sim.path}", soft_limits_deg=((-170, 170), (-60, 60), (-60, 60)))
    try:
        rig.connect()
        with pytest.raises(RigRangeError, match="pitch"):
            rig.move_to((0.0, 70.0, 0.0), 100.0)
        with pytest.raises(RigCommandError, match="ERR 2 out of range"):
            rig.move_to((150.0, 0.0, 0.0), 100.0)  # within riftd's limits, beyond the board's
        assert rig.counters.errors == 1
    finally:
        rig.close()


def test_stop_and_pulled_cable(servo_sim):
    rig = open_rig(f"servo:{servo_sim.path}")
    try:
        rig.connect()
        rig.move_to((80.0, 0.0, 0.0), 40.0)  # 2 s glide
        deadline = time.monotonic() + 5.0
        while servo_sim.pos[0] <= 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert rig.stop() == "STOP sent"
        deadline = time.monotonic() + 5.0
        while servo_sim.target[0] == 80.0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert servo_sim.target[0] < 80 and rig.wait_idle(5.0).pos[0] < 80
        servo_sim.pull_cable()
        with pytest.raises(RigLinkError):
            rig.wait_idle(3.0)
    finally:
        rig.close()
