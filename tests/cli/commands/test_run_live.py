"""`riftd run` with no headset attached (none ever is here): it says so, serves that state, invents
no pose, and stops cleanly on SIGTERM."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import IO

import pytest

from tests.support.daemon import Daemons, RawClient


@pytest.mark.realtime
def test_run_without_a_headset_serves_the_truth(
    raw_client: Callable[[Path], RawClient],
    sock_path: Path,
    tmp_path: Path,
    daemons: Daemons,
    wait_for_line: Callable[[IO[str], str], list[str]],
) -> None:
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path), XDG_STATE_HOME=str(tmp_path))
    proc = daemons.watch(
        subprocess.Popen(
            [sys.executable, "-m", "riftd", "run", "--no-render", "--socket", str(sock_path)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
    )
    assert proc.stderr is not None
    before = wait_for_line(proc.stderr, "riftd: serving on")  # printed once the socket accepts
    c = raw_client(sock_path)
    st = c.call("status")
    assert st["source"] == "hid" and st["state"] in ("disconnected", "reconnecting")
    assert st["samples"] == 0 and st["frames"] == 0
    assert "DK2" in (st["error"] or "")
    err = c.request("pose")["error"]
    assert err["code"] == -32000 and "no pose yet" in err["message"]
    assert c.call("stats")["last_frame"] is None
    assert c.request("recenter")["error"]["code"] == -32000
    c.close()
    _, after = daemons.stop(proc)
    stderr = "".join(before) + after
    assert "no Oculus DK2 found" in stderr or "no Oculus Rift DK2 found" in stderr
    assert "headset disconnected" not in stderr  # it never was connected
    assert not sock_path.exists()
