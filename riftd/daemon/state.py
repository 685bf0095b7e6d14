"""What the pipeline's threads share: the state the reader loop and the frame loop write and the
view reads.

Everything here is either swapped whole (the pose snapshot, the config snapshot, the frame ring's
newest record), counted by one thread, or guarded by a short lock that is never held across I/O.
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable
from typing import TypeVar

from riftd.core.contracts import (
    BatchObserver,
    ClosingObserver,
    FrameObserver,
    FrameRecord,
    JsonObject,
    PoseObserver,
    PoseSnapshot,
    Tracker,
)
from riftd.core.logs import RateLimitedLog
from riftd.core.sensor import SampleBatch, SensorSource
from riftd.daemon.accounting import SampleAccounting
from riftd.daemon.config import Config
from riftd.daemon.frame_slots import Latch, LatchQueue, Settings, latch_pose
from riftd.daemon.priority import ThreadPriorities
from riftd.daemon.runtime_config import RuntimeConfig
from riftd.daemon.snapshots import SnapshotWriter

log = logging.getLogger("riftd.daemon.pipeline")

_T = TypeVar("_T")


class Observers:
    """The pipeline's observers, sorted by which of the four methods each implements. Each list is
    replaced whole on ``add``, so the producing threads iterate without a lock."""

    def __init__(self, faults: RateLimitedLog) -> None:
        self._faults = faults
        self.on_batch: list[Callable[[SampleBatch], None]] = []
        self.on_pose: list[Callable[[PoseSnapshot], None]] = []
        self.on_frame: list[Callable[[FrameRecord], None]] = []
        self.close: list[Callable[[], None]] = []

    def add(self, observer: object) -> None:
        if isinstance(observer, BatchObserver):
            self.on_batch = [*self.on_batch, observer.on_batch]
        if isinstance(observer, PoseObserver):
            self.on_pose = [*self.on_pose, observer.on_pose]
        if isinstance(observer, FrameObserver):
            self.on_frame = [*self.on_frame, observer.on_frame]
        if isinstance(observer, ClosingObserver):
            self.close = [*self.close, observer.close]

    def batch(self, batch: SampleBatch) -> None:
        for fn in self.on_batch:
            self._call("on_batch", fn, batch)

    def pose(self, pose: PoseSnapshot) -> None:
        for fn in self.on_pose:
            self._call("on_pose", fn, pose)

    def frame(self, record: FrameRecord) -> None:
        for fn in self.on_frame:
            self._call("on_frame", fn, record)

    def _call(self, what: str, fn: Callable[[_T], None], item: _T) -> None:
        try:
            fn(item)
        except Exception:
            self._faults(
                f"observer_{what}", f"an observer's {what} raised; the pipeline goes on", logging.ERROR
            )


class FrameHistory:
    """The frame loop's output: the newest records (a ring), counters, and the frame rate."""

    def __init__(self, ring_frames: int, clock: Callable[[], float]):
        self._ring: collections.deque[FrameRecord] = collections.deque(maxlen=ring_frames)
        self._clock = clock
        self._times: collections.deque[float] = collections.deque(maxlen=64)
        self.count = 0  # frames made
        self.rendered = 0  # frames the renderer traced (not ticked, not lost to a render process fault)
        self.rays_total = 0
        self.live_skipped = 0  # live slots passed over because the frame loop was late

    def add(self, record: FrameRecord) -> None:
        self.rays_total += record.rays_total
        self._ring.append(record)
        self.count += 1
        self.rendered += record.rendered
        self._times.append(self._clock())

    def last(self) -> FrameRecord | None:
        try:
            return self._ring[-1]
        except IndexError:
            return None

    def recent(self, n: int) -> list[FrameRecord]:
        frames = list(self._ring)
        return frames[-n:] if n > 0 else []

    def fps(self) -> float:
        w = list(self._times)
        if len(w) < 2 or w[-1] <= w[0]:
            return 0.0
        return (len(w) - 1) / (w[-1] - w[0])


