"""The whole loop with no hardware: simulated Grbl rig on a pty, simulated headset and probe. The report
must recover what the simulation injected, and every failure must stop the rig with one clear line and
leave a report of what was recorded. Real time: the rig and the bench run against the wall clock."""

from __future__ import annotations

import json
import os
import signal
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from riftd.core import quat
from riftd.hil.rig_angles import quat_from_rpy
from riftd.sim.grbl import GrblSim

from .conftest import HERE, GrblFactory, HilRun

SHORT = str(HERE / "short.toml")
FLASH = str(HERE / "flash.toml")
#: SHORT's steps with short rests and [rig] stall_s = 2: for the runs that stop at a fault
FAULT = str(HERE / "fault.toml")
pytestmark = [pytest.mark.slow, pytest.mark.realtime]


def _with_last(profile: str, old: str, new: str, to: Path) -> str:
    """``profile`` with its last ``old`` replaced by ``new`` (a rest cut short), written to ``to``."""
    head, sep, tail = Path(profile).read_text().rpartition(old)
    assert sep, (profile, old)
    to.write_text(head + new + tail)
    return str(to)


def _short_flash(tmp_path: Path) -> str:
    """FLASH's rest of 4 s cut to 2.5 s: about 16 flashes, twice the 8 the latency tests need."""
    return _with_last(FLASH, "seconds = 4.0", "seconds = 2.5", tmp_path / "flash-2.5s.toml")


def test_recovers_mounting_and_delay_and_replays_the_same(
    grbl_sim: GrblFactory, hil: HilRun, tmp_path: Path
) -> None:
    sim = grbl_sim()
    out = tmp_path / "run"
    rc, stdout, _err, rep = hil(
        out,
        SHORT,
        "--rig",
        f"grbl:{sim.path}",
        "--headset",
        "sim",
        "--sim-mount-rpy-deg",
        "10,-5,3",
        "--sim-delay-ms",
        "12",
        plots=True,
    )
    assert rc == 0, _err
    assert rep is not None
    err_deg = np.degrees(
        float(quat.angle_between(np.array(rep["mounting"]["quat"]), quat_from_rpy(10, -5, 3)))
    )
    assert err_deg < 0.2, rep["mounting"]
    assert rep["mounting"]["rpy_deg"] == pytest.approx([10, -5, 3], abs=0.2)
    assert rep["lag_ms"] == pytest.approx(12.0, abs=1.0)
    assert 0 < rep["orientation_rmse_deg"] < 0.5 and rep["drift_deg_per_min"] is not None
    assert {s["kind"] for s in rep["segments"]} == {"rest", "sweep", "sine", "flick", "move"}
    assert all(s["rmse_deg"] is not None for s in rep["segments"])
    assert rep["rig"]["dialect"] == "grbl" and rep["rig"]["moves"] > 10 and rep["rig"]["errors"] == 0
    assert sim.overflows == 0
    assert "mounting rotation" in stdout and (out / "report.md").exists()
    assert (out / "orientation-error.png").exists() and (out / "following.png").exists()
    # offline: the same numbers from the files alone
    rc2, _stdout2, _, rep2 = hil(tmp_path / "unused", "--replay", str(out))
    assert rc2 == 0 and rep2 is None
    again = json.loads((out / "report.json").read_text())
    assert again["mounting"] == rep["mounting"] and again["lag_ms"] == rep["lag_ms"]


@pytest.mark.parametrize("delay_ms", [5.0, 13.0, 30.0])
def test_photodiode_delay_is_recovered(
    grbl_sim: GrblFactory, hil: HilRun, tmp_path: Path, delay_ms: float
) -> None:
    sim = grbl_sim()
    rc, _out, err, rep = hil(
        tmp_path / "run",
        _short_flash(tmp_path),
        "--rig",
        f"grbl:{sim.path}",
        "--headset",
        "sim",
        "--probe",
        "sim",
        "--sim-probe-delay-ms",
        str(delay_ms),
        plots=delay_ms == 30.0,  # the latency histogram, once
    )
    assert rc == 0, err
    assert rep is not None
    lm = rep["latency_ms"]
    assert lm["frames"] >= 8 and lm["matched_photodiode"] >= 0.8 * lm["frames"], lm
    assert lm["photodiode_minus_frameid"]["p50"] == pytest.approx(delay_ms, abs=1.0), (lm, rep.get("probe"))
    assert lm["photodiode"]["p50"] > lm["frameid"]["p50"] > 0
    assert (tmp_path / "run" / "latency-histogram.png").exists() == (delay_ms == 30.0)


