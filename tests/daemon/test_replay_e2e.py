"""`riftd replay` end to end with the real capture reader, stream and tracker: the served API agrees
with the capture, SIGTERM stops cleanly, and replays are deterministic."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest

from riftd.core import paths
from riftd.daemon.pipeline import frames_expected

HANG_GUARD_S = 60.0


def capture_truth(path):
    """Samples and arrival span of a capture, read directly through ReplaySource at speed 0."""
    from riftd.drivers.dk2.replay import ReplaySource

    from riftd.tracking.trace import batches_from

    src = ReplaySource(path, speed=0)
    src.open()
    t = np.concatenate([b.samples["t_host_s"] for b in batches_from(src)])
    return len(t), float(t.max() - t.min())


def riftd(*args, **kw):
    return subprocess.Popen(
        [sys.executable, "-m", "riftd", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def connect(raw_client, path, proc):
    deadline = time.monotonic() + HANG_GUARD_S
    while True:
        if proc.poll() is not None:
            pytest.fail(f"riftd exited early: {proc.stderr.read()[-2000:]}")
        if path.exists():
            try:
                return raw_client(path)
            except OSError:
                pass
        if time.monotonic() > deadline:
            pytest.fail("riftd never served")
        time.sleep(0.05)


def test_replay_serve_answers_and_agrees_with_the_capture(raw_client, sock_path, tmp_path, daemons):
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
    deadline = time.monotonic() + HANG_GUARD_S
    while (st := c.call("status"))["state"] != "ended":
        assert time.monotonic() < deadline, "replay never ended"
        time.sleep(0.05)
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


def test_sigterm_during_realtime_replay_stops_cleanly(raw_client, sock_path, tmp_path, daemons):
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


def test_two_replays_give_the_same_trace(tmp_path):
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


def test_a_damaged_capture_plays_its_readable_part_and_says_where(tmp_path):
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
