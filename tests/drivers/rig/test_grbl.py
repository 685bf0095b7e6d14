"""The Grbl 1.1 rig driver: status parsing per the interface documentation, character-counting flow
control, alarms, timeouts, a pulled cable, and a responder that is not riftd's simulator.

The tests against a simulated board run on a pty in real time (marked ``realtime``): they wait for the
rig's own status reports (events), never for time, and assert on counts and orderings."""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

import pytest
from riftd.drivers.rig import (
    AxisMap,
    Rig,
    RigAlarm,
    RigCommandError,
    RigError,
    RigLinkError,
    RigRangeError,
    RigStatus,
    RigTimeout,
    dialects,
    open_rig,
)
from riftd.drivers.rig.grbl import GrblRig, parse_status

from riftd.sim.grbl import GrblSim
from riftd.sim.pty_device import PtyDevice

MakeSim = Callable[..., GrblSim]


def wait_for_status(rig: Rig, pred: Callable[[RigStatus], bool], timeout_s: float = 5.0) -> RigStatus:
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


def moving(st: RigStatus) -> bool:
    return st.state == "Jog" and st.pos[0] > 0


@pytest.mark.parametrize(
    ("line", "state", "key", "xyz"),
    [
        ("<Idle|MPos:1.000,2.000,3.000|FS:0,0|WCO:0.500,0.000,0.000>", "Idle", "MPos", (1, 2, 3)),
        (
            "<Hold:0|WPos:-2.5,0.000,11.0|Bf:15,128|FS:0,0|Ov:100,100,100|Pn:XZ>",
            "Hold",
            "WPos",
            (-2.5, 0, 11),
        ),
        ("<Jog|MPos:10.000,-5.000,0.250|Bf:14,101|F:500>", "Jog", "MPos", (10, -5, 0.25)),
        ("<Door:1|MPos:0,0,0|FS:0,0>", "Door", "MPos", (0, 0, 0)),
        ("<Alarm|MPos:0.000,0.000,0.000|FS:0,0|Pn:P>", "Alarm", "MPos", (0, 0, 0)),
        ("<Run|Ln:99|MPos:1,1,1,4|FS:300,0>", "Run", "MPos", (1, 1, 1, 4)),  # 4-axis build, fields reordered
        ("<Check|WPos:0,0,0>", "Check", "WPos", (0, 0, 0)),
        ("<Sleep|MPos:0,0,0>", "Sleep", "MPos", (0, 0, 0)),
        ("<Home|MPos:0,0,0>", "Home", "MPos", (0, 0, 0)),
    ],
)
def test_status_report_variants(line: str, state: str, key: str, xyz: tuple[float, ...]) -> None:
    st = parse_status(line)
    assert st is not None and st["state"] == state and st[key] == xyz


@pytest.mark.parametrize(
    "line", ["<Idle>", "<Bogus|MPos:0,0,0>", "<Idle|MPos:1,x,3>", "Idle|MPos:0,0,0", "<Idle|MPos:1,2>"]
)
def test_malformed_status_is_refused(line: str) -> None:
    assert parse_status(line) is None


def test_a_non_finite_position_parses_for_the_driver_to_refuse_with_its_reason() -> None:
    """Not dropped as malformed (that would read as "no status report" a second later): the driver
    stops on it at once, naming it (tests/hil/test_hostile_rigs.py)."""
    st = parse_status("<Idle|MPos:nan,0,1e308>")
    assert st is not None
    mpos = st["MPos"]
    assert isinstance(mpos, tuple) and math.isnan(mpos[0]) and mpos[2] == 1e308


def test_dialects_are_listed_from_the_registry() -> None:
    assert dialects() == ["grbl", "servo"]
    with pytest.raises(ValueError, match="known: grbl, servo"):
        open_rig("marlin:/dev/null")
    with pytest.raises(ValueError, match="DIALECT:URL"):
        open_rig("/dev/ttyUSB0")


@pytest.mark.realtime
def test_connect_reads_settings_and_streams_within_the_rx_buffer(grbl_sim: MakeSim) -> None:
    sim = grbl_sim()
    rig = open_rig(f"grbl:{sim.path}")
    try:
        rig.connect()
        lim = rig.limits()
        assert lim[0].max_rate_dps == pytest.approx(600.0) and lim[2].max_accel_dps2 == 2000.0
        assert "$110" in lim[0].rate_source
        rig.zero()
        for k in range(60):  # more lines than fit in 128 bytes: flow control must hold them back
            rig.move_to((0.5 * k, -0.25 * k, 0.1 * k), 400.0)
        st = rig.wait_idle(10.0)
        assert st.pos == pytest.approx((29.5, -14.75, 5.9), abs=1e-3)
        assert sim.overflows == 0 and 100 < sim.max_rx <= 128  # the buffer was used, never overrun
        assert sum(1 for line in sim.lines if line.startswith("$J=")) == 60
        assert rig.counters.moves == 60 and rig.counters.errors == 0
    finally:
        rig.close()


