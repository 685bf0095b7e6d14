"""`riftd run --record` against a full disk, with the fake headset: recording stops (status says
why), tracking goes on, shutdown is clean and the exit code says the recording failed. And an
existing recording is not overwritten without --force."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import HANG_GUARD_S, child_env, limit_child

#: ``riftd run --record`` with the fake headset, watched from a thread of the same process: once the
#: server listens (its start returns), the status topic says when the recording failed and whether
#: samples kept coming after it; every wait is for a notification, bounded by the client's timeout.
SCRIPT = r"""
import json, os, signal, sys, threading
from riftd.api.client import Client
from riftd.api.server import Server
from riftd.cli.main import build_parser
from riftd.cli.commands import run as run_cmd
from riftd.sim import dk2 as fake

rec, sock = sys.argv[1], sys.argv[2]
dev = fake.FakeHidDevice.from_synth("yaw_sweep", seconds=1.0, loop=True)
args = build_parser().parse_args(["run", "--no-render", "--record", rec, "--socket", sock])
serving = threading.Event()
start = Server.start

def start_and_tell(self):
    start(self)
    serving.set()

Server.start = start_and_tell

def watch():
    if not serving.wait(60):
        os.kill(os.getpid(), signal.SIGTERM)
        return
    c = Client(sock, timeout=60)
    at_error = None
    for st in c.subscribe("status", rate_hz=50):
        if at_error is None and (st.get("recording") or {}).get("error"):
            at_error = st["samples"]
        if at_error is not None and st["samples"] >= at_error + 500:
            break
    print("STATUS " + json.dumps({"at_error": at_error, "after": st["samples"], "state": st["state"],
                                  "recording": st.get("recording")}), flush=True)
    os.kill(os.getpid(), signal.SIGTERM)

threading.Thread(target=watch, daemon=True).start()
sys.exit(run_cmd.run(args, hid_module=fake.FakeHidModule(dev)))
"""


@pytest.mark.realtime
def test_full_disk_while_recording_stops_the_recording_not_tracking(tmp_path: Path) -> None:
    rec = tmp_path / "rec.pcapng"
    r = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(rec), str(tmp_path / "run" / "riftd.sock")],
        capture_output=True,
        text=True,
        env=child_env(tmp_path),
        preexec_fn=limit_child(fsize=48 * 1024),
        timeout=HANG_GUARD_S * 4,
    )
    line = next((x for x in r.stdout.splitlines() if x.startswith("STATUS ")), None)
    assert line is not None, r.stdout[-2000:] + r.stderr[-3000:]
    st = json.loads(line[len("STATUS ") :])
    assert st["recording"]["error"] and str(rec) in st["recording"]["error"]
    assert st["after"] >= st["at_error"] + 500 and st["state"] == "connected"  # tracking went on
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    assert "recording failed" in r.stderr
    assert r.returncode == 1
    assert st["recording"]["written"]["in"] > 0


def test_run_record_refuses_to_overwrite_without_force(tmp_path: Path) -> None:
    rec = tmp_path / "rec.pcapng"
    rec.write_bytes(b"an earlier recording")
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "riftd",
            "run",
            "--no-render",
            "--record",
            str(rec),
            "--socket",
            str(tmp_path / "s"),
        ],
        capture_output=True,
        text=True,
        env=child_env(tmp_path),
        timeout=HANG_GUARD_S,
    )
    assert r.returncode == 2 and "--force" in r.stderr
    assert rec.read_bytes() == b"an earlier recording"


RECORD_SCRIPT = r"""
import sys
from riftd.cli.main import main
from riftd.cli.commands import record
from riftd.sim.dk2 import FakeClock, FakeHidDevice, FakeHidModule
from riftd.drivers.dk2.link import Dk2Link
from riftd.sim.dk2_capture import synth_capture

res = synth_capture(None, "demo", 4.0, seed=9)
clk = FakeClock()
dev = FakeHidDevice([r.tobytes() for r in res.report_bytes], res.features, clock=clk)
record.make_link = lambda spec: Dk2Link(hid_module=FakeHidModule(dev), clock=clk, sleep=clk.sleep)
sys.exit(main(["record", sys.argv[1], "--seconds", "3"]))
"""


def test_riftd_record_on_a_full_disk_counts_only_what_the_file_holds(tmp_path: Path) -> None:
    from riftd.drivers.usbmon import read_capture

    out = tmp_path / "rec.pcapng"
    r = subprocess.run(
        [sys.executable, "-c", RECORD_SCRIPT, str(out)],
        capture_output=True,
        text=True,
        env=child_env(tmp_path),
        preexec_fn=limit_child(fsize=40 * 1024),
        timeout=HANG_GUARD_S * 3,
    )
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    said = int(r.stdout.split("IN packets written ")[1].split(",")[0])
    held = read_capture(out).n_in
    assert said == held  # not the reports that were still in a buffer when the disk filled
