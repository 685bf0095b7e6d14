"""End to end with VRPN's own client (``vrpn_print_devices``, from ../shared/tools/vrpn; skipped
without it): ``riftd replay --output vrpn`` serves two clients at once, each gets the pose the socket
API serves, within the two decimals the client prints, and no "No response from server"; in
motion, every report it prints is a traced pose, in order."""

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


@pytest.mark.timeout(180)
def test_every_pose_vrpn_receives_in_motion_is_a_traced_pose_in_order(
    tmp_path: Path, daemons: Daemons
) -> None:
    """A replay in real time while the head moves: each report VRPN's client prints is, within its two
    decimals, the fused pose after some traced sample, and those samples come in order."""
    from riftd.tracking.trace import read_trace

    port = _free_port()
    trace = tmp_path / "trace.csv"
    env = dict(os.environ, XDG_STATE_HOME=str(tmp_path / "state"), XDG_CONFIG_HOME=str(tmp_path / "cfg"))
    out = tmp_path / "vrpn.txt"
    client = subprocess.Popen(
        [*LINE_BUFFERED, str(CLIENT), f"Tracker0@127.0.0.1:{port}"],
        stdout=out.open("w"),
        stderr=subprocess.STDOUT,
    )
    try:
        proc = daemons.watch(
            riftd(
                "replay",
                str(paths.bundled_capture()),
                "--seconds",
                "4",
                "--no-render",
                "--trace",
                str(trace),
                "--output",
                f"vrpn::{port}",
                env=env,
            )
        )
        _out, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err
    finally:
        client.send_signal(signal.SIGINT)
        try:
            client.wait(10)
        except subprocess.TimeoutExpired:
            client.kill()
            client.wait()
    got = np.array([[float(v) for v in m] for m in _QUAT.findall(out.read_text())])
    assert len(got) >= 30, out.read_text()[-2000:]  # the client was connected for most of the 4 s
    tr = read_trace(trace)
    xyzw = tr[:, [2, 3, 4, 1]] * np.where(tr[:, 1:2] < 0, -1.0, 1.0)  # (x, y, z, w), w >= 0 as sent
    assert np.ptp(tr[:, 1:], axis=0).max() > 0.05  # the head moved: poses differ beyond the print's precision
    at = 0
    for k, g in enumerate(got):
        ok = np.flatnonzero(np.all(np.abs(xyzw[at:] - g) <= 0.005 + 1e-9, axis=1))
        assert len(ok), f"report {k} {g} is no traced pose after row {at}"
        at += int(ok[0])
