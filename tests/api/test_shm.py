"""The shared-memory pose channel: layout and permissions, the seqlock under a concurrent writer
process (never a torn pose), what a reader does with a slot being written or corrupt, the C reader in
docs/, and PoseReader.predict against the server's predictor on a replay."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
import threading
from pathlib import Path
from typing import IO

import numpy as np
import pytest

from riftd.api import shm
from riftd.api.pose_reader import PoseChannelError, PoseReader
from riftd.cli.replies import Reply
from riftd.core import paths
from riftd.tracking.history import PoseOutOfWindow

REPO = Path(__file__).resolve().parents[2]


PoseArgs = tuple[float, tuple[float, float, float, float], tuple[float, float, float], int, int]


def _pose_of(n: int) -> PoseArgs:
    """Every field derived from n, so a reader can tell a slot mixing two poses."""
    q = (1.0, n * 1e-6, -n * 2e-6, n * 3e-6)
    return float(n), q, (n + 0.5, -n - 0.25, n * 2.0), n * 7, shm.STATUS_CONNECTED


def _consistent(p: shm.ShmPose | None) -> bool:
    assert p is not None
    t, q, w, count, status = _pose_of(int(p.t))
    return (
        p.t == t and p.q == q and p.angular_velocity == w and p.sample_count == count and p.status == status
    )


def test_segment_layout_and_permissions(tmp_path: Path) -> None:
    path = tmp_path / "rt" / "riftd.pose"
    w = shm.PoseShmWriter(path)
    try:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
        assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
        assert path.stat().st_size == shm.SEGMENT_SIZE == 64 + 16 * 128
        assert [p.name for p in path.parent.iterdir()] == ["riftd.pose"]  # no temporary left behind
        with PoseReader(path) as r:
            assert r.latest() is None and r.writer_pid == os.getpid()
            for n in range(40):  # laps the 16-slot ring
                w.publish(*_pose_of(n))
            p = r.latest()
            assert p is not None and p.index == 39 and _consistent(p)
            assert w.status()["poses"] == 40 and w.status()["layout_version"] == shm.LAYOUT_VERSION
    finally:
        w.close()
    assert not path.exists()  # unlinked, and a reader mapping it would be told:
    with pytest.raises(PoseChannelError, match="no pose segment"):
        PoseReader(path)


def test_reader_refuses_what_is_not_a_pose_segment(tmp_path: Path) -> None:
    bad = tmp_path / "x.pose"
    bad.write_bytes(b"\0" * shm.SEGMENT_SIZE)
    with pytest.raises(PoseChannelError, match="magic"):
        PoseReader(bad)
    bad.write_bytes(b"short")
    with pytest.raises(PoseChannelError, match="bytes"):
        PoseReader(bad)


def test_slot_being_written_or_corrupt_is_never_returned(tmp_path: Path) -> None:
    path = tmp_path / "riftd.pose"
    w = shm.PoseShmWriter(path)
    try:
        w.publish(*_pose_of(5))
        with PoseReader(path) as r:
            assert _consistent(r.latest())
            raw = bytearray(path.read_bytes())
            slot = shm.HEADER_SIZE  # pose 0 lives in slot 0
            with open(path, "r+b") as f:  # a writer stuck mid-slot: seq odd
                f.seek(slot)
                f.write(shm.SEQ.pack(1))
            with pytest.raises(PoseChannelError, match="no stable slot"):
                r.latest()
            assert r.retries == shm_tries() and r.torn == 0
            with open(path, "r+b") as f:  # seq complete, but one payload byte flipped: torn
                f.seek(slot)
                f.write(bytes(raw[slot : slot + 8]))
                f.seek(slot + shm.OFF_PAYLOAD + 3)
                f.write(bytes([raw[slot + shm.OFF_PAYLOAD + 3] ^ 0x40]))
            with pytest.raises(PoseChannelError):
                r.latest()
            assert r.torn == shm_tries()
    finally:
        w.close()


def shm_tries() -> int:
    from riftd.api.pose_reader import MAX_TRIES

    return MAX_TRIES


#: A writer in its own process: says "ready" once the segment exists, publishes the poses of
#: ``_pose_of`` (the same arithmetic: a pose that differed would fail ``_consistent``), then "done".
WRITER = r"""
import sys
from pathlib import Path
from riftd.api import shm
w = shm.PoseShmWriter(Path(sys.argv[1]))
print("ready", flush=True)
for k in range(int(sys.argv[2])):
    w.publish(float(k), (1.0, k * 1e-6, -k * 2e-6, k * 3e-6), (k + 0.5, -k - 0.25, k * 2.0), k * 7,
              shm.STATUS_CONNECTED)
