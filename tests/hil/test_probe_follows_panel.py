"""The photodiode figure only from a probe whose light follows what the panel showed. The standalone
simulated probe (`riftd sim probe`) flashes on its own timer, unrelated to the run's flashes: its
latency is refused with the reason, where it used to give a figure (tests/hil/test_loop.py has the
probe that does follow the panel, whose figure is kept). Real time: the bench runs on the wall clock."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import HERE, GrblFactory, HilRun

FLASH = str(HERE / "flash.toml")
pytestmark = [pytest.mark.slow, pytest.mark.realtime]


def test_a_probe_flashing_on_its_own_timer_is_refused(
    grbl_sim: GrblFactory, hil: HilRun, tmp_path: Path
) -> None:
    probe = subprocess.Popen(
        [sys.executable, "-m", "riftd", "sim", "probe", "--seconds", "60"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert probe.stdout is not None
        path = probe.stdout.readline().strip()
        assert path.startswith("/dev/"), path
        rig = grbl_sim()
        rc, stdout, err, rep = hil(
            tmp_path / "run", FLASH, "--rig", f"grbl:{rig.path}", "--headset", "sim", "--probe", path
        )
    finally:
        probe.terminate()
        probe.wait()
    assert rc == 0, err
    assert rep is not None
    lm = rep["latency_ms"]
    assert lm["frames"] >= 8 and rep["probe"]["edges"] >= 3, (lm, rep.get("probe"))
    assert "does not follow the panel" in lm["photodiode_refused"]
    assert lm["photodiode"]["p50"] is None and lm["photodiode_minus_frameid"]["p50"] is None
    assert lm["frameid"]["p50"] is not None  # the headset's own figure stands
    assert "photodiode latency refused" in stdout