@pytest.mark.realtime
def test_work_positions_with_wpos_mask_and_axis_signs(grbl_sim: MakeSim) -> None:
    sim = grbl_sim(settings={10: 0})  # $10=0: reports carry WPos
    sim.mpos[:] = (5.0, 5.0, 5.0)
    rig = open_rig(f"grbl:{sim.path}", axis_map=AxisMap(("Y", "X", "Z"), (-1.0, 1.0, 1.0)))
    try:
        rig.connect()
        rig.zero()
        rig.move_to((10.0, 2.0, -3.0), 300.0)
        st = rig.wait_idle(5.0)
        assert st.pos == pytest.approx((10.0, 2.0, -3.0), abs=1e-3)
        assert tuple(sim.mpos) == pytest.approx((5.0 + 2.0, 5.0 - 10.0, 5.0 - 3.0), abs=1e-3)
    finally:
        rig.close()


@pytest.mark.realtime
def test_refuses_to_start_in_alarm_and_unlocks_only_when_asked(grbl_sim: MakeSim) -> None:
    sim = grbl_sim(start_in_alarm=True)
    rig = open_rig(f"grbl:{sim.path}")
    with pytest.raises(RigAlarm, match=r"in alarm.*--unlock"):
        rig.connect()
    rig.close()
    assert "$X" not in sim.lines
    rig = open_rig(f"grbl:{sim.path}")
    try:
        rig.connect(unlock=True)
        assert "$X" in sim.lines and sim.state == "Idle"
    finally:
        rig.close()


@pytest.mark.realtime
def test_alarm_during_motion_fails_the_rig_and_stop_holds_and_resets(grbl_sim: MakeSim) -> None:
    sim = grbl_sim()
    rig = open_rig(f"grbl:{sim.path}")
    try:
        rig.connect()
        rig.move_to((80.0, 0.0, 0.0), 100.0)
        wait_for_status(rig, moving)
        with sim.lock:
            sim.alarm(1)
        with pytest.raises(RigAlarm, match="ALARM:1"):
            rig.wait_idle(3.0)
        assert "soft reset" in rig.stop()
    finally:
        rig.close()


@pytest.mark.realtime
def test_stop_mid_move_halts_before_reset_so_no_alarm(grbl_sim: MakeSim) -> None:
    sim = grbl_sim()
    rig = open_rig(f"grbl:{sim.path}")
    try:
        rig.connect()
        rig.move_to((80.0, 0.0, 0.0), 60.0)  # well over a second of motion
        wait_for_status(rig, moving)
        msg = rig.stop()
        assert "halted" in msg and "acknowledged" in msg
        assert sim.state == "Idle" and not sim.blocks and 0 < sim.mpos[0] < 80
    finally:
        rig.close()


@pytest.mark.realtime
def test_silent_rig_times_out(grbl_sim: MakeSim) -> None:
    sim = grbl_sim()
    rig = GrblRig(sim.path, status_timeout_s=0.3)
    try:
        rig.connect()
        rig.move_to((80.0, 0.0, 0.0), 10.0)  # 8 s of motion: only a timeout can end the wait below
        sim.muted = True
        with pytest.raises(RigTimeout, match="no status report"):
            rig.wait_idle(6.0)
    finally:
        rig.close()


@pytest.mark.realtime
def test_pulled_cable_is_a_link_error(grbl_sim: MakeSim) -> None:
    sim = grbl_sim()
    rig = open_rig(f"grbl:{sim.path}")
    try:
        rig.connect()
        rig.move_to((40.0, 0.0, 0.0), 100.0)
        sim.pull_cable()
        with pytest.raises(RigLinkError, match="lost"):
            rig.wait_idle(3.0)
    finally:
        rig.close()


