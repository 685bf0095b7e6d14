"""Faults of the render process: killed (restarted with backoff while tracking and the API go on),
stopped (the overdue frame is reported in status, and a SIGTERM still stops the daemon promptly). A
real daemon in real time: the assertions are on states and counts; each wait has a hang guard."""

from __future__ import annotations

import os
import signal
import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest

from riftd.cli.replies import Reply
from tests.support.wallclock import WaitUntil

from .conftest import Daemon, Raw

pytestmark = [pytest.mark.slow, pytest.mark.gl, pytest.mark.realtime]

#: Cheap frames: 10 Hz, a tenth of the density, no chroma; a stopped frame is overdue after 5 budgets.
CONFIG = """
[render]
density = 0.1
mode = "conventional"
chroma = "off"
fps = 10
watchdog_budgets = 5
hang_s = 60.0
governor = false
"""


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split()[2]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")


def test_render_process_killed_then_stopped(
    wait_until: WaitUntil, daemon: Callable[..., Daemon], raw: Callable[..., Raw], tmp_path: Path
) -> None:
    cfg = tmp_path / "riftd.toml"
    cfg.write_text(CONFIG)
    d = daemon("replay", "--serve", "--loop", "--render", "--config", str(cfg))
    c = raw(d.socket, timeout=30)

    def status() -> Reply:
        return Reply.of(c.request("status")["result"], "status")

    def render_process() -> Reply:
        """status's render_process; null (before the first start) reads as an empty object."""
        return status().maybe_obj("render_process") or Reply({}, "status.render_process")

    wait_until(lambda: status().integer("frames") >= 2 and render_process().raw("pid", None), "frames", 120)
    first = render_process().integer("pid")

    os.kill(first, signal.SIGKILL)
    wait_until(lambda: render_process().integer("restarts") >= 1, "a restart", 120)
    assert d.alive()  # the daemon outlived its renderer
    frames_then = status().integer("frames")
    wait_until(lambda: status().integer("frames") > frames_then + 2, "frames after the restart", 120)
    assert "result" in c.request("pose")
    second = render_process().integer("pid")
    assert second != first

    os.kill(second, signal.SIGSTOP)
    try:
        wait_until(lambda: render_process().text("state") == "overdue", "the overdue report", 60)
        assert "overdue" in render_process().text("reason")
        assert "result" in c.request("pose")  # the API is not held by the stopped renderer
        d.proc.send_signal(signal.SIGTERM)
        try:
            rc = d.proc.wait(15)  # the systemd unit's TimeoutStopSec
        except subprocess.TimeoutExpired:
            pytest.fail("SIGTERM did not stop the daemon within 15 s while its render process was stopped")
        assert rc == 0, d.stderr()[-2000:]
        wait_until(lambda: _gone(second), "the stopped render process to be killed", 10)
    finally:
        if not _gone(second):
            os.kill(second, signal.SIGKILL)
