"""Hostile Grbl controllers (``riftd.sim.grbl.HOSTILE``) on a pty: each run ends at the step where the
rig misbehaved, with one line naming what it did, the rig told to stop (feed hold and soft reset on the
wire), and the report of what was recorded. Real time: the rig and the bench run against the wall clock."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from riftd.sim.grbl import GrblSim
from tests.support.wallclock import WaitUntil

from .conftest import HERE, GrblFactory, HilRun

FAULT = str(HERE / "fault.toml")  # short.toml's steps, short rests, [rig] stall_s = 2
pytestmark = [pytest.mark.slow, pytest.mark.realtime]


@pytest.fixture
def hostile() -> Iterator[list[GrblSim]]:
    sims: list[GrblSim] = []
    yield sims
    for s in sims:
        s.close()


def _run(
    hil: HilRun, tmp_path: Path, sims: list[GrblSim], mode: str
) -> tuple[GrblSim, int, str, dict[str, Any]]:
    sim = GrblSim(hostile=mode).start()
    sims.append(sim)
    rc, _out, err, rep = hil(tmp_path / "run", FAULT, "--rig", f"grbl:{sim.path}", "--headset", "sim")
    assert rc == 1, err
    assert rep is not None and rep["outcome"]["ok"] is False
    last = err.strip().splitlines()[-1]
    # at the first moving step (the flood's 64 KiB may take until the next one on a loaded machine)
    assert last.startswith("riftd hil: stopped after") and ("(1/" in last or "(2/" in last), last
    assert "rig stopped: feed hold" in last and "Traceback" not in err, err
    assert b"!" in sim.realtime and b"\x18" in sim.realtime  # the rig was told to stop
    return sim, rc, last, rep


def test_a_rig_that_acknowledges_jogs_and_never_moves_fails(
    hil: HilRun, tmp_path: Path, hostile: list[GrblSim]
) -> None:
    sim, _rc, last, rep = _run(hil, tmp_path, hostile, "liar")
    assert "did not perform the profile" in last and "Idle at (0.0, 0.0, 0.0)" in last, last
    assert any(line.startswith("$J=") for line in sim.lines) and not sim.blocks
    assert rep["following"]["performed_share"] < 0.1  # the report says so too


def test_an_impossible_position_stops_the_run_at_once(
    hil: HilRun, tmp_path: Path, hostile: list[GrblSim]
) -> None:
    _sim, _rc, last, rep = _run(hil, tmp_path, hostile, "huge-position")
    assert "outside its range" in last and "99999" in last and "0000000000" not in last, last
    assert rep["rig"]["moves"] <= 30  # stopped on the first report after the first jogs, not later


def test_a_non_finite_position_stops_the_run_at_once(
    hil: HilRun, tmp_path: Path, hostile: list[GrblSim]
) -> None:
    _sim, _rc, last, _rep = _run(hil, tmp_path, hostile, "nan-position")
    assert "non-finite position" in last and "no status report" not in last, last


def test_a_flood_without_line_ends_is_bounded_counted_and_named(
    hil: HilRun, tmp_path: Path, hostile: list[GrblSim]
) -> None:
    _sim, _rc, last, rep = _run(hil, tmp_path, hostile, "garbage")
    assert "bytes in lines over 512 bytes" in last and "over-long lines" in last, last
    assert rep["rig"]["discarded_lines"] > 0


def test_a_rig_that_stops_stepping_mid_jog_is_named_a_stopped_controller(
    hil: HilRun, tmp_path: Path, hostile: list[GrblSim]
) -> None:
    """grbl-sim's failure (riftd.sim.grbl.HOSTILE["frozen"]): Jog at a fixed position, planner full."""
    sim, _rc, last, _rep = _run(hil, tmp_path, hostile, "frozen")
    assert "rig made no progress for" in last and "last seen: Jog at" in last, last
    assert "reports Jog but its position does not change: it stopped executing its moves" in last, last
    # a feed hold cannot stop a rig that does not step; the soft reset flushed its queue
    assert "feed hold (no halt seen in" in last and not sim.blocks, last


def test_a_port_closing_under_a_write_is_a_lost_link_not_a_traceback(
    grbl_sim: GrblFactory,
    wait_until: WaitUntil,
    caplog: pytest.LogCaptureFixture,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """pyserial's flush() is tcdrain(), which raises termios.error (not an OSError) on a port that went
    away under it: the poll thread's next write must fail the rig as a lost link, and log no traceback."""
    import termios

    from riftd.drivers.rig import RigLinkError
    from riftd.drivers.rig.grbl import GrblRig

    crashed: list[threading.ExceptHookArgs] = []
    monkeypatch.setattr(threading, "excepthook", crashed.append)
    sim = grbl_sim()
    rig = GrblRig(sim.path)
    rig.connect()
    try:
        port = rig._link._port
        assert port is not None

        def gone() -> None:
            raise termios.error(5, "Input/output error")

        port.flush = gone  # type: ignore[method-assign]  # the port as it is after the adapter went away
        wait_until(lambda: rig._failure is not None, "the poll thread's next write")
        with pytest.raises(RigLinkError, match="lost on write"):
            rig.check()
    finally:
        rig.close()
    assert not crashed and "Traceback" not in caplog.text
