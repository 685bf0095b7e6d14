"""``PoseReader``: the shared-memory pose channel from Python (layout: docs/api.md, riftd/api/shm.py).

Maps the daemon's pose segment read-only; ``latest()`` copies the newest complete slot under its
seqlock, ``predict(t)`` extrapolates it with the same constant-angular-velocity predictor as the
socket's ``pose {"at": t}`` (riftd/tracking/prediction.py).

What is mapped is checked on the descriptor first, as ``Client`` checks the socket's peer: a regular
file of the user's own (or root's), writable by no one else, so a segment another user planted in a
shared directory is refused, not read. A reader never returns a pose of a writer that is gone without
saying so: ``latest`` raises once the daemon closed the segment (a stop or restart: open the path
again for the new ring), and when no new pose has come since the last call it checks (on the first
such call, then every WRITER_CHECK_EVERY-th) that the writer process still lives (a daemon killed
without closing).
"""

from __future__ import annotations

import mmap
import os
import stat
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from riftd.api import shm
from riftd.core import paths
from riftd.tracking import prediction
from riftd.tracking.history import PoseOutOfWindow

#: Copies of one slot tried before ``latest`` gives up (only a writer lapping the ring on every try).
MAX_TRIES = 64
#: While no new pose comes, the writer's pid is looked at on the first such read and every this many
#: after (one kill(pid, 0) system call), so a reader polling faster than poses come stays cheap.
WRITER_CHECK_EVERY = 64


class PoseChannelError(RuntimeError):
    """The segment is missing, not a riftd pose segment, of another layout version, or closed."""


@dataclass(frozen=True)
class PredictedPose:
    """As the socket's ``pose`` result: ``t`` the time the pose holds for (device s), ``predicted``
    true when extrapolated past the newest sample."""

    t: float
    q: tuple[float, float, float, float]
    angular_velocity: tuple[float, float, float]
    predicted: bool


