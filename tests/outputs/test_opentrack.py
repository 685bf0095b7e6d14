"""OpenTrack output: the angle convention on single-axis and composed rotations, the datagram layout,
and end to end over loopback against the trace of the same replay."""

from __future__ import annotations

import math
import socket
import struct
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from riftd.cli.main import main
from riftd.core.contracts import PoseSnapshot
from riftd.outputs import opentrack
from riftd.outputs.opentrack import opentrack_angles_deg, yaw_pitch_roll_deg


def _axis_q(axis: str, deg: float) -> np.ndarray:
    h = math.radians(deg) / 2
    v = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1)}[axis]
    return np.array([math.cos(h), *(math.sin(h) * c for c in v)])


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def test_single_axis_signs_follow_opentrack() -> None:
    # riftd: +yaw about world +Y turns the head left; OpenTrack counts yaw positive to the right.
    assert opentrack_angles_deg(tuple(_axis_q("y", 30))) == pytest.approx((-30, 0, 0), abs=1e-9)
    # +pitch about head +X looks up, in both.
    assert opentrack_angles_deg(tuple(_axis_q("x", 20))) == pytest.approx((0, 20, 0), abs=1e-9)
    # +roll about head +Z (toward the wearer) lifts the right ear, in both.
    assert opentrack_angles_deg(tuple(_axis_q("z", 10))) == pytest.approx((0, 0, 10), abs=1e-9)


@pytest.mark.parametrize("yaw,pitch,roll", [(40, 25, -15), (-170, -60, 80), (120, 5, 179), (0, 89.9, 0)])
def test_composed_rotation_is_split_yaw_then_pitch_then_roll(yaw: float, pitch: float, roll: float) -> None:
    q = _qmul(_qmul(_axis_q("y", yaw), _axis_q("x", pitch)), _axis_q("z", roll))
    assert yaw_pitch_roll_deg(tuple(q)) == pytest.approx((yaw, pitch, roll), abs=1e-6)
    assert yaw_pitch_roll_deg(tuple(-3.0 * q)) == pytest.approx(
        (yaw, pitch, roll), abs=1e-6
    )  # any scale, sign


def test_gimbal_lock_and_bad_input() -> None:
    q = _qmul(_qmul(_axis_q("y", 30), _axis_q("x", 90)), _axis_q("z", 0))
    y, p, r = yaw_pitch_roll_deg(tuple(q))
    assert p == pytest.approx(90, abs=1e-6) and y == pytest.approx(30, abs=1e-4) and r == 0
    for bad in ((0, 0, 0, 0), (math.nan, 0, 0, 1), (math.inf, 0, 0, 0)):
        with pytest.raises(ValueError, match="not an orientation"):
            yaw_pitch_roll_deg(bad)


def test_datagram_is_six_little_endian_doubles() -> None:
    pose = PoseSnapshot(1.0, 0.5, tuple(_axis_q("y", -45)), (0.0, 0.0, 0.0), 7, "connected")
    data = opentrack.encode(pose)
    assert len(data) == 48
    assert struct.unpack("<6d", data) == pytest.approx((0, 0, 0, 45, 0, 0), abs=1e-9)


def _yaw_deg(q: NDArray[np.float64]) -> NDArray[np.float64]:
    w, x, y, z = q.T
    yaw: NDArray[np.float64] = np.degrees(np.arctan2(2 * (w * y + x * z), 1 - 2 * (x * x + y * y)))
    return yaw


@pytest.mark.timeout(120)
def test_replay_sends_the_traced_angles_over_loopback(
    sine_scheme: object, isolated_env: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from riftd.tracking.trace import read_trace

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.0)
    port = rx.getsockname()[1]
    trace = isolated_env / "t.csv"
    argv = ["replay", "sine:?seconds=1&amp=90&freq=0.5", "--speed", "0", "--trace", str(trace)]
    rc = main([*argv, "--output", f"opentrack:127.0.0.1:{port}?rate=1000"])
    err = capsys.readouterr().err
    assert rc == 0, err
    got = []
    while True:
        try:
            got.append(struct.unpack("<6d", rx.recv(64)))
        except BlockingIOError:
            break
    rx.close()
    assert got, "no datagram arrived"
    sent = int(err.split(f"opentrack:127.0.0.1:{port}?rate=1000: ")[1].split(" poses sent")[0])
    assert sent == len(got)  # loopback loses nothing; every sent pose arrived
    tr = read_trace(trace)
    yaw_trace = _yaw_deg(tr[:, 1:])  # rises monotonically over this second (0 .. 45 deg)
    assert np.all(np.diff(yaw_trace) > 0)
    ot = np.array(got)
    assert np.all(ot[:, :3] == 0) and np.all(np.abs(ot[:, 4:]) < 1e-3)  # no position, no pitch or roll
    # Every datagram is the pose after some traced sample, in order, and the last is the final pose.
    rows = np.searchsorted(yaw_trace, -ot[:, 3])
    rows = np.clip(rows, 0, len(yaw_trace) - 1)
    near = np.minimum(
        np.abs(yaw_trace[rows] + ot[:, 3]), np.abs(yaw_trace[np.maximum(rows - 1, 0)] + ot[:, 3])
    )
    assert near.max() < 1e-4, near.max()  # the trace keeps 9 decimals of q
    assert np.all(np.diff(-ot[:, 3]) >= 0)
    assert -ot[-1, 3] == pytest.approx(yaw_trace[-1], abs=1e-4)
