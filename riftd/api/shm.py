"""The shared-memory pose channel: the newest pose in a small ring of seqlocked slots (docs/api.md).

Local clients that want the pose every frame read it from memory instead of asking the socket: no
system call, no JSON, no wait on the daemon's threads. The layout is fixed and documented so that a
C or Rust reader needs nothing from riftd (docs/pose_reader.c).

The writer (:class:`PoseShmWriter`, a pipeline observer: ``on_pose``) fills slot ``n % SLOTS`` for
the n-th pose and then publishes ``n + 1`` as the header's ``write_count``. Each slot is a seqlock:
``seq`` is odd while the slot is written and ``2 (n + 1)`` once pose n is complete; a reader copies
the slot between two equal, even reads of ``seq``. Readers never block the writer, and a reader that
was overtaken mid-copy sees ``seq`` change and copies again. Each slot also carries a checksum of its
payload, which lets a reader (and ``riftd bench shm``) prove that no torn pose got through.

The segment is a file under ``$XDG_RUNTIME_DIR/riftd/`` (a tmpfs), mode 0600, created under a
temporary name and renamed into place once its header is valid, and unlinked when the writer closes
(after it marks the header closed, so readers that have it mapped learn the daemon is gone).

The channel is only served where the daemon owns it (``PoseShmWriter.error`` says why not, and
``status.pose_channel`` shows it): not in a directory other users can write unless it is sticky (they
could swap the file), not over a file another user made first. Readers check the owner of what they
mapped (riftd/api/pose_reader.py, docs/pose_reader.c), so a file planted by someone else is not believed.
"""

from __future__ import annotations

import errno
import logging
import mmap
import os
import stat
import struct
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from riftd.core.contracts import JsonObject, PipelineView, PoseSnapshot

log = logging.getLogger("riftd.api.shm")

MAGIC = 0x50544652  # b"RFTP" little-endian: riftd pose
LAYOUT_VERSION = 1
HEADER_SIZE = 64
SLOT_SIZE = 128
SLOTS = 16
SEGMENT_SIZE = HEADER_SIZE + SLOTS * SLOT_SIZE
CHECKSUM_SEED = 0x9E3779B97F4A7C15  # so that an all-zero slot does not pass its checksum
_MASK64 = (1 << 64) - 1

# Header: magic u32, version u16, header_size u16, slot_size u32, slots u32, write_count u64,
# writer_pid u32, flags u32 (bit 0: closed), then reserved bytes up to HEADER_SIZE.
HEADER = struct.Struct("<IHHIIQII")
OFF_WRITE_COUNT = 16
OFF_FLAGS = 28
FLAG_CLOSED = 1

# Slot: seq u64, then the payload: t f64, t_host f64, q[4] f64, w[3] f64, sample_count u64,
# status u32, reserved u32; then checksum u64 (sum of the payload's 11 u64 words + seed, mod 2^64).
SEQ = struct.Struct("<Q")
PAYLOAD = struct.Struct("<dd4d3dQII")
PAYLOAD_WORDS = struct.Struct("<11Q")
OFF_PAYLOAD = 8
OFF_CHECKSUM = OFF_PAYLOAD + PAYLOAD.size  # 96
assert PAYLOAD.size == PAYLOAD_WORDS.size == 88 and OFF_CHECKSUM + 8 <= SLOT_SIZE

#: status bits of a slot
STATUS_CONNECTED = 1  # the source was delivering samples
STATUS_PREDICTED = 2  # q is a prediction (never set by the daemon's writer: it publishes estimates)
STATUS_ENDED = 4  # a finite source (replay) has ended
_STATUS_BY_NAME = {"connected": STATUS_CONNECTED, "ended": STATUS_ENDED}


def checksum(payload: bytes | memoryview) -> int:
    """The slot checksum of an 88-byte payload (the same arithmetic as docs/pose_reader.c)."""
    return (sum(PAYLOAD_WORDS.unpack(payload)) + CHECKSUM_SEED) & _MASK64


def status_flags(status: str) -> int:
    """Slot status bits for a pipeline link state name (``connected``, ``ended``; others: 0)."""
    return _STATUS_BY_NAME.get(status, 0)


def segment_path(socket_path: Path) -> Path:
    """The pose segment that goes with a socket: ``riftd.sock`` -> ``riftd.pose``, same folder."""
    return Path(socket_path).with_suffix(".pose")


@dataclass(frozen=True)
class ShmPose:
    """One pose as published: device time ``t`` (s), source clock ``t_host`` at publication, ``q``
    (w, x, y, z; head to world), ``angular_velocity`` (rad/s, head frame), samples fed so far, status bits."""

    t: float
    t_host: float
    q: tuple[float, float, float, float]
    angular_velocity: tuple[float, float, float]
    sample_count: int
    status: int
    index: int  # which pose this is (0 = the first the writer published)


def describe() -> JsonObject:
    """What `status` says about the layout (docs/api.md)."""
    return {
        "layout_version": LAYOUT_VERSION,
        "size": SEGMENT_SIZE,
        "slots": SLOTS,
        "slot_size": SLOT_SIZE,
    }


