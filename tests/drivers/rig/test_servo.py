"""The servo line protocol of docs/rig-protocol.md against its simulator (a pty in real time: the
tests wait for the rig's status reports, never for time)."""

from __future__ import annotations

import threading
from collections.abc import Callable

import pytest
from riftd.drivers.rig import RigCommandError, RigLinkError, RigRangeError, RigStatus, open_rig
from riftd.drivers.rig.servo import ServoRig

from riftd.sim.servo import ServoSim

pytestmark = pytest.mark.realtime


def _open(sim: ServoSim, soft_limits_deg: tuple[tuple[float, float], ...] | None = None) -> ServoRig:
    rig = open_rig(f"servo:{sim.path}", soft_limits_deg=soft_limits_deg)
    assert isinstance(rig, ServoRig)
    return rig


def wait_for_status(rig: ServoRig, pred: Callable[[RigStatus], bool], timeout_s: float = 5.0) -> RigStatus:
    """The first status report from now on that satisfies ``pred`` (the rig's listener: an event)."""
    seen = threading.Event()
    got: list[RigStatus] = []

    def listen(st: RigStatus) -> None:
        if not seen.is_set() and pred(st):
            got.append(st)
            seen.set()

    rig.add_listener(listen)
    assert seen.wait(timeout_s), "no such status report came"
    return got[0]


def test_move_and_read_back(servo_sim: ServoSim) -> None:
    rig = _open(servo_sim)
    try:
        rig.connect()
        rig.move_to((20.0, -10.0, 5.0), 100.0)
        assert servo_sim.lines[-1].startswith("MOVE 20.00 -10.00 5.00 ")
        ms = int(servo_sim.lines[-1].split()[-1])
        assert ms == pytest.approx(1000 * (20**2 + 10**2 + 5**2) ** 0.5 / 100, abs=2)
        wait_for_status(rig, lambda st: st.state == "Run")  # the board took the move up
        st = rig.wait_idle(5.0)
        assert st.pos == pytest.approx((20.0, -10.0, 5.0), abs=0.02)
    finally:
        rig.close()


def test_range_and_error_replies(servo_sim: ServoSim) -> None:
    rig = _open(servo_sim, soft_limits_deg=((-170, 170), (-60, 60), (-60, 60)))
    try:
        rig.connect()
        with pytest.raises(RigRangeError, match="pitch"):
            rig.move_to((0.0, 70.0, 0.0), 100.0)
        with pytest.raises(RigCommandError, match="ERR 2 out of range"):
            rig.move_to((150.0, 0.0, 0.0), 100.0)  # within riftd's limits, beyond the board's
        assert rig.counters.errors == 1
    finally:
        rig.close()


def test_stop_and_pulled_cable(servo_sim: ServoSim) -> None:
    rig = _open(servo_sim)
    try:
        rig.connect()
        rig.move_to((80.0, 0.0, 0.0), 40.0)  # 2 s glide
        wait_for_status(rig, lambda st: st.state == "Run" and st.pos[0] > 0)  # under way
        assert rig.stop() == "STOP sent"
        # The first rest after the STOP: the board holds where it was, short of the target.
        held = wait_for_status(rig, lambda st: st.state == "Idle")
        assert held.pos[0] < 80 and servo_sim.target[0] < 80 and rig.wait_idle(5.0).pos[0] < 80
        servo_sim.pull_cable()
        with pytest.raises(RigLinkError):
            rig.wait_idle(3.0)
    finally:
        rig.close()
