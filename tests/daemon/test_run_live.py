"""`riftd run` with no headset attached (none ever is here): it says so, serves that state, invents
no pose, and stops cleanly on SIGTERM."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

HANG_GUARD_S = 60.0


def test_run_without_a_headset_serves_the_truth(raw_client, sock_path, tmp_path, daemons):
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
    deadline = time.monotonic() + HANG_GUARD_S
    while not sock_path.exists():
        if proc.poll() is not None:
            pytest.fail(f"riftd run exited: {proc.stderr.read()[-2000:]}")
        assert time.monotonic() < deadline, "never served"
        time.sleep(0.05)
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
    _, stderr = daemons.stop(proc)
    assert "no Oculus DK2 found" in stderr or "no Oculus Rift DK2 found" in stderr
    assert not sock_path.exists()
