"""`riftd replay` end to end with the real capture reader, stream and tracker: the served API agrees
with the capture, SIGTERM stops cleanly, and replays are deterministic. Each wait is for an event (the
line the daemon prints once it serves, a status notification), bounded by a hang guard."""

from __future__ import annotations

import os
import selectors
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from riftd.core import paths
from riftd.daemon.frame_slots import frames_expected
from tests.support.daemon import Daemons, RawClient, RawClientFactory

HANG_GUARD_S = 60.0


def capture_truth(path: Path) -> tuple[int, float]:
    """Samples and arrival span of a capture, read directly through ReplaySource at speed 0."""
    from riftd.drivers.dk2.replay import ReplaySource

    from riftd.tracking.trace import batches_from

    src = ReplaySource(path, speed=0)
    src.open()
    t = np.concatenate([b.samples["t_host_s"] for b in batches_from(src)])
    return len(t), float(t.max() - t.min())


def riftd(*args: str, env: dict[str, str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "riftd", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def wait_for_stderr(proc: subprocess.Popen[str], needle: str) -> str:
    """Read the child's stderr (below its text wrapper, so ``communicate`` later gets the rest) until
    ``needle`` appears; fails if the child exits first or the hang guard runs out."""
    assert proc.stderr is not None
    fd = proc.stderr.fileno()
    seen = b""
    deadline = time.monotonic() + HANG_GUARD_S
    with selectors.DefaultSelector() as sel:
        sel.register(fd, selectors.EVENT_READ)
        while needle.encode() not in seen:
            left = deadline - time.monotonic()
            if left <= 0:
                pytest.fail(f"riftd never printed {needle!r}: {seen.decode(errors='replace')[-2000:]}")
            if sel.select(left):
                chunk = os.read(fd, 65536)
                if not chunk:
                    pytest.fail(f"riftd exited early: {seen.decode(errors='replace')[-2000:]}")
                seen += chunk
    return seen.decode(errors="replace")


def connect(raw_client: RawClientFactory, path: Path, proc: subprocess.Popen[str]) -> RawClient:
    """A client once the daemon says it serves on ``path``."""
    wait_for_stderr(proc, f"serving on {path}")
    return raw_client(path)


def wait_until_ended(raw_client: RawClientFactory, path: Path) -> dict[str, Any]:
    """The status once the replay has ended, from the status notifications of a client of its own."""
    watcher = raw_client(path, HANG_GUARD_S)
    st: dict[str, Any] = watcher.call("status")
    if st["state"] != "ended":
        watcher.call("subscribe", {"topic": "status", "rate_hz": 20})
        while st["state"] != "ended":
            note = watcher.read_msg()
            if note.get("method") == "status":
                st = note["params"]
    watcher.close()
    return st


def test_replay_serve_answers_and_agrees_with_the_capture(
    raw_client: RawClientFactory, sock_path: Path, tmp_path: Path, daemons: Daemons
) -> None:
    capture = paths.bundled_capture()
    n_samples, span = capture_truth(capture)
    env = dict(os.environ, XDG_STATE_HOME=str(tmp_path / "state"), XDG_CONFIG_HOME=str(tmp_path / "cfg"))
    proc = daemons.watch(
        riftd(
            "replay",
            str(capture),
            "--speed",
            "0",
            "--serve",
            "--hold",
            "--no-render",
            "--socket",
            str(sock_path),
            env=env,
        )
    )
    c = connect(raw_client, sock_path, proc)
    assert c.call("version")["protocol"] == 1
    st = wait_until_ended(raw_client, sock_path)
    assert st["source"] == "replay" and st["samples"] == n_samples
    assert st["dropped_samples"] == 0 and st["malformed_reports"] == 0
    stats = c.call("stats")
    assert stats["frames"] == st["frames"] == frames_expected(span, 75)
    frames = c.call("frames", {"last": 5})
    assert [f["index"] for f in frames] == list(range(stats["frames"] - 5, stats["frames"]))
    pose = c.call("pose")
    assert abs(np.linalg.norm(pose["q"]) - 1) < 1e-6
    hist = c.call("pose", {"at": pose["t"] - 0.5})
    assert hist["predicted"] is False and hist["q"] != pose["q"]
    assert c.call("pose", {"at": pose["t"] + 0.02})["predicted"] is True
    assert c.call("config.set", {"tracking.prediction": "constant_acceleration"})["changed"]
    assert c.request("config.set", {"tracking.mode": "9d"})["error"]["code"] == -32602
    assert c.call("config.get", {"key": "tracking.prediction"}) == "constant_acceleration"
    assert c.call("config.get")["render"]["fps"] == 75
    assert c.call("subscribe", {"topic": "pose", "rate_hz": 100})["method"] == "pose"
    note = c.read_msg()
    assert note["method"] == "pose" and note["params"]["t"] == pose["t"]  # the replay has ended
    assert c.call("subscribe", {"topic": "status", "rate_hz": 20})["method"] == "status"
    while (note := c.read_msg()).get("method") != "status":
        pass
    assert note["params"]["state"] == "ended"
    assert c.call("unsubscribe", {"topic": "pose"})["delivered"] == 1  # an unchanged pose is not resent
    assert c.call("unsubscribe", {"topic": "status"})["delivered"] >= 1
    assert c.call("recenter")["recentered"]
    assert "rendering is off" in c.request("snapshot")["error"]["message"]
    c.close()
    out, _err = daemons.stop(proc)
    assert not sock_path.exists() and not sock_path.with_name("riftd.sock.lock").exists()
    assert f"samples {n_samples}" in out


@pytest.mark.realtime
def test_sigterm_during_realtime_replay_stops_cleanly(
    raw_client: RawClientFactory, sock_path: Path, tmp_path: Path, daemons: Daemons
) -> None:
    proc = daemons.watch(
        riftd(
            "replay",
            "--speed",
            "1",
            "--serve",
            "--no-render",
            "--socket",
            str(sock_path),
            env=dict(os.environ, XDG_CONFIG_HOME=str(tmp_path)),
        )
    )
    c = connect(raw_client, sock_path, proc)
    assert c.call("status")["state"] == "connected"
    _out, err = daemons.stop(proc)
    assert "SIGTERM: stopping" in err
    assert not sock_path.exists()


def test_two_replays_give_the_same_trace(tmp_path: Path) -> None:
    outs = []
    for i in range(2):
        trace = tmp_path / f"trace{i}.csv"
        res = subprocess.run(
            [sys.executable, "-m", "riftd", "replay", "--speed", "0", "--trace", str(trace)],
            capture_output=True,
            text=True,
            timeout=HANG_GUARD_S,
            env=dict(os.environ, XDG_CONFIG_HOME=str(tmp_path)),
        )
        assert res.returncode == 0, res.stderr[-2000:]
        outs.append(trace.read_text())
    lines = outs[0].splitlines()
    assert lines[0] == "t_device_s,qw,qx,qy,qz"
    n_samples, _ = capture_truth(paths.bundled_capture())
    assert len(lines) == n_samples + 1
    assert outs[0] == outs[1]


def test_a_damaged_capture_plays_its_readable_part_and_says_where(tmp_path: Path) -> None:
    bad = tmp_path / "truncated.pcapng"
    bad.write_bytes(paths.bundled_capture().read_bytes()[:700_000])
    res = subprocess.run(
        [sys.executable, "-m", "riftd", "replay", str(bad), "--speed", "0", "--no-render"],
        capture_output=True,
        text=True,
        timeout=HANG_GUARD_S,
        env=dict(os.environ, XDG_CONFIG_HOME=str(tmp_path)),
    )
    assert res.returncode == 1
    assert "truncated at byte offset" in res.stderr and str(bad) in res.stderr
    n = int(res.stdout.split("samples ")[1].split()[0])
    assert 0 < n < capture_truth(paths.bundled_capture())[0]
    garbage = tmp_path / "garbage.pcapng"
    garbage.write_bytes(b"garbage\n")
    res = subprocess.run(
        [sys.executable, "-m", "riftd", "replay", str(garbage), "--no-render"],
        capture_output=True,
        text=True,
        timeout=HANG_GUARD_S,
        env=dict(os.environ, XDG_CONFIG_HOME=str(tmp_path)),
    )
    assert res.returncode == 2 and "not a pcap or pcapng capture" in res.stderr