def _fault_run(
    grbl_sim: GrblFactory, hil: HilRun, tmp_path: Path, kind: str | None = None, plots: bool = False
) -> tuple[GrblSim, int, str, dict[str, Any] | None]:
    sim = grbl_sim()
    if kind is not None:
        sim.fault_after_motion_s = (kind, 0.6, 1)
    rc, _out, err, rep = hil(
        tmp_path / "run", FAULT, "--rig", f"grbl:{sim.path}", "--headset", "sim", plots=plots
    )
    return sim, rc, err, rep


def _assert_stopped_with_report(
    rc: int, err: str, rep: dict[str, Any] | None, words: list[str], tmp_path: Path
) -> None:
    assert rc == 1, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("riftd hil: stopped after") and all(w in last for w in words), last
    assert rep is not None and rep["outcome"]["ok"] is False
    assert rep["rig"]["status_reports"] > 20  # what was recorded before the stop is kept
    assert (tmp_path / "run" / "dk2.pcapng").stat().st_size > 0


def test_alarm_stops_and_reports(grbl_sim: GrblFactory, hil: HilRun, tmp_path: Path) -> None:
    sim, rc, err, rep = _fault_run(grbl_sim, hil, tmp_path, kind="alarm", plots=True)
    _assert_stopped_with_report(rc, err, rep, ["ALARM:1", "feed hold", "soft reset"], tmp_path)
    assert "![following.png](following.png)" in (tmp_path / "run" / "report.md").read_text()  # partial data
    assert sim.state == "Alarm" and "$X" not in sim.lines  # never unlocked behind the user's back


def test_silent_rig_times_out_and_stops(grbl_sim: GrblFactory, hil: HilRun, tmp_path: Path) -> None:
    sim, rc, err, rep = _fault_run(grbl_sim, hil, tmp_path, kind="mute")
    _assert_stopped_with_report(rc, err, rep, ["no status report"], tmp_path)
    assert b"!" in sim.realtime and b"\x18" in sim.realtime  # hold and reset were still sent
    # --no-plots: the report without plots
    assert "![" not in (tmp_path / "run" / "report.md").read_text()
    assert not list((tmp_path / "run").glob("*.png"))


def test_pulled_cable_stops_and_reports(grbl_sim: GrblFactory, hil: HilRun, tmp_path: Path) -> None:
    _sim, rc, err, rep = _fault_run(grbl_sim, hil, tmp_path, kind="pull")
    _assert_stopped_with_report(rc, err, rep, ["lost"], tmp_path)


#: SIGINT once the rig has been moving and has answered this many status polls (25 Hz: about 2.4 s).
INTERRUPT_AFTER_REPORTS = 60


def test_sigint_stops_the_rig_and_reports(grbl_sim: GrblFactory, hil: HilRun, tmp_path: Path) -> None:
    # Ctrl-C as a terminal delivers it: Python's KeyboardInterrupt handler in place, which it is not
    # when the test process started with SIGINT ignored (a background job of a non-interactive shell)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _sigint_run(grbl_sim, hil, tmp_path)
    finally:
        signal.signal(signal.SIGINT, previous)


