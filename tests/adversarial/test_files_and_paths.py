"""Planted files and paths: the socket's lock and directory, the snapshot directory, scene files
that are not files, and a server that is not ours."""

from __future__ import annotations

import os
import shutil
import socket
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from riftd.api.client import Client
from riftd.api.server import Server
from riftd.api.unix_socket import ServerError, SocketPath
from riftd.core import paths
from riftd.core.contracts import JsonObject
from riftd.daemon import render_process
from riftd.daemon.render_process import RaycastRenderer

from .conftest import HANG_GUARD_S, MakeRaw, Serve, StandInPipeline, bundled_config


def _private(tmp_path: Path, name: str) -> Path:
    d = tmp_path / name
    d.mkdir(mode=0o700)
    return d


def test_planted_lock_symlink_is_refused_and_its_target_untouched(tmp_path: Path) -> None:
    d = _private(tmp_path, "run")
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    (d / "riftd.sock.lock").symlink_to(victim)
    with pytest.raises(ServerError, match="symbolic link"):
        SocketPath(d / "riftd.sock").bind()
    assert victim.read_text() == "precious\n"


def test_lock_symlink_is_named_even_where_opening_it_is_denied(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """In a sticky directory the kernel (fs.protected_symlinks) can answer EACCES before O_NOFOLLOW's
    ELOOP: the link is looked at first, so the refusal names it, not "Permission denied"."""
    d = _private(tmp_path, "run")
    (d / "riftd.sock.lock").symlink_to(tmp_path / "unreadable")
    real_open = os.open

    def denied(path: str | os.PathLike[str], flags: int, mode: int = 0o777) -> int:
        if str(path).endswith(".lock"):
            raise PermissionError(13, "Permission denied")
        return real_open(path, flags, mode)

    monkeypatch.setattr(os, "open", denied)
    with pytest.raises(ServerError, match="is a symbolic link; refusing to open it"):
        SocketPath(d / "riftd.sock").bind()


def test_planted_lock_hardlink_or_fifo_is_refused(tmp_path: Path) -> None:
    d = _private(tmp_path, "run")
    victim = d / "victim.txt"
    victim.write_text("precious\n")
    os.link(victim, d / "riftd.sock.lock")
    with pytest.raises(ServerError, match="hard links"):
        SocketPath(d / "riftd.sock").bind()
    assert victim.read_text() == "precious\n"
    (d / "riftd.sock.lock").unlink()
    os.mkfifo(d / "riftd.sock.lock")
    with pytest.raises(ServerError, match="not a regular file"):
        SocketPath(d / "riftd.sock").bind()


def test_planted_runtime_dir_symlink_is_refused_and_the_victim_keeps_its_mode(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    xdg = _private(tmp_path, "xdg")
    victim = tmp_path / "victim_dir"
    victim.mkdir(mode=0o755)
    os.chmod(victim, 0o755)
    (xdg / "riftd").symlink_to(victim)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(xdg))
    assert paths.runtime_dir() == xdg / "riftd"
    with pytest.raises(ServerError, match="symbolic link"):
        SocketPath(paths.default_socket()).bind()
    assert stat.S_IMODE(victim.stat().st_mode) == 0o755
    assert not (victim / "riftd.sock").exists()


def test_runtime_dir_of_another_user_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    if os.getuid() != 0:
        pytest.skip("needs root to make a directory owned by another uid")
    xdg = _private(tmp_path, "xdg")
    (xdg / "riftd").mkdir(mode=0o700)
    os.chown(xdg / "riftd", 65534, 65534)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(xdg))
    with pytest.raises(ServerError, match="uid 65534"):
        SocketPath(paths.default_socket()).bind()


def test_socket_dir_writable_by_others_needs_the_explicit_flag(tmp_path: Path) -> None:
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o1777)
    with pytest.raises(ServerError, match="insecure-socket-dir"):
        SocketPath(shared / "riftd.sock").bind()
    sp = SocketPath(shared / "riftd.sock", insecure=True)
    sock = sp.bind()
    sock.close()
    sp.release()
    assert stat.S_IMODE(shared.stat().st_mode) == 0o1777  # not ours to change