print("done", flush=True)
w.close()
"""


@pytest.mark.realtime
def test_seqlock_never_tears_under_a_concurrent_writer(tmp_path: Path) -> None:
    path = tmp_path / "riftd.pose"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path), "300000"], stdout=subprocess.PIPE, text=True, cwd=REPO
    )
    assert proc.stdout is not None
    done = threading.Event()

    def watch(out: IO[str]) -> None:
        if out.readline() == "done\n":
            done.set()

    try:
        assert proc.stdout.readline() == "ready\n"
        threading.Thread(target=watch, args=(proc.stdout,), daemon=True).start()
        reads = inconsistent = 0
        last = -1
        with PoseReader(path) as r:
            while not done.is_set() and reads < 2_000_000:
                try:
                    p = r.latest()
                except PoseChannelError:
                    continue  # overtaken on every try (the writer far faster): no pose, never a bad one
                if p is None:
                    continue
                reads += 1
                inconsistent += not _consistent(p)
                assert p.index >= last  # never an older pose than one already seen
                last = p.index
            torn, retries = r.torn, r.retries
    finally:
        assert proc.wait(30) == 0
    assert reads > 100 and last > 0
    assert inconsistent == 0 and torn == 0
    print(f"reads {reads}, retries {retries}")


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_c_reader_in_docs_reads_the_same_pose(tmp_path: Path) -> None:
    exe = tmp_path / "pose_reader"
    subprocess.run(["cc", "-O2", "-Wall", "-o", str(exe), str(REPO / "docs" / "pose_reader.c")], check=True)
    path = tmp_path / "riftd.pose"
    w = shm.PoseShmWriter(path)
    try:
        out = subprocess.run([str(exe), str(path)], capture_output=True, text=True, timeout=10)
        assert out.returncode == 2 and "no pose yet" in out.stderr
        for n in range(21):
            w.publish(*_pose_of(n))
        out = subprocess.run([str(exe), str(path)], capture_output=True, text=True, timeout=10, check=True)
        f = out.stdout.split()
        t, q, av, count, status = _pose_of(20)
        assert float(f[0]) == t and tuple(map(float, f[1:5])) == q and tuple(map(float, f[5:8])) == av
        assert int(f[8]) == count and int(f[9]) == status
    finally:
        w.close()
    bad = tmp_path / "bad"
    bad.write_bytes(b"\0" * shm.SEGMENT_SIZE)
    assert subprocess.run([str(exe), str(bad)], capture_output=True, timeout=10).returncode == 1


def test_pose_reader_predicts_as_the_server_does(tmp_path: Path) -> None:
    from riftd.drivers.dk2.replay import ReplaySource

    from riftd.daemon.config import Config
    from riftd.daemon.pipeline import Pipeline

    config = Config.load(paths.config_file("riftd.toml"))
    pipeline = Pipeline(ReplaySource(paths.bundled_capture(), speed=0, end_s=1.5), config, realtime=False)
    writer = shm.attach(pipeline, tmp_path / "riftd.sock")
    assert writer is not None
    assert writer.path == tmp_path / "riftd.pose"
    pipeline.start()
    try:
        assert pipeline.wait(60)
        published = writer.status()  # what the server's status shows as pose_channel
        assert published["path"] == str(tmp_path / "riftd.pose") and published["poses"] == writer.count > 0
        with PoseReader(writer.path) as r:
            latest = r.latest()
            server = pipeline.pose()
            assert server is not None
            assert latest is not None and latest.t == server["t"] and list(latest.q) == server["q"]
            assert latest.status == shm.STATUS_ENDED or latest.status == shm.STATUS_CONNECTED
            assert np.linalg.norm(latest.angular_velocity) > 0  # the capture moves: a real test of h
            for h in (0.0, 0.004, 0.02, 0.1):
                mine, theirs = r.predict(latest.t + h), pipeline.pose(at=latest.t + h)
                assert mine is not None and theirs is not None
                np.testing.assert_allclose(
                    mine.q, Reply.of(theirs, "pose").numbers("q", 4), rtol=0, atol=1e-12
                )
                assert mine.t == pytest.approx(theirs["t"], abs=1e-12)
                assert mine.predicted == theirs["predicted"]
            for ask in (r.predict, lambda t: pipeline.pose(at=t)):  # beyond the clamp: both refuse
                with pytest.raises(PoseOutOfWindow):
                    ask(latest.t + 0.5)
    finally:
        pipeline.stop()
        pipeline.join(30)
    assert not writer.path.exists()  # the observer's close removed the segment
