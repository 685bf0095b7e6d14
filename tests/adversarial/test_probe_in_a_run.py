"""A hostile light probe in a whole `riftd hil` run (simulated rig and headset, the probe on a pty read by
the real reader): its ProbeError fails the run with one line naming what the probe sent, the rig is
told to stop, and the report of what was recorded is written. Real time: the bench runs on the wall
clock."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from riftd.cli.main import main
from riftd.sim.grbl import GrblSim
from riftd.sim.panel import Scanned
from riftd.sim.probe import SimProbe

FLASH = Path(__file__).resolve().parents[1] / "hil" / "flash.toml"
pytestmark = [pytest.mark.slow, pytest.mark.realtime]


class _Dark:
    """A panel that never lights the patch: the hostile probes do not look at it."""

    persistence_s = 0.002

    def frame_scanned_before(self, t: float) -> Scanned | None:
        return None


@pytest.mark.parametrize(
    ("mode", "words"), [("garbage", "without a valid frame"), ("backwards", "backwards")]
)
def test_a_hostile_probe_stops_the_run_with_its_reason(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], mode: str, words: str
) -> None:
    import time

    rig = GrblSim().start()
    probe = SimProbe(_Dark(), time.monotonic, hostile=mode).start()
    try:
        out = tmp_path / "run"
        args = ["--rig", f"grbl:{rig.path}", "--headset", "sim", "--probe", probe.path, "--out", str(out)]
        rc = main(["hil", str(FLASH), *args, "--force"])
    finally:
        probe.close()
        rig.close()
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]
    assert rc == 1 and "light probe failed" in last and words in last and "Traceback" not in err, last
    rep = json.loads((out / "report.json").read_text())
    assert rep["outcome"]["ok"] is False and (out / "report.md").exists()