def test_our_runtime_dir_is_tightened_to_0700(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    xdg = _private(tmp_path, "xdg")
    (xdg / "riftd").mkdir()
    os.chmod(xdg / "riftd", 0o777)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(xdg))
    sp = SocketPath(paths.default_socket())
    sp.bind().close()
    sp.release()
    assert stat.S_IMODE((xdg / "riftd").stat().st_mode) == 0o700


_AS_NOBODY = """
import os, socket, sys
os.setgid(65534)
os.setuid(65534)  # before listen(): SO_PEERCRED reports the uid of whoever called listen()
s = socket.socket(socket.AF_UNIX)
s.bind(sys.argv[1])
s.listen(4)
s.settimeout(60)
print("listening", flush=True)
c, _ = s.accept()
c.sendall(b'{"jsonrpc":"2.0","id":1,"result":{"q":[0,0,0,1]}}\\n')
"""


def test_client_refuses_a_server_that_is_not_the_user_or_root(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    if os.getuid() == 0:  # a real other user's server, in a directory both can reach
        d = Path(tempfile.mkdtemp(prefix="riftd-foreign-"))
        os.chmod(d, 0o777)
        path = d / "other.sock"
        proc = subprocess.Popen(  # root, then uid 65534
            [sys.executable, "-c", _AS_NOBODY, str(path)], stdout=subprocess.PIPE, text=True
        )
        try:
            assert proc.stdout is not None and proc.stdout.readline() == "listening\n"
            with pytest.raises(ConnectionError, match="uid 65534"):
                Client(path)
        finally:
            proc.kill()
            proc.wait(HANG_GUARD_S)
            shutil.rmtree(d, ignore_errors=True)
    else:  # a server of our own uid, seen by a client that believes it is someone else
        path = tmp_path / "other.sock"
        lsock = socket.socket(socket.AF_UNIX)
        lsock.bind(str(path))
        lsock.listen(4)
        monkeypatch.setattr("riftd.api.client.os.getuid", lambda: os.geteuid() + 12345)
        with pytest.raises(ConnectionError, match="not as you"):
            Client(path)
        lsock.close()


# ----------------------------------------------------------------------------- snapshots


@pytest.mark.parametrize(
    "params", [{"path": "/tmp/x.png"}, {"name": "../x.png"}, {"name": "a/b.png"}, {"name": ".png"}]
)
def test_snapshot_takes_a_name_in_its_directory_never_a_path(
    served: Serve, raw: MakeRaw, params: JsonObject
) -> None:
    _, path, pipe = served()
    err = raw(path).request("snapshot", params)["error"]
    assert isinstance(err, dict) and err["code"] == -32602
    assert pipe.snapshots == []


def test_snapshot_goes_into_the_fixed_directory(served: Serve, raw: MakeRaw, tmp_path: Path) -> None:
    _, path, _ = served()
    res = raw(path).request("snapshot", {"name": "view.png"})["result"]
    assert isinstance(res, dict) and res["path"] == str(tmp_path / "snaps" / "view.png")
    assert stat.S_IMODE((tmp_path / "snaps").stat().st_mode) == 0o700


def test_snapshot_directory_symlink_is_refused(tmp_path: Path, raw: MakeRaw) -> None:
    victim = tmp_path / "victim"
    victim.mkdir()
    (tmp_path / "snaps").symlink_to(victim)
    srv = Server(StandInPipeline(), tmp_path / "run" / "s.sock", snapshot_dir=tmp_path / "snaps")
    srv.start()
    try:
        err = raw(tmp_path / "run" / "s.sock").request("snapshot", {})["error"]
        assert isinstance(err, dict) and err["code"] == -32000 and "symbolic link" in str(err["message"])
    finally:
        srv.stop()


# ----------------------------------------------------------------------------- scene files


def test_scene_fifo_is_refused_without_blocking(tmp_path: Path) -> None:
    fifo = tmp_path / "scene.toml"
    os.mkfifo(fifo)
    with pytest.raises(Exception, match="FIFO"):  # ConfigError naming render.scene
        RaycastRenderer.check_scene(str(fifo), bundled_config())


def test_scene_device_and_oversize_and_symlink_are_refused(tmp_path: Path) -> None:
    with pytest.raises(Exception, match="character device"):
        RaycastRenderer.check_scene("/dev/zero", bundled_config())
    big = tmp_path / "big.toml"
    with open(big, "wb") as f:
        f.truncate(getattr(render_process, "SCENE_MAX_BYTES", 1 << 20) + 1)  # sparse: no disk used
    with pytest.raises(Exception, match="over the limit"):
        RaycastRenderer.check_scene(str(big), bundled_config())
    link = tmp_path / "link.toml"
    link.symlink_to(paths.scene_file("spheres"))
    with pytest.raises(Exception, match="symbolic link"):
        RaycastRenderer.check_scene(str(link), bundled_config())
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"\xff\xfe not utf-8")
    with pytest.raises(Exception, match="UTF-8"):
        RaycastRenderer.check_scene(str(bad), bundled_config())
    RaycastRenderer.check_scene("spheres", bundled_config())  # a bundled scene still loads


