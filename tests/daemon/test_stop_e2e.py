"""Stopping `riftd replay --serve` while it renders is a clean exit: SIGTERM while the renderer starts,
SIGINT once it renders; no traceback, no "Task was destroyed", exit status 0. Before the first frame
`snapshot` answers at once. `status` says what priority each thread got."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.daemon import Daemons, RawClientFactory
from tests.support.wallclock import WaitUntil

pytestmark = [pytest.mark.realtime, pytest.mark.slow]

STOP_GUARD_S = 60.0
FIRST_FRAME_GUARD_S = 240.0  # the render process's start (context, shader compiles) on a busy machine
NOT_CLEAN = ("Traceback", "Task was destroyed", "could not read back", "crashed", "RenderFault")


def _replay(sock: Path, tmp_path: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "riftd", "replay", "--loop", "--serve", "--socket", str(sock)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ, XDG_CONFIG_HOME=str(tmp_path), XDG_STATE_HOME=str(tmp_path)),
    )


def _stop(proc: subprocess.Popen[str], sig: signal.Signals) -> str:
    proc.send_signal(sig)
    _out, err = proc.communicate(timeout=STOP_GUARD_S)
    assert proc.returncode == 0, err[-3000:]
    for bad in NOT_CLEAN:
        assert bad not in err, err[-3000:]
    return err


def test_sigterm_while_the_renderer_starts_is_clean(
    raw_client: RawClientFactory, sock_path: Path, tmp_path: Path, daemons: Daemons, wait_until: WaitUntil
) -> None:
    proc = daemons.watch(_replay(sock_path, tmp_path))
    wait_until(sock_path.exists, "the socket", STOP_GUARD_S)
    c = raw_client(sock_path)
    st = c.call("status")
    if st["state"] == "starting":  # the usual case on llvmpipe: the first frame is seconds away
        reply = c.request("snapshot")
        assert reply["error"]["message"].endswith("no frame has been rendered yet")
    c.close()
    err = _stop(proc, signal.SIGTERM)
    assert "SIGTERM: stopping" in err


def test_sigint_while_rendering_is_clean_and_status_names_the_priorities(
    raw_client: RawClientFactory, sock_path: Path, tmp_path: Path, daemons: Daemons, wait_until: WaitUntil
) -> None:
    proc = daemons.watch(_replay(sock_path, tmp_path))
    wait_until(sock_path.exists, "the socket", STOP_GUARD_S)
    c = raw_client(sock_path, FIRST_FRAME_GUARD_S)
    wait_until(lambda: c.call("stats")["frames"] > 1, "frames", FIRST_FRAME_GUARD_S)
    prio = c.call("status")["priority"]
    assert isinstance(prio["reader"], str) and isinstance(prio["server"], str)
    assert "not requested" not in prio["reader"] and "not requested" not in prio["server"]
    assert "not requested" not in prio["frames"]  # the frame thread asks too, as a companion
    assert prio["render"]["sched"] == "SCHED_BATCH"  # render.sched "auto"
    c.close()
    err = _stop(proc, signal.SIGINT)
    assert "SIGINT: stopping" in err
