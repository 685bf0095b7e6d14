"""OSC output: the message layout, and end to end over loopback: every message is the pose after the
traced sample with the same device time."""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np
import pytest
from pythonosc.osc_message import OscMessage

from riftd.cli.main import main
from riftd.core.contracts import PoseSnapshot
from riftd.outputs import osc


def test_message_is_riftd_pose_with_a_double_time_and_float_quaternion() -> None:
    pose = PoseSnapshot(5.0, 3600.000125, (0.5, 0.5, -0.5, 0.5), (0.0, 0.0, 0.0), 9, "connected")
    msg = OscMessage(osc.encode(pose))
    assert msg.address == "/riftd/pose"
    assert b",dffff" in msg.dgram
    t, *q = msg.params
    assert t == 3600.000125  # a double keeps the microseconds after an hour
    assert q == pytest.approx([0.5, 0.5, -0.5, 0.5], abs=1e-7)


@pytest.mark.timeout(120)
def test_replay_sends_the_traced_poses_over_loopback(
    sine_scheme: object, isolated_env: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from riftd.tracking.trace import read_trace

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.0)
    port = rx.getsockname()[1]
    trace = isolated_env / "t.csv"
    argv = ["replay", "sine:?seconds=1", "--speed", "0", "--trace", str(trace)]
    rc = main([*argv, "--output", f"osc:127.0.0.1:{port}?rate=1000", "--output", f"osc::{port}"])
    err = capsys.readouterr().err
    assert rc == 0, err
    msgs = []
    while True:
        try:
            msgs.append(OscMessage(rx.recv(256)))
        except BlockingIOError:
            break
    rx.close()
    assert len(msgs) >= 2  # two outputs, each at least the final pose
    tr = read_trace(trace)
    for m in msgs:
        assert m.address == "/riftd/pose"
        t, *q = m.params
        row = np.flatnonzero(np.abs(tr[:, 0] - t) < 5e-7)
        assert len(row) == 1, t  # the pose after exactly one traced sample
        np.testing.assert_allclose(q, tr[row[0], 1:], atol=1e-6)  # float32 of the same estimate
    assert max(m.params[0] for m in msgs) == pytest.approx(tr[-1, 0], abs=5e-7)  # the final pose went out
