"""`riftd sim rig|probe` as a user starts them: a subprocess that prints its pty path first."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
from riftd.drivers.probe import ProbeBlock
from riftd.drivers.probe.serial_probe import SerialProbe
from riftd.drivers.rig import open_rig

# subprocesses that start the CLI (a few seconds each), serving pty devices in real time
pytestmark = [pytest.mark.slow, pytest.mark.realtime]


def _start(*args: str) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "riftd", "sim", *args, "--seconds", "20"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    path = proc.stdout.readline().strip()  # the event: the device is up and its pty path printed
    if not path.startswith("/dev/"):
        proc.kill()
        pytest.fail(f"riftd sim printed {path!r} instead of a pty path; stderr: {proc.communicate()[1]}")
    return proc, path


@pytest.mark.parametrize("dialect", ["grbl", "servo"])
def test_sim_rig_serves_a_driver(dialect: str) -> None:
    proc, path = _start("rig", "--dialect", dialect)
    rig = open_rig(f"{dialect}:{path}")
    try:
        rig.connect()
        rig.move_to((5.0, -3.0, 2.0), 100.0)
        assert rig.wait_idle(10.0).pos == pytest.approx((5.0, -3.0, 2.0), abs=0.02)
    finally:
        rig.close()
        proc.terminate()
        proc.wait(10)


def test_sim_rig_settings_and_alarm_flags() -> None:
    proc, path = _start("rig", "--set", "$110=30000", "--alarm")
    rig = open_rig(f"grbl:{path}")
    try:
        with pytest.raises(Exception, match="in alarm"):
            rig.connect()
    finally:
        rig.close()
    rig = open_rig(f"grbl:{path}")
    try:
        rig.connect(unlock=True)
        assert rig.limits()[0].max_rate_dps == pytest.approx(500.0)
    finally:
        rig.close()
        proc.terminate()
        proc.wait(10)


def test_sim_probe_streams_frames_with_flashes() -> None:
    proc, path = _start("probe", "--delay-ms", "13", "--flash-period-s", "0.2")
    probe = SerialProbe(path)
    try:
        probe.open()
        levels: list[ProbeBlock] = []
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and sum(len(b.levels) for b in levels) < 3000:
            levels += probe.read(0.1)
        lv = [v for b in levels for v in b.levels]
        assert len(lv) >= 3000 and max(lv) > 2000 and min(lv) < 500  # 1.5 s at 2 kHz with lit flashes
        assert probe.decoder.bad_crc == 0 and probe.decoder.seq_gaps == 0
    finally:
        probe.close()
        proc.terminate()
        proc.wait(10)


def test_sim_rig_speed_and_hostile_flags() -> None:
    """``--speed`` reaches the simulator (a slow rig still arrives), ``--hostile liar`` acknowledges and
    stays put, and flags that do not fit are refused with exit 2."""
    proc, path = _start("rig", "--speed", "0.5")
    rig = open_rig(f"grbl:{path}")
    try:
        rig.connect()
        rig.move_to((4.0, 0.0, 0.0), 100.0)
        assert rig.wait_idle(20.0).pos == pytest.approx((4.0, 0.0, 0.0), abs=0.02)
    finally:
        rig.close()
        proc.terminate()
        proc.wait(10)
    proc, path = _start("rig", "--hostile", "liar")
    rig = open_rig(f"grbl:{path}")
    try:
        rig.connect()
        rig.move_to((4.0, 0.0, 0.0), 100.0)
        assert rig.wait_idle(10.0).pos == pytest.approx((0.0, 0.0, 0.0))
    finally:
        rig.close()
        proc.terminate()
        proc.wait(10)
    for bad in (["--speed", "0"], ["--dialect", "servo", "--hostile", "liar"]):
        done = subprocess.run(
            [sys.executable, "-m", "riftd", "sim", "rig", *bad, "--seconds", "1"],
            capture_output=True,
            text=True,
        )
        assert done.returncode == 2 and ("--speed" in done.stderr or "--hostile" in done.stderr), done.stderr
