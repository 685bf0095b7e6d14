"""riftd's own rig simulators against the firmware behaviour they copy, driven by injected ticks (no
wall clock): Grbl 1.1's 128-byte RX buffer answered only when the 15-block planner has room
(interface.md "Streaming Protocol"; planner.h BLOCK_BUFFER_SIZE 16, one kept free), acceleration-limited
execution, the speed factor of a controller slower than real time, and the servo board likewise."""

from __future__ import annotations

import os

import numpy as np
import pytest

from riftd.sim.grbl import PLANNER_BLOCKS, GrblSim
from riftd.sim.servo import ServoSim


def _drain(fd: int) -> bytes:
    out = b""
    os.set_blocking(fd, False)
    try:
        while chunk := os.read(fd, 65536):
            out += chunk
    except BlockingIOError:
        pass
    return out


def _client(sim: GrblSim | ServoSim) -> int:
    return os.open(sim.path, os.O_RDWR | os.O_NOCTTY)


def _run(sim: GrblSim | ServoSim, seconds: float, t0: float = 100.0, dt: float = 0.002) -> float:
    t = t0
    sim.tick(t)
    for _ in range(round(seconds / dt)):
        t += dt
        sim.tick(t)
    return t


def test_grbl_answers_a_jog_only_when_the_planner_has_room() -> None:
    sim = GrblSim()
    fd = _client(sim)
    try:
        for k in range(PLANNER_BLOCKS + 2):  # one line at a time, as a character-counting host sends
            sim.on_bytes(f"$J=G90G21X{k + 1:.3f}F600\n".encode())
        assert len(sim.blocks) == PLANNER_BLOCKS and sim.overflows == 0
        assert _drain(fd).count(b"ok") == PLANNER_BLOCKS  # two lines wait in the RX buffer, unanswered
        assert sim.rx.count(b"\n") == 2
        _run(sim, 0.5)  # blocks finish: the waiting lines are planned and answered
        assert _drain(fd).count(b"ok") == 2 and not sim.rx
    finally:
        os.close(fd)
        sim.pull_cable()


@pytest.mark.parametrize("speed", [1.0, 0.25])
def test_grbl_executes_at_its_speed_factor_with_acceleration(speed: float) -> None:
    sim = GrblSim(speed=speed)
    fd = _client(sim)
    try:
        sim.on_bytes(b"$J=G90G21X30F36000\n")  # 30 deg at up to 600 deg/s, 2000 deg/s^2
        _run(sim, 0.1)
        # 0.1 s of acceleration at 2000 deg/s^2 covers 10 deg; a quarter speed a quarter of the time
        assert sim.mpos[0] == pytest.approx(0.5 * 2000 * (0.1 * speed) ** 2, rel=0.05)
        _run(sim, 2.0 / speed, t0=100.1)
        assert sim.mpos[0] == pytest.approx(30.0) and sim.state == "Idle"
    finally:
        os.close(fd)
        sim.pull_cable()


def test_grbl_refuses_a_bad_speed_or_hostile_mode() -> None:
    with pytest.raises(ValueError, match="speed"):
        GrblSim(speed=0.0)
    with pytest.raises(ValueError, match="hostile"):
        GrblSim(hostile="polite")


def test_the_liar_acknowledges_and_never_moves() -> None:
    sim = GrblSim(hostile="liar")
    fd = _client(sim)
    try:
        sim.on_bytes(b"$J=G90G21X30F6000\n?")
        _run(sim, 0.2)
        out = _drain(fd)
        assert b"ok" in out and b"<Idle|MPos:0.000,0.000,0.000" in out and not sim.blocks
    finally:
        os.close(fd)
        sim.pull_cable()


@pytest.mark.parametrize("speed", [1.0, 0.25])
def test_servo_glides_at_its_speed_factor(speed: float) -> None:
    sim = ServoSim(speed=speed)
    fd = _client(sim)
    try:
        sim.on_bytes(b"MOVE 10 0 0 1000\n")  # 10 deg in 1 s: 10 deg/s, well under the caps
        _run(sim, 0.5)
        assert sim.pos[0] == pytest.approx(10 * 0.5 * speed, abs=0.2)
        _run(sim, 1.5 / speed, t0=100.5)
        assert np.allclose(sim.pos, [10, 0, 0], atol=1e-3)
        assert b"OK" in _drain(fd)
    finally:
        os.close(fd)
        sim.pull_cable()