def _sigint_run(grbl_sim: GrblFactory, hil: HilRun, tmp_path: Path) -> None:
    sim = grbl_sim()
    sent: list[int] = []

    def interrupt(rig: GrblSim) -> None:  # Ctrl-C while the rig is jogging, timed by its own reports
        if rig.state == "Jog" and not sent and rig.reports >= INTERRUPT_AFTER_REPORTS:
            sent.append(rig.reports)
            # to the main thread, as a terminal's Ctrl-C reaches the foreground process's main thread
            signal.pthread_kill(threading.main_thread().ident or 0, signal.SIGINT)

    sim.report_listeners.append(interrupt)
    rc, _out, err, rep = hil(tmp_path / "run", FAULT, "--rig", f"grbl:{sim.path}", "--headset", "sim")
    assert sent and rc == 130, err
    assert "interrupted (Ctrl-C)" in err.strip().splitlines()[-1]
    assert rep is not None and rep["outcome"]["ok"] is False and rep["rig"]["status_reports"] > 20
    assert not sim.blocks and b"\x18" in sim.realtime


def test_refuses_to_start_in_alarm_or_beyond_the_rig(
    grbl_sim: GrblFactory, hil: HilRun, tmp_path: Path
) -> None:
    sim = grbl_sim(start_in_alarm=True)
    rc, _out, err, _rep = hil(tmp_path / "a", SHORT, "--rig", f"grbl:{sim.path}", "--headset", "sim")
    assert rc == 1 and "in alarm" in err and not any(line.startswith("$J") for line in sim.lines)
    slow = grbl_sim(settings={112: 6000})  # 100 deg/s on roll: the roll flick needs 400
    rc, _out, err, _rep = hil(tmp_path / "b", SHORT, "--rig", f"grbl:{slow.path}", "--headset", "sim")
    assert rc == 1 and "$112=6000" in err and "nothing was moved" in err
    assert not any(line.startswith("$J") for line in slow.lines)


def test_servo_rig_runs_the_loop(hil: HilRun, tmp_path: Path) -> None:
    from riftd.sim.servo import ServoSim

    sim = ServoSim().start()
    try:
        rc, _out, err, rep = hil(
            tmp_path / "run", _short_flash(tmp_path), "--rig", f"servo:{sim.path}", "--headset", "sim"
        )
    finally:
        sim.close()
    assert rc == 0, err
    assert rep is not None
    assert (
        rep["rig"]["dialect"] == "servo" and rep["rig"]["status_reports"] > 20 and rep["rig"]["errors"] == 0
    )
    assert any(line.startswith("POS?") for line in sim.lines)


def test_a_pulled_cable_reads_as_lost_on_write_as_on_read() -> None:
    """Whichever end notices first, a write or the reader thread, the reason says the link is lost
    (the run's last line is matched on it)."""
    import pty

    from riftd.drivers.rig import RigLinkError
    from riftd.drivers.rig.link import LineLink

    master, slave = pty.openpty()
    failures: list[str] = []
    link = LineLink(os.ttyname(slave), on_line=lambda _line: None, on_failure=failures.append)
    link.open()
    try:
        os.close(master)  # the cable
        with pytest.raises(RigLinkError, match="lost"):
            for _ in range(100):  # the pty may take a write or two before it reports the hang-up
                link.write(b"?")
    finally:
        link.close()
        os.close(slave)
    assert all("lost" in f for f in failures)


def test_sigterm_stops_the_rig_and_writes_the_partial_report(
    grbl_sim: GrblFactory, hil: HilRun, tmp_path: Path
) -> None:
    """`timeout riftd hil ...` sends SIGTERM: the run stops as for Ctrl-C (rig halted, report of what was
    recorded), exit 143, and the handler in place before the run is put back after it."""
    sim = grbl_sim()
    sent: list[int] = []

    def terminate(rig: GrblSim) -> None:  # SIGTERM while the rig is jogging, timed by its own reports
        if rig.state == "Jog" and not sent and rig.reports >= INTERRUPT_AFTER_REPORTS:
            sent.append(rig.reports)
            signal.pthread_kill(threading.main_thread().ident or 0, signal.SIGTERM)

    sim.report_listeners.append(terminate)
    before = signal.getsignal(signal.SIGTERM)
    rc, _out, err, rep = hil(tmp_path / "run", FAULT, "--rig", f"grbl:{sim.path}", "--headset", "sim")
    assert sent and rc == 143, err
    last = err.strip().splitlines()[-1]
    assert "terminated (SIGTERM)" in last and "rig stopped: feed hold" in last, last
    assert rep is not None and rep["outcome"]["ok"] is False and rep["rig"]["status_reports"] > 20
    assert (tmp_path / "run" / "report.md").exists() and not sim.blocks and b"\x18" in sim.realtime
    assert signal.getsignal(signal.SIGTERM) == before