def test_config_set_scene_fifo_does_not_block_the_api(served: Serve, raw: MakeRaw, tmp_path: Path) -> None:
    fifo = tmp_path / "scene.toml"
    os.mkfifo(fifo)
    _, path, _ = served(pipeline=StandInPipeline(render_check=RaycastRenderer.check_scene))
    c = raw(path, timeout=HANG_GUARD_S)
    err = c.request("config.set", {"render.scene": str(fifo)})["error"]
    assert isinstance(err, dict) and err["code"] == -32602 and "FIFO" in str(err["message"])
    version = c.request("version")["result"]
    assert isinstance(version, dict) and version["protocol"] == 1


# ----------------------------------------------------------------------------- configs and scenes


def _toml_cases(tmp_path: Path) -> dict[str, Path]:
    cases = {
        "config-400-digits": "[render]\nfps = 1" + "0" * 400 + "\n",
        "config-deep": "[render]\ngaze = " + "[" * 3000 + "]" * 3000 + "\n",
        "config-not-utf8": "\udcff[render]\n",
    }
    out = {}
    for name, text in cases.items():
        p = tmp_path / f"{name}.toml"
        p.write_bytes(text.encode("utf-8", "surrogateescape"))
        out[name] = p
    return out


@pytest.mark.parametrize("case", ["config-400-digits", "config-deep", "config-not-utf8"])
def test_hostile_config_files_get_a_named_error(tmp_path: Path, case: str) -> None:
    from riftd.core.errors import ConfigError
    from riftd.daemon.config import Config

    path = _toml_cases(tmp_path)[case]
    with pytest.raises(ConfigError) as info:
        Config.load(path, user_file=Path("/nonexistent/riftd.toml"))
    assert path.name in str(info.value)


@pytest.mark.parametrize(
    "text",
    [
        "[[spheres]]\ncenter = [0, 1" + "0" * 400 + ", -3]\nradius = 1\n",
        'name = "x"\n[[spheres]]\ncenter = ' + "[" * 3000 + "]" * 3000 + "\n",
    ],
    ids=["scene-400-digits", "scene-deep"],
)
def test_hostile_scene_files_get_a_named_error(tmp_path: Path, text: str) -> None:
    from riftd.core.errors import ConfigError

    path = tmp_path / "hostile.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        RaycastRenderer.check_scene(str(path), bundled_config())
    assert "hostile.toml" in str(info.value)


def test_snapshot_png_replaces_a_planted_link_instead_of_writing_through_it(tmp_path: Path) -> None:
    import numpy as np

    from riftd.daemon.snapshots import write_png

    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    snaps = _private(tmp_path, "snaps")
    (snaps / "view.png").symlink_to(victim)
    assert write_png(np.zeros((8, 8, 3), np.uint8), snaps / "view.png", None) is None
    assert victim.read_text() == "precious\n"
    assert not (snaps / "view.png").is_symlink() and (snaps / "view.png").read_bytes()[:4] == b"\x89PNG"