@pytest.mark.realtime
def test_soft_limit_refusals(grbl_sim: MakeSim) -> None:
    sim = grbl_sim(settings={20: 1, 130: 60})  # Grbl's own soft limits: +-30 around machine zero here
    rig = GrblRig(sim.path, soft_limits_deg=((-90, 90), (-45, 45), (-45, 45)))
    try:
        rig.connect()
        with pytest.raises(RigRangeError, match=r"pitch 50\.00"):
            rig.move_to((0.0, 50.0, 0.0), 100.0)  # riftd's own limit: refused before sending
        rig.move_to((40.0, 0.0, 0.0), 100.0)  # Grbl refuses the jog: error:15
        with pytest.raises(RigCommandError, match="error:15"):
            rig.wait_idle(3.0)
    finally:
        rig.close()


class ScriptedGrbl(PtyDevice):
    """Not the simulator: answers like a Grbl 1.1 board with start-up lines and chatter, and never moves
    faster than one line per tick, so the driver's counting is all that keeps the RX buffer safe."""

    def __init__(self) -> None:
        super().__init__()
        self.rx = bytearray()
        self.worst = 0
        self.received: list[str] = []
        self.ticks = 0

    def on_bytes(self, data: bytes) -> None:
        for b in data:
            if b == ord("?"):
                self.send(b"<Idle|WPos:1.000,2.000,3.000|Bf:15,128|FS:0,0|Pn:Z>\r\n")
            elif b == 0x18:
                self.send(b"\r\nGrbl 1.1f ['$' for help]\r\n>G54:ok\r\n")
            elif b < 0x80 and b not in (ord("!"), ord("~")):
                self.rx.append(b)
        self.worst = max(self.worst, len(self.rx))

    def tick(self, now: float) -> None:
        self.ticks += 1
        if self.ticks % 5:
            return
        cut = self.rx.find(b"\n")
        if cut >= 0:
            line = self.rx[:cut].decode()
            del self.rx[: cut + 1]
            self.received.append(line)
            if line == "$$":
                self.send(b"$10=0\r\n$13=0\r\n$110=6000.000\r\n$111=6000.000\r\n$112=6000.000\r\n")
                self.send(b"$120=500.000\r\n$121=500.000\r\n$122=500.000\r\n")
            self.send(b"[MSG:chatter]\r\n>G54:ok\r\nok\r\n")


@pytest.mark.realtime
def test_against_a_scripted_board() -> None:
    dev = ScriptedGrbl()
    dev.start()
    rig = GrblRig(dev.path)
    try:
        rig.connect()
        assert rig.limits()[0].max_rate_dps == pytest.approx(100.0)
        for k in range(30):
            rig.move_to((float(k), 0.0, 0.0), 50.0)
        rig.wait_idle(10.0)
        assert len([r for r in dev.received if r.startswith("$J=G90G21")]) == 30
        assert dev.worst <= 128
        st = rig.status()
        assert st is not None and st.pos == (1.0, 2.0, 3.0)
    finally:
        rig.close()
        dev.close()


@pytest.mark.realtime
def test_a_hold_or_door_the_rig_raised_itself_fails_the_run(grbl_sim: MakeSim) -> None:
    sim = grbl_sim()
    rig = open_rig(f"grbl:{sim.path}")
    try:
        rig.connect()
        rig.move_to((80.0, 0.0, 0.0), 60.0)
        wait_for_status(rig, moving)
        with sim.lock:
            sim.state = "Door:1"  # the safety door switch opened (the state the next report carries)
        with pytest.raises(RigAlarm, match=r"safety door opened \(Door:1\)"):
            rig.wait_idle(5.0)
    finally:
        rig.close()


@pytest.mark.realtime
def test_a_controller_reset_during_a_run_fails_it(grbl_sim: MakeSim) -> None:
    sim = grbl_sim()
    rig = open_rig(f"grbl:{sim.path}")
    try:
        rig.connect()
        rig.move_to((80.0, 0.0, 0.0), 60.0)
        with sim.lock:
            sim.send(b"\r\nGrbl 1.1h ['$' for help]\r\n")  # as after a brown-out or a reset button
        with pytest.raises(RigError, match="restarted during the run"):
            rig.wait_idle(5.0)
    finally:
        rig.close()


@pytest.mark.realtime
def test_rig_config_caps_below_the_firmware_are_named(grbl_sim: MakeSim) -> None:
    sim = grbl_sim()
    rig = GrblRig(sim.path, max_rate_dps=300.0, max_accel_dps2=5000.0)
    try:
        rig.connect()
        lim = rig.limits()[0]
        assert (lim.max_rate_dps, lim.rate_source) == (300.0, "[rig] max_rate_dps")
        assert lim.max_accel_dps2 == 2000.0 and lim.accel_source.startswith("$120=2000")  # firmware lower
    finally:
        rig.close()
