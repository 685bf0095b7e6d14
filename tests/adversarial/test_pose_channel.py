"""The shared-memory pose channel under attack: a segment another user made first (the daemon refuses
to serve there and says why in status; readers refuse to believe it), its mode, a reader that stays
mapped while the daemon restarts or dies, a truncated or planted file. Each case is one clear error,
never a stale or forged pose without a flag; nothing here waits on the clock."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from riftd.api import shm
from riftd.api.pose_reader import PoseChannelError, PoseReader
from riftd.api.server import Server

from .conftest import HANG_GUARD_S, MakeRaw, StandInPipeline

REPO = Path(__file__).resolve().parents[2]
POSE = (1.0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 7, shm.STATUS_CONNECTED)
OTHER_UID = 4242  # "another user": os.getuid is patched to a uid that owns nothing here


def _as_another_users_file(path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Make ``path`` another user's: as root, chown it away; otherwise pretend to be someone else."""
    if os.getuid() == 0:
        os.chown(path, 5555, 5555)
    monkeypatch.setattr(os, "getuid", lambda: OTHER_UID)


def _forged(path: Path, mode: int = 0o600) -> None:
    """A valid-looking segment holding a pose of someone else's choosing."""
    w = shm.PoseShmWriter(path)
    assert w.error is None
    w.publish(99.0, (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1, shm.STATUS_CONNECTED)
    # leave it open (not closed), as a planted file would be; the mapping goes with the object
    os.chmod(path, mode)


def test_the_channel_file_is_mode_0600_whatever_the_umask(tmp_path: Path) -> None:
    old = os.umask(0)
    try:
        w = shm.PoseShmWriter(tmp_path / "riftd.pose")
    finally:
        os.umask(old)
    try:
        assert w.error is None
        assert stat.S_IMODE(os.stat(w.path).st_mode) == 0o600
    finally:
        w.close()


def test_a_segment_another_user_made_first_is_refused_and_status_says_why(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, raw: MakeRaw
) -> None:
    run = tmp_path / "shared"
    run.mkdir()
    os.chmod(run, 0o1777)  # a shared, sticky directory (--insecure-socket-dir)
    planted = run / "riftd.pose"
    _forged(planted)
    _as_another_users_file(planted, monkeypatch)
    pipeline = StandInPipeline()
    writer = shm.attach(pipeline, run / "riftd.sock")
    assert writer.error is not None and "another user made it first" in writer.error
    assert writer not in pipeline.observers  # nothing published into a file someone else owns
    with pytest.raises(PoseChannelError, match="not to you"):
        PoseReader(planted)  # the user's reader does not believe it either
    monkeypatch.undo()
    sock = tmp_path / "private" / "riftd.sock"
    srv = Server(pipeline, sock, pose_channel=writer)
    srv.start()
    try:
        st = raw(sock, timeout=HANG_GUARD_S).request("status")["result"]
        assert isinstance(st, dict)
        channel = st["pose_channel"]
        assert isinstance(channel, dict) and "another user made it first" in str(channel["error"])
    finally:
        srv.stop()


def test_a_directory_others_can_write_without_the_sticky_bit_is_refused(tmp_path: Path) -> None:
    run = tmp_path / "open"
    run.mkdir()
    os.chmod(run, 0o777)
    w = shm.PoseShmWriter(run / "riftd.pose")
    assert w.error is not None and "other users can write" in w.error
    assert not (run / "riftd.pose").exists()
    w.publish(*POSE)  # a refused writer publishes nothing, and does not fail
    assert w.status()["poses"] == 0


def test_a_reader_refuses_a_segment_others_can_write(tmp_path: Path) -> None:
    _forged(tmp_path / "riftd.pose", mode=0o666)
    with pytest.raises(PoseChannelError, match="other users can write it"):
        PoseReader(tmp_path / "riftd.pose")


def test_a_reader_mapped_across_a_restart_sees_no_writer_then_the_new_ring(tmp_path: Path) -> None:
    path = tmp_path / "riftd.pose"
    first = shm.PoseShmWriter(path)
    first.publish(*POSE)
    reader = PoseReader(path)
    p = reader.latest()
    assert p is not None and p.t == 1.0
    first.close()  # the daemon stops
    with pytest.raises(PoseChannelError, match="no writer"):
        reader.latest()  # never the old daemon's last pose
    second = shm.PoseShmWriter(path)  # the daemon starts again
    try:
        with pytest.raises(PoseChannelError, match="no writer"):
            reader.latest()  # still mapped to the old segment: still no writer
        second.publish(2.0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1, shm.STATUS_CONNECTED)
        with PoseReader(path) as fresh:
            q = fresh.latest()
            assert q is not None and q.t == 2.0 and q.index == 0
    finally:
        second.close()
        reader.close()


def test_a_writer_killed_without_closing_is_no_writer(tmp_path: Path) -> None:
    """A daemon killed (SIGKILL) never sets the closed flag: its pid is looked at instead."""
    path = tmp_path / "riftd.pose"
    w = shm.PoseShmWriter(path)
    w.publish(*POSE)
    early = PoseReader(path)  # mapped while the writer lives
    assert early.latest() is not None
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait(HANG_GUARD_S)
    with open(path, "r+b") as f:  # the header as the killed daemon left it, with its pid
        f.seek(24)
        f.write(dead.pid.to_bytes(4, "little"))
    early.writer_pid = dead.pid  # as if the one that wrote it had been that process all along
    try:
        with PoseReader(path) as r, pytest.raises(PoseChannelError, match="is gone"):
            r.latest()  # a fresh reader: on its first read
        with pytest.raises(PoseChannelError, match="is gone"):
            early.latest()  # a reader already reading: as soon as no new pose comes
    finally:
        early.close()
        w.close()


@pytest.mark.parametrize("size", [0, 63, shm.SEGMENT_SIZE - 1])
def test_a_truncated_segment_is_refused(tmp_path: Path, size: int) -> None:
    path = tmp_path / "riftd.pose"
    _forged(path)
    os.truncate(path, size)
    with pytest.raises(PoseChannelError, match=f"{size} bytes, a pose segment has"):
        PoseReader(path)


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_the_c_reader_refuses_planted_and_closed_segments(tmp_path: Path) -> None:
    exe = tmp_path / "pose_reader"
    subprocess.run(["cc", "-O2", "-Wall", "-o", str(exe), str(REPO / "docs" / "pose_reader.c")], check=True)
    open_to_all = tmp_path / "open.pose"
    _forged(open_to_all, mode=0o666)
    r = subprocess.run([str(exe), str(open_to_all)], capture_output=True, text=True, timeout=HANG_GUARD_S)
    assert r.returncode == 1 and "refusing" in r.stderr
    closed = tmp_path / "closed.pose"
    w = shm.PoseShmWriter(closed)
    w.publish(*POSE)
    shutil.copy(closed, tmp_path / "copy.pose")
    w.close()
    with open(tmp_path / "copy.pose", "r+b") as f:
        f.seek(shm.OFF_FLAGS)
        f.write(shm.FLAG_CLOSED.to_bytes(4, "little"))
    os.chmod(tmp_path / "copy.pose", 0o600)
    r = subprocess.run([str(exe), str(tmp_path / "copy.pose")], capture_output=True, text=True, timeout=10)
    assert r.returncode == 4 and "no writer" in r.stderr
    if os.getuid() == 0:  # as root a file another user owns can be made: the owner check refuses it
        os.chown(tmp_path / "copy.pose", 5555, 5555)
        r = subprocess.run(
            [str(exe), str(tmp_path / "copy.pose")], capture_output=True, text=True, timeout=10
        )
        assert r.returncode == 1 and "refusing" in r.stderr


def test_a_reader_never_goes_back_to_an_older_pose_after_a_lapped_slot(tmp_path: Path) -> None:
    """The writer fills a slot before it publishes write_count: a reader can find its slot already
    holding a newer pose (lapped), and return it; the next read, at the older write_count, must not
    hand back an older pose than that one."""
    path = tmp_path / "riftd.pose"
    w = shm.PoseShmWriter(path)
    for k in range(shm.SLOTS + 1):  # pose 16 is in slot 0
        w.publish(float(k), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), k, shm.STATUS_CONNECTED)

    def write_count(n: int) -> None:
        with open(path, "r+b") as f:
            f.seek(shm.OFF_WRITE_COUNT)
            f.write(n.to_bytes(8, "little"))

    try:
        with PoseReader(path) as r:
            write_count(1)  # as read just before the writer lapped slot 0
            first = r.latest()
            assert first is not None and first.index == shm.SLOTS and first.t == float(shm.SLOTS)
            write_count(shm.SLOTS)  # the newest complete by write_count: pose 15, older than the one seen
            again = r.latest()
            assert again is not None and again.index == shm.SLOTS
    finally:
        w.close()