def test_a_rig_slower_than_planned_completes_the_profile_with_its_slip(hil: HilRun, tmp_path: Path) -> None:
    """A controller executing at a quarter of real time (riftd's Grbl simulator, ``speed=0.25``) on
    every step kind, the streamed sine included: the flow control waits for it while it makes
    progress, the run completes, the fit still recovers the mounting and the delay (judged against the
    reported positions), and the report gives the slip. SHORT with its last rest cut to 0.5 s (the
    first, where the filter settles, is kept; no drift is measured). (The bundled 60 s profile at this
    speed takes minutes: docs/performance.md has that run.)"""
    profile = _with_last(SHORT, "seconds = 2.0", "seconds = 0.5", tmp_path / "short-last-rest.toml")
    sim = GrblSim(speed=0.25).start()
    try:
        out = tmp_path / "run"
        rc, stdout, err, rep = hil(
            out,
            profile,
            "--rig",
            f"grbl:{sim.path}",
            "--headset",
            "sim",
            "--sim-mount-rpy-deg",
            "10,-5,3",
            "--sim-delay-ms",
            "12",
            plots=True,
        )
    finally:
        sim.close()
    assert rc == 0, err
    assert rep is not None and rep["outcome"]["reason"] == "profile complete"
    assert rep["mounting"]["rpy_deg"] == pytest.approx([10, -5, 3], abs=0.2)
    assert rep["lag_ms"] == pytest.approx(12.0, abs=1.0)
    fol = rep["following"]
    assert fol["performed_share"] > 0.95
    assert fol["slip_s"]["max"] > 1.0  # a quarter speed is seconds late by the end of a step
    assert all(row["slip_end_s"] is not None for row in fol["steps"])
    assert "schedule slip" in stdout and (out / "following.png").exists()


def _bundled_steps(name: str, keep: list[int], to: Path) -> Path:
    """The bundled profile ``name`` with its header (profile, rig caps, latency) and only the steps
    at the indices ``keep``: its own settings, a fraction of its run time."""
    header, *steps = (HERE.parent.parent / "configs" / "hil" / name).read_text().split("[[step]]")
    to.write_text(header + "".join("[[step]]" + steps[i] for i in keep))
    return to


def test_the_bundled_servo_profile_runs_on_a_slow_servo_rig(hil: HilRun, tmp_path: Path) -> None:
    """configs/hil/servo-30s.toml's settings, first rest and sweep on the simulated servo board at half
    speed: completed, the board performed the profile (a MOVE that replaces the one in progress would
    cut it short, so the driver waits for a slow board), the slip reported."""
    from riftd.sim.servo import ServoSim

    profile = _bundled_steps("servo-30s.toml", [0, 1], tmp_path / "servo.toml")
    sim = ServoSim(speed=0.5).start()
    try:
        rc, _out, err, rep = hil(
            tmp_path / "run",
            str(profile),
            "--rig",
            f"servo:{sim.path}",
            "--headset",
            "sim",
            "--sim-delay-ms",
            "12",
        )
    finally:
        sim.close()
    assert rc == 0, err
    assert rep is not None and rep["rig"]["dialect"] == "servo" and rep["rig"]["errors"] == 0
    assert rep["following"]["performed_share"] > 0.9 and rep["following"]["slip_s"]["max"] is not None
    assert rep["lag_ms"] == pytest.approx(12.0, abs=1.0)
