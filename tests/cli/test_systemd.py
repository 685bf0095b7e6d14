"""Socket activation as systemd does it (listening socket on fd 3, LISTEN_FDS/LISTEN_PID) and the
Type=notify handshake (READY=1 on NOTIFY_SOCKET); the units parse as the expected sections."""

from __future__ import annotations

import configparser
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from riftd.core import paths
from tests.support.daemon import Daemons, RawClient

HANG_GUARD_S = 60.0


@pytest.mark.realtime
def test_socket_activation_and_ready_notification(
    raw_client: Callable[[Path], RawClient], sock_path: Path, tmp_path: Path, daemons: Daemons
) -> None:
    sock_path.parent.mkdir(mode=0o700)
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(sock_path))
    listener.listen(8)
    notify_path = sock_path.parent / "notify"
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(notify_path))
    notify.settimeout(HANG_GUARD_S)
    fd = listener.fileno()
    env = dict(os.environ, LISTEN_FDS="1", NOTIFY_SOCKET=str(notify_path), XDG_CONFIG_HOME=str(tmp_path))
    env.pop("LISTEN_PID", None)
    # sh puts its own pid (kept by exec) into LISTEN_PID, as systemd does for the service process
    cmd = f'export LISTEN_PID=$$; exec "{sys.executable}" -m riftd run --no-render'
    proc = daemons.watch(
        subprocess.Popen(
            ["sh", "-c", cmd],
            env=env,
            pass_fds=(fd, 3),
            preexec_fn=lambda: os.dup2(fd, 3),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
    )
    listener.close()  # the daemon holds it now
    try:
        msg = notify.recv(4096).decode()
        assert "READY=1" in msg
        c = raw_client(sock_path)
        st = c.call("status")
        assert st["socket"] == "systemd" and st["source"] == "hid"
        c.close()
        daemons.stop(proc)
    finally:
        notify.close()
    assert sock_path.exists(), "a systemd-owned socket must be left to systemd (RemoveOnStop=)"


def test_units_are_user_units_with_socket_activation() -> None:
    sock = configparser.ConfigParser(strict=False, interpolation=None)
    sock.read(paths.config_file("systemd/riftd.socket"))
    assert sock["Socket"]["ListenStream"] == "%t/riftd/riftd.sock"
    assert sock["Socket"]["SocketMode"] == "0600" and sock["Unit"]["ConditionUser"] == "!root"
    svc = configparser.ConfigParser(strict=False, interpolation=None)
    svc.read(paths.config_file("systemd/riftd.service"))
    assert svc["Service"]["Type"] == "notify" and "riftd run" in svc["Service"]["ExecStart"]
    assert svc["Unit"]["Requires"] == "riftd.socket"
    # real-time priority for the tracking threads without root, bounded (docs/realtime.md); no Nice=,
    # which would apply to the renderer too and which a user manager may not set below 0
    assert svc["Service"]["LimitRTPRIO"] == "10" and svc["Service"]["LimitRTTIME"] == "200ms"
    assert svc["Service"]["LimitNICE"] == "-5" and "Nice" not in svc["Service"]


def test_second_signal_exits_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """First SIGTERM asks for a clean stop; a second one removes the socket and exits immediately."""
    from riftd.cli import service

    calls: list[str] = []

    def fake_exit(code: int) -> None:
        raise SystemExit(code)

    monkeypatch.setattr(os, "_exit", fake_exit)  # the os module service.py calls
    stop = service.StopSignals(on_second=lambda: calls.append("socket removed"))
    stop._handle(signal.SIGTERM, None)
    assert stop.event.is_set() and not calls
    try:
        stop._handle(signal.SIGTERM, None)
    except SystemExit as exc:
        assert exc.code == 128 + signal.SIGTERM
    else:
        raise AssertionError("second signal did not exit")
    assert calls == ["socket removed"]
