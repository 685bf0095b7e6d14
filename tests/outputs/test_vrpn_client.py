"""End to end with VRPN's own client (``vrpn_print_devices``, from ../shared/tools/vrpn; skipped
without it): ``riftd replay --output vrpn`` serves two clients at once, each gets the pose the socket
API serves, within the two decimals the client prints, and no "No response from server"."""

from __future__ import annotations

import math
import os
import re
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from riftd.core import paths
from tests.daemon.test_replay_e2e import connect, riftd, wait_until_ended
from tests.support.daemon import Daemons, RawClientFactory
from tests.support.wallclock import WaitUntil

CLIENT = Path(__file__).resolve().parents[3] / "shared" / "tools" / "vrpn" / "vrpn_print_devices"
#: the client printf()s into a file: line-buffer it (glibc's stdbuf) so that each report shows at once
LINE_BUFFERED = ["stdbuf", "-oL"] if shutil.which("stdbuf") else []
_QUAT = re.compile(r"quat \(\s*(-?\d+\.\d+),\s*(-?\d+\.\d+),\s*(-?\d+\.\d+),\s*(-?\d+\.\d+)\)")

pytestmark = [
    pytest.mark.realtime,
    pytest.mark.slow,
    pytest.mark.skipif(not os.access(CLIENT, os.X_OK), reason=f"VRPN's client not found at {CLIENT}"),
]


def _free_port() -> int:
    """A port free for both TCP and UDP (VRPN listens on both)."""
    for _ in range(50):
        with socket.socket() as t, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
            t.bind(("127.0.0.1", 0))
            port = int(t.getsockname()[1])
            try:
                u.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    pytest.fail("no free port")


@pytest.mark.timeout(180)
def test_vrpn_print_devices_receives_the_served_pose(
    raw_client: RawClientFactory, sock_path: Path, tmp_path: Path, daemons: Daemons, wait_until: WaitUntil
) -> None:
    port = _free_port()
    env = dict(os.environ, XDG_STATE_HOME=str(tmp_path / "state"), XDG_CONFIG_HOME=str(tmp_path / "cfg"))
    proc = daemons.watch(
        riftd(
            "replay",
            str(paths.bundled_capture()),
            "--speed",
            "0",
            "--serve",
            "--hold",
            "--no-render",
            "--socket",
            str(sock_path),
            "--output",
            f"vrpn::{port}?velocity=1",
            env=env,
        )
    )
    api = connect(raw_client, sock_path, proc)
    wait_until_ended(raw_client, sock_path)
    pose = api.call("pose")  # the replay has ended: this is the pose every client gets on connect
    outs = [tmp_path / f"vrpn{i}.txt" for i in range(2)]
    clients = [
        subprocess.Popen(
            [*LINE_BUFFERED, str(CLIENT), f"Tracker0@127.0.0.1:{port}"],
            stdout=f.open("w"),
            stderr=subprocess.STDOUT,
        )
        for f in outs
    ]
    try:
        wait_until(lambda: all(len(_QUAT.findall(f.read_text())) >= 1 for f in outs), "a pose in each client")
        st = api.call("status")
        time.sleep(4.0)  # the client pings each second and warns after 3 s without a pong: stay past that
    finally:
        for c in clients:
            c.send_signal(signal.SIGINT)
        for c in clients:
            try:
                c.wait(10)
            except subprocess.TimeoutExpired:
                c.kill()
                c.wait()
    w, x, y, z = pose["q"]
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    for f in outs:
        text = f.read_text()
        assert "No response from server" not in text, text
        got = np.array([float(v) for v in _QUAT.findall(text)[0]])  # (x, y, z, w) as VRPN prints
        np.testing.assert_allclose(got, [x, y, z, w], atol=0.005 + 1e-9)  # the two decimals it prints
        g = got / np.linalg.norm(got)
        angle = 2 * math.degrees(math.acos(min(1.0, abs(float(np.dot(g, [x, y, z, w]))))))
        assert angle < 1.2  # the print's rounding alone allows up to 2 * asin(0.01) = 1.15 deg
    assert st["state"] == "ended"
    api.close()
    _out, err = daemons.stop(proc)
    assert re.search(r"output vrpn::\d+\?velocity=1: \d+ poses sent, .*2 connections", err), err