class PoseReader:
    """Read-only view of a pose segment. Not thread-safe (keep one per thread); cheap to create."""

    def __init__(self, path: str | Path | None = None):
        self.path = Path(path) if path else shm.segment_path(paths.default_socket())
        try:
            fd = os.open(self.path, os.O_RDONLY | os.O_NOFOLLOW)
        except OSError as exc:
            raise PoseChannelError(
                f"no pose segment at {self.path}: {exc.strerror or exc} (is riftd serving?)"
            ) from None
        try:
            st = os.fstat(fd)
            _check_owner(self.path, st)
            size = st.st_size
            if size < shm.SEGMENT_SIZE:
                raise PoseChannelError(f"{self.path}: {size} bytes, a pose segment has {shm.SEGMENT_SIZE}")
            self._map = mmap.mmap(fd, shm.SEGMENT_SIZE, mmap.MAP_SHARED, mmap.PROT_READ)
        finally:
            os.close(fd)
        self._mv = memoryview(self._map)
        magic, version, header_size, slot_size, slots, _, pid, _ = shm.HEADER.unpack_from(self._mv, 0)
        if magic != shm.MAGIC:
            self.close()
            raise PoseChannelError(f"{self.path}: not a riftd pose segment (magic {magic:#x})")
        if (version, header_size, slot_size, slots) != (
            shm.LAYOUT_VERSION,
            shm.HEADER_SIZE,
            shm.SLOT_SIZE,
            shm.SLOTS,
        ):
            self.close()
            raise PoseChannelError(
                f"{self.path}: layout version {version} ({slots} slots of {slot_size} bytes); this reader "
                f"knows version {shm.LAYOUT_VERSION}"
            )
        self.writer_pid = pid
        self._last_count = -1  # write_count at the last latest(): unchanged -> is the writer alive?
        self._unchanged = 0  # reads in a row that found no new pose
        self._last_pose: shm.ShmPose | None = None  # the newest pose returned: never one older than it
        self.retries = 0  # slot copies repeated because the writer was in that slot
        self.torn = 0  # copies whose seqlock held but whose checksum did not (never expected)

    @property
    def closed_by_writer(self) -> bool:
        return bool(int.from_bytes(self._mv[shm.OFF_FLAGS : shm.OFF_FLAGS + 4], "little") & shm.FLAG_CLOSED)

    def latest(self) -> shm.ShmPose | None:
        """The newest complete pose, None before the first. Raises PoseChannelError if the writer
        closed the segment or kept overwriting the slot for MAX_TRIES copies."""
        mv = self._mv
        if self.closed_by_writer:
            raise PoseChannelError(
                f"{self.path}: no writer: the daemon closed the pose channel (stopped or restarted; "
                "open it again)"
            )
        count = shm.SEQ.unpack_from(mv, shm.OFF_WRITE_COUNT)[0]
        if count == self._last_count:  # no new pose since the last read: is the writer still there?
            if self._unchanged % WRITER_CHECK_EVERY == 0:
                self._check_writer()
            self._unchanged += 1
        else:
            if self._last_count < 0:
                self._check_writer()
            self._unchanged = 0
        self._last_count = count
        for _ in range(MAX_TRIES):
            n = shm.SEQ.unpack_from(mv, shm.OFF_WRITE_COUNT)[0]
            if n == 0:
                return None
            off = shm.HEADER_SIZE + ((n - 1) % shm.SLOTS) * shm.SLOT_SIZE
            seq0 = shm.SEQ.unpack_from(mv, off)[0]
            raw = bytes(mv[off + shm.OFF_PAYLOAD : off + shm.OFF_CHECKSUM + 8])
            seq1 = shm.SEQ.unpack_from(mv, off)[0]
            if seq0 != seq1 or seq0 & 1 or seq0 < 2 * n:
                self.retries += 1  # being written, or already holds a newer pose than n: read again
                continue
            payload = raw[:-8]
            if shm.SEQ.unpack_from(raw, len(raw) - 8)[0] != shm.checksum(payload):
                self.torn += 1
                continue
            index = seq0 // 2 - 1
            last = self._last_pose
            if last is not None and index < last.index:
                # An earlier copy found its slot already lapped by a newer pose than write_count said
                # (the writer publishes write_count after the slot): that pose is still the newest seen.
                return last
            t, t_host, qw, qx, qy, qz, wx, wy, wz, count, status, _ = shm.PAYLOAD.unpack(payload)
            self._last_pose = shm.ShmPose(t, t_host, (qw, qx, qy, qz), (wx, wy, wz), count, status, index)
            return self._last_pose
        raise PoseChannelError(f"{self.path}: no stable slot after {MAX_TRIES} copies")

    def _check_writer(self) -> None:
        """PoseChannelError when the process that wrote the segment is gone (killed, never closed)."""
        try:
            os.kill(self.writer_pid, 0)  # signal 0: only asks whether the process exists
        except (ProcessLookupError, PermissionError):  # gone, or its pid now another user's process
            raise PoseChannelError(
                f"{self.path}: no writer: the daemon (pid {self.writer_pid}) is gone; its last pose is stale"
            ) from None
        except (OSError, OverflowError):
            pass  # a pid the kernel cannot look up (another pid namespace): the closed flag still holds

    def predict(self, t: float) -> PredictedPose | None:
        """The pose at device time ``t`` from the newest slot: constant angular velocity over the
        horizon ``t - latest.t``, as the server predicts a future ``at``; past the 0.1 s clamp it raises
        PoseOutOfWindow, as the server does. For a ``t`` before the newest sample this gives the newest
        pose (the server interpolates its history there)."""
        p = self.latest()
        if p is None:
            return None
        if float(t) > p.t + prediction.MAX_HORIZON_S:  # as the server: no pose from beyond the clamp
            raise PoseOutOfWindow(float(t), p.t, p.t, prediction.MAX_HORIZON_S)
        q = np.asarray(p.q, dtype=np.float64)
        w = np.asarray(p.angular_velocity, dtype=np.float64)
        h = float(prediction.clamp_horizon(float(t) - p.t))
        qp = prediction.predict(q, w, h) if h > 0 else q
        return PredictedPose(
            p.t + h, (float(qp[0]), float(qp[1]), float(qp[2]), float(qp[3])), p.angular_velocity, h > 0
        )

    def close(self) -> None:
        self._mv.release()
        self._map.close()

    def __enter__(self) -> PoseReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _check_owner(path: Path, st: os.stat_result) -> None:
    """Refuse a segment that is not a regular file of this user (or root), or that others can write:
    in a shared directory another user could have made it first, with poses of their choosing."""
    uid = os.getuid()
    if not stat.S_ISREG(st.st_mode):
        raise PoseChannelError(f"{path}: not a regular file; refusing to read poses from it")
    if st.st_uid not in (uid, 0):
        raise PoseChannelError(
            f"{path} belongs to uid {st.st_uid}, not to you (uid {uid}) or root; refusing poses another "
            "user could forge"
        )
    if st.st_mode & 0o022:
        raise PoseChannelError(
            f"{path} is mode {stat.S_IMODE(st.st_mode):o}: other users can write it; refusing its poses"
        )