class PoseShmWriter:
    """Pipeline observer publishing each new pose. ``on_pose`` runs on the reader thread and costs a
    few struct packs and slice copies (``riftd bench shm`` measures it): it never blocks. The pipeline
    calls each of ``on_batch``, ``on_pose``, ``on_frame`` and ``close``; poses are all it publishes."""

    def __init__(self, path: Path):
        """Creates the segment at ``path``; never raises for a place it cannot own: ``error`` then
        says why (one line), and the writer publishes nothing."""
        self.path = Path(path)
        self.count = 0  # poses published
        self._lock = threading.Lock()  # on_pose may be called from a second thread (recenter)
        self._closed = False
        self._inode = -1
        self._map: mmap.mmap | None = None
        self._mv: memoryview | None = None
        #: why the channel is not served (None: it is)
        self.error: str | None = None
        try:
            self._create()
        except OSError as exc:
            self.error = f"not serving the pose channel at {self.path}: {exc.strerror or exc}"
            self._closed = True

    def _refuse(self, why: str) -> None:
        raise OSError(errno.EPERM, why)

    def _check_place(self) -> None:
        """Refuse a directory others could swap the file in, and a file someone else made first."""
        d = self.path.parent
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = os.stat(d)
        if st.st_mode & 0o022 and not st.st_mode & stat.S_ISVTX:
            self._refuse(
                f"other users can write {d} (mode {stat.S_IMODE(st.st_mode):o}) and replace the file"
            )
        try:
            old = os.lstat(self.path)
        except FileNotFoundError:
            return
        if old.st_uid != os.getuid():
            self._refuse(f"{self.path} belongs to uid {old.st_uid}, not to you: another user made it first")
        if not stat.S_ISREG(old.st_mode):
            self._refuse(f"{self.path} is not a regular file")

    def _create(self) -> None:
        self._check_place()
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
        try:
            os.fchmod(fd, 0o600)  # whatever the umask
            os.ftruncate(fd, SEGMENT_SIZE)
            mapped = mmap.mmap(fd, SEGMENT_SIZE, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
            self._inode = os.fstat(fd).st_ino
        finally:
            os.close(fd)
        mv = memoryview(mapped)
        HEADER.pack_into(mv, 0, MAGIC, LAYOUT_VERSION, HEADER_SIZE, SLOT_SIZE, SLOTS, 0, os.getpid(), 0)
        try:
            os.replace(tmp, self.path)  # EPERM in a sticky directory over a file another user owns
        except OSError:
            mv.release()
            mapped.close()
            os.unlink(tmp)
            raise
        self._map, self._mv = mapped, mv

    def publish(
        self,
        t: float,
        q: Sequence[float],
        angular_velocity: Sequence[float],
        sample_count: int,
        status: int,
        t_host: float = 0.0,
    ) -> None:
        with self._lock:
            mv = self._mv
            if self._closed or mv is None:
                return
            n = self.count
            off = HEADER_SIZE + (n % SLOTS) * SLOT_SIZE
            payload = PAYLOAD.pack(
                float(t),
                float(t_host),
                float(q[0]),
                float(q[1]),
                float(q[2]),
                float(q[3]),
                float(angular_velocity[0]),
                float(angular_velocity[1]),
                float(angular_velocity[2]),
                int(sample_count) & _MASK64,
                int(status),
                0,
            )
            SEQ.pack_into(mv, off, 2 * n + 1)  # odd: being written
            mv[off + OFF_PAYLOAD : off + OFF_CHECKSUM] = payload
            SEQ.pack_into(mv, off + OFF_CHECKSUM, checksum(payload))
            SEQ.pack_into(mv, off, 2 * n + 2)  # even: pose n complete
            SEQ.pack_into(mv, OFF_WRITE_COUNT, n + 1)
            self.count = n + 1

    def on_pose(self, pose: PoseSnapshot) -> None:
        self.publish(
            pose.t_device_s,
            pose.q,
            pose.angular_velocity,
            pose.sample_count,
            status_flags(str(pose.status)),
            pose.t,
        )

    def status(self) -> JsonObject:
        """What ``status`` shows as ``pose_channel`` (with ``error`` when it is not served)."""
        if self.error is not None:
            return {"path": str(self.path), "poses": 0, "error": self.error}
        return {"path": str(self.path), "poses": self.count, **describe()}

    def close(self) -> None:
        with self._lock:
            if self._closed or self._mv is None or self._map is None:
                return
            self._closed = True
            flags = struct.unpack_from("<I", self._mv, OFF_FLAGS)[0]
            struct.pack_into("<I", self._mv, OFF_FLAGS, flags | FLAG_CLOSED)
            self._mv.release()
            self._map.close()
        try:
            if os.stat(self.path).st_ino == self._inode:  # not a newer daemon's segment at the same path
                self.path.unlink()
        except FileNotFoundError:
            pass


def attach(view: PipelineView, socket_path: Path) -> PoseShmWriter:
    """Serve the pipeline's poses in the segment that goes with ``socket_path``, as an observer of
    ``view``; the writer is returned for the server, whose ``status`` names it. A segment that cannot be
    served is logged, and ``status.pose_channel.error`` says why (the socket API still serves poses)."""
    writer = PoseShmWriter(segment_path(socket_path))
    if writer.error is not None:
        log.warning("%s", writer.error)
    else:
        view.add_observer(writer)
    return writer