class PipelineState:
    """The shared state of one pipeline (see the module docstring). ``clock``: monotonic seconds, for
    the uptime and the frame rate."""

    def __init__(self, source: SensorSource, config: Config, *, realtime: bool, clock: Callable[[], float]):
        self.source = source
        self.settings = RuntimeConfig(config)
        self.realtime = realtime
        self.clock = clock
        self.faults = RateLimitedLog(log)
        self.observers = Observers(self.faults)
        self.stop = threading.Event()  # asked to stop
        self.done = threading.Event()  # the frame loop has finished
        self.renderer_ready = threading.Event()  # the renderer was built (or failed to be)
        self.renders = False  # a renderer is built (a replay then starts its clock when it is ready)
        self.started_wall: float | None = None
        self.error: str | None = None  # why there is no data, or why the run failed
        self.tracker: Tracker | None = None  # built once the source opened
        self.reader_priority: str | None = None  # what the reader thread's priority request got
        self.frames_priority: str | None = None  # and the frame thread's (a companion: priority.py)
        #: asks for the tracking threads' priority (riftd/daemon/priority.py); None: nothing is asked
        self.priorities: ThreadPriorities | None = None
        self.host_clock_jumps = 0  # host-time discontinuities seen while latching slots
        self.accounting = SampleAccounting()
        self.latches = LatchQueue(on_overflow=self._latch_overflow)
        self.frames = FrameHistory(config["render.ring_frames"], clock)
        self.snapshots = SnapshotWriter(on_out_error=self._out_failed)
        self._pose_lock = threading.Lock()  # build-and-publish of the pose snapshot (reader, recenter)
        self._index_lock = threading.Lock()
        self._next_index = 0  # frame indices given so far: slots and free-running frames share them
        self._pose: tuple[PoseSnapshot, JsonObject] | None = None

    @property
    def config(self) -> Config:
        return self.settings.config

    def raise_priority(self, name: str, *, companion: bool = False) -> str:
        """Ask for the calling pipeline thread's priority (riftd/daemon/priority.py), only in real time: a
        replay at speed 0 runs as fast as it can and never sleeps, past any RT budget. What it got."""
        if self.priorities is None:
            return "default priority (not requested)"
        if not self.realtime:
            return "default priority (not real time: speed 0)"
        return self.priorities.raise_current(name, companion=companion)

    def request_stop(self) -> None:
        """Ask every thread to finish (returns at once)."""
        self.stop.set()
        self.latches.wake()

    def _latch_overflow(self) -> None:
        self.faults("latch_overflow", "frame thread far behind the reader: oldest latched slot dropped")

    def _out_failed(self, message: str) -> None:
        """An --out frame could not be written (a full disk): the run says so and exits non-zero."""
        if self.error is None:
            self.error = f"--out: {message} (later frames are counted in png_write_errors)"

    # ---- frame indices: they only grow, across switches between slots and free-running (fps "max")

    def claim_index(self) -> int:
        """The next frame index, for a free-running frame."""
        with self._index_lock:
            index = self._next_index
            self._next_index += 1
            return index

    def resume_index(self, k: int) -> int:
        """Where slot numbering goes on: at ``k``, or after the indices free-running frames took; the
        index returned is reserved (a free-running frame made meanwhile is numbered after it)."""
        with self._index_lock:
            k = max(k, self._next_index)
            self._next_index = k + 1
            return k

    def index_used(self, k: int) -> None:
        """Slot ``k`` was latched: a free-running frame after it gets a larger index."""
        with self._index_lock:
            self._next_index = max(self._next_index, k + 1)

    # ---- the pose snapshot

    @property
    def pose(self) -> tuple[PoseSnapshot, JsonObject] | None:
        """The newest pose and its JSON form (lock-free: swapped whole after each batch)."""
        return self._pose

    def publish_pose(self, tracker: Tracker) -> PoseSnapshot:
        """The one place a pose snapshot is built (after each batch fed, and after a recenter)."""
        acc = self.accounting
        with self._pose_lock:
            q = [float(x) for x in tracker.orientation]
            w = [float(x) for x in tracker.angular_velocity]
            snap = PoseSnapshot(
                t=float("nan") if acc.t_host_last is None else acc.t_host_last,
                t_device_s=float(tracker.t),
                q=(q[0], q[1], q[2], q[3]),
                angular_velocity=(w[0], w[1], w[2]),
                sample_count=-1 if acc.count_last is None else acc.count_last,
                status=str(self.source.state),
                fusion=tracker.fusion_state(),
            )
            self._pose = (snap, snap.to_json())
        return snap

    def latch(self, tracker: Tracker, index: int, t_slot: float, settings: Settings) -> Latch:
        """The pose for slot ``index`` at source time ``t_slot`` (``riftd.daemon.frame_slots.latch_pose``)."""
        acc = self.accounting
        return latch_pose(
            tracker,
            index,
            t_slot,
            settings,
            t_arrival=acc.t_host_last,
            samples=acc.fed,
            t_latch_host=self.source.clock(),
        )
