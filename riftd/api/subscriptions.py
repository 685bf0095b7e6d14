"""Subscriptions: the topics, the pacing of each subscriber, and the notifications they get.

Poses are driven by the poses themselves: the pipeline's ``on_pose`` (on the reader thread) wakes the
event loop, which sends the newest pose to every subscriber whose token bucket (``POSE_BURST`` deep,
refilled at its ``rate_hz``) holds a token, and retries when the first held-back one gets its next.
Frames, status and imu go out on one timer, rescheduled for the earliest subscription due. Each message
is built and serialised once for every subscriber it goes to. A subscriber whose socket is full keeps
only the newest message per topic (:class:`Subscriber`), so none can make the daemon's memory grow.

The imu topic batches: the pipeline's ``on_batch`` (reader thread) appends each batch's samples, as
they are fed to the tracker, to one shared ring of the newest ``IMU_RING`` samples (kept only while
someone subscribes). Each tick sends a subscriber the samples after the last it was sent (at most
IMU_MAX_MESSAGE), in one notification; a subscriber whose last imu message is still unsent gets none, and the samples the ring
overwrites before it is ready again are counted in its ``missed``. So a slow client costs one pending
message of at most IMU_MAX_MESSAGE samples, and delivered + missed is every sample since it subscribed.

All timing comes from a :class:`Scheduler` (the server's event loop), so the pacing is testable on
a virtual clock.
"""

from __future__ import annotations

import collections
import math
import threading
from collections.abc import Callable
from typing import Protocol

import numpy as np

from riftd.api.rpc import dumps
from riftd.core.contracts import FusionState, JsonObject, PoseSnapshot
from riftd.core.sensor import Records, SampleBatch

__all__ = [
    "DEFAULT_RATE_HZ",
    "IMU_MAX_MESSAGE",
    "IMU_RING",
    "MAX_RATE_HZ",
    "POSE_BURST",
    "TOPICS",
    "Scheduler",
    "Subscriber",
    "Subscription",
    "Subscriptions",
    "TopicSource",
]

TOPICS = {"pose": "pose", "frames": "frame", "status": "status", "imu": "imu"}  # topic -> method
DEFAULT_RATE_HZ = {"pose": 60.0, "frames": 75.0, "status": 1.0, "imu": 50.0}
#: The imu topic's ring: the newest samples kept for its subscribers (2 s at the DK2's 1000 Hz), the
#: most one notification carries and the longest a subscriber may lag before it misses samples.
IMU_RING = 2000
#: The most samples one imu notification carries: about 10 ms to build on a loaded 2-core machine, so a
#: subscriber catching up never holds the loop (and the other clients) long. A subscriber gets this
#: many per tick until it has caught up, so below 2 Hz it cannot keep up with 1000 Hz.
IMU_MAX_MESSAGE = 500
#: Decimals the imu topic's values keep (the DK2's resolution: 1e-4 SI units, 1 us timestamps).
IMU_DECIMALS = 6
MAX_RATE_HZ = 1000.0
#: A pose subscription's rate limit is a token bucket this deep: poses come at the sample rate with
#: jitter, so a subscriber at the sample rate gets every one, and none gets more than rate_hz x T + 2
#: in any T seconds.
POSE_BURST = 2.0
#: A token short by no more than this counts as whole: a retry scheduled at ``now + wait`` may run when
#: float rounding leaves the bucket a hair below 1, and would otherwise reschedule itself at the same time.
TOKEN_SLACK = 1e-9


class Cancellable(Protocol):
    def cancel(self) -> None: ...


class Scheduler(Protocol):
    """What the subscriptions need of an event loop (``asyncio.AbstractEventLoop`` is one)."""

    def time(self) -> float: ...
    def call_soon(self, callback: Callable[[], object]) -> Cancellable: ...
    def call_at(self, when: float, callback: Callable[[], object]) -> Cancellable: ...
    def call_soon_threadsafe(self, callback: Callable[[], object]) -> Cancellable: ...


class TopicSource(Protocol):
    """Where the notifications' content comes from (the methods: the same objects their replies show)."""

    def pose_message(self) -> tuple[object, bytes] | None:
        """(the newest pose's key, that pose serialised) or None before the first pose."""

    def last_frame(self) -> JsonObject | None: ...

    def status(self) -> JsonObject: ...


class Subscriber(Protocol):
    """A client's end: ``notify`` sends at once, or keeps the message as the topic's newest pending."""

    subs: dict[str, Subscription]

    def notify(self, topic: str, data: bytes, sub: Subscription) -> None: ...

    def drop_pending(self, topic: str) -> None: ...

    def has_pending(self, topic: str) -> bool:
        """A message of ``topic`` waits for the socket to drain."""
        ...


class Subscription:
    __slots__ = (
        "conn",
        "delivered",
        "dropped",
        "imu_base",
        "imu_next",
        "imu_sent",
        "last_key",
        "missed",
        "next_due",
        "period",
        "rate",
        "t_tokens",
        "tokens",
        "topic",
    )

    def __init__(self, conn: Subscriber, topic: str, rate_hz: float, now: float):
        self.conn, self.topic = conn, topic
        self.rate = rate_hz
        self.period = 1.0 / rate_hz
        self.next_due = now  # frames and status: the ticker's schedule
        self.tokens, self.t_tokens = 1.0, now  # pose: the token bucket (POSE_BURST deep)
        self.delivered = 0
        self.dropped = 0
        self.last_key: object = None
        self.imu_base = 0  # imu: the ring sequence number of its first sample (its seq 0)
        self.imu_next = 0  # imu: the ring sequence number of the next sample to send
        self.imu_sent = 0  # imu: samples handed to the connection
        self.missed = 0  # imu: samples the ring overwrote before this subscriber could take them

    def admit(self, now: float) -> float:
        """Pose topic: 0 if a message may go now (the token is taken), else the seconds until one may."""
        self.tokens = min(POSE_BURST, self.tokens + (now - self.t_tokens) * self.rate)
        self.t_tokens = now
        if self.tokens >= 1.0 - TOKEN_SLACK:
            self.tokens = max(0.0, self.tokens - 1.0)
            return 0.0
        return (1.0 - self.tokens) / self.rate


class Subscriptions:
    """Every subscription of every client. Runs on the scheduler's thread, except ``on_pose``.

    Also a pipeline observer: ``on_batch`` feeds the imu ring and ``on_pose`` wakes the pose
    subscribers (both on the reader thread).
    """

    def __init__(self, scheduler: Scheduler, source: TopicSource):
        self.scheduler = scheduler
        self.source = source
        self.all: set[Subscription] = set()
        self.pose_subscribers = 0  # read by the reader thread's on_pose: wake the loop only if any
        self.imu_subscribers = 0  # read by the reader thread's on_batch: keep samples only if any
        self._imu_lock = threading.Lock()  # the ring: appended by the reader, read by the loop
        self._imu_chunks: collections.deque[tuple[int, Records]] = collections.deque()
        self._imu_seq = 0  # sequence number of the next sample appended
        self._imu_held = 0  # samples in the ring
        self._fusion: tuple[float, FusionState] | None = None  # (device t, state) with the newest pose
        self._pose_wake_pending = False  # a _pose_tick is queued (set by on_pose, cleared by the tick)
        self._pose_retry: Cancellable | None = None
        self._timer: Cancellable | None = None

    def subscribe(self, conn: Subscriber, topic: str, rate_hz: float) -> Subscription:
        """Replace ``conn``'s subscription to ``topic`` (``topic`` in TOPICS, ``rate_hz`` checked)."""
        old = conn.subs.pop(topic, None)
        if old is not None:
            self.all.discard(old)
        sub = Subscription(conn, topic, rate_hz, self.scheduler.time())
        with self._imu_lock:
            sub.imu_base = sub.imu_next = self._imu_seq  # samples from the next batch on
        conn.subs[topic] = sub
        self.all.add(sub)
        self._changed()
        if topic == "pose":
            self.scheduler.call_soon(self._pose_tick)  # the current pose at once
        else:
            self._reschedule()
        return sub

    def unsubscribe(self, conn: Subscriber, topic: str) -> Subscription | None:
        sub = conn.subs.pop(topic, None)
        if sub is None:
            return None
        self.all.discard(sub)
        self._changed()
        conn.drop_pending(topic)
        return sub

    def forget(self, conn: Subscriber) -> None:
        """``conn`` is gone: its subscriptions end."""
        for sub in conn.subs.values():
            self.all.discard(sub)
        conn.subs.clear()
        self._changed()

    def cancel(self) -> None:
        """Stop the timers (the server is stopping)."""
        for handle in (self._timer, self._pose_retry):
            if handle is not None:
                handle.cancel()
        self._timer = self._pose_retry = None

    def _changed(self) -> None:
        self.pose_subscribers = sum(1 for s in self.all if s.topic == "pose")
        self.imu_subscribers = sum(1 for s in self.all if s.topic == "imu")
        if not self.imu_subscribers:
            with self._imu_lock:
                self._imu_chunks.clear()
                self._imu_held = 0

    # pipeline observer ----------------------------------------------------------
    def on_batch(self, batch: SampleBatch) -> None:
        """On the reader thread, before the batch is fed: its samples join the imu ring (a reference,
        no copy; the oldest chunks leave once the ring holds IMU_RING without them)."""
        samples = batch.samples
        n = len(samples)
        if not self.imu_subscribers or n == 0:
            return
        if n > IMU_RING:  # a replay read at full speed: only the tail fits (a copy, not a view of it all)
            samples = samples[-IMU_RING:].copy()
        with self._imu_lock:
            chunks = self._imu_chunks
            chunks.append((self._imu_seq + n - len(samples), samples))
            self._imu_seq += n
            self._imu_held += len(samples)
            while self._imu_held - len(chunks[0][1]) >= IMU_RING:
                self._imu_held -= len(chunks.popleft()[1])

    def on_pose(self, pose: PoseSnapshot) -> None:
        """On the reader thread: a new pose wakes the loop to send it (one wake-up queued at a time;
        nothing at all without pose subscribers). A timer would alias with the sample clock: polling
        at 1000 Hz for poses made at 1000 Hz sees some twice and misses others."""
        if pose.fusion is not None:
            self._fusion = (pose.t_device_s, pose.fusion)  # one store, read whole by the imu tick
        if not self.pose_subscribers or self._pose_wake_pending:
            return
        self._pose_wake_pending = True
        try:
            self.scheduler.call_soon_threadsafe(self._pose_tick)
        except RuntimeError:  # the loop has closed (the server stopped before the pipeline)
            pass

    # sending ----------------------------------------------------------------------
    def _pose_tick(self) -> None:
        """Send the newest pose, serialised once, to each pose subscriber that has not had it and whose
        rate allows it now; for those it does not yet, retry when the first of them will."""
        self._pose_wake_pending = False
        if self._pose_retry is not None:
            self._pose_retry.cancel()
            self._pose_retry = None
        key, data = self._message("pose")
        if data is None:
            return
        now = self.scheduler.time()
        retry = math.inf
        for sub in list(self.all):
            if sub.topic != "pose" or key == sub.last_key:
                continue
            wait = sub.admit(now)
            if wait > 0.0:
                retry = min(retry, wait)
                continue
            sub.last_key = key
            sub.conn.notify("pose", data, sub)
        if retry < math.inf:
            self._pose_retry = self.scheduler.call_at(now + retry, self._pose_tick)

    def _tick(self) -> None:
        """One timer for the frames, status and imu subscriptions (a loop callback, rescheduled for the
        earliest due one): each message is built and serialised once per tick and handed to every due
        subscriber (latest-only for those whose socket is full; imu: none while one is unsent)."""
        self._timer = None
        if not self.all:
            return
        now = self.scheduler.time()
        built: dict[str, tuple[object, bytes | None]] = {}
        imu_built: dict[tuple[int, int, int, int], bytes] = {}
        next_due = math.inf
        for sub in list(self.all):
            if sub.topic == "pose":
                continue
            if sub.next_due <= now:
                if sub.topic == "imu":
                    if not sub.conn.has_pending("imu"):
                        self._send_imu(sub, imu_built)
                else:
                    if sub.topic not in built:
                        built[sub.topic] = self._message(sub.topic)
                    key, data = built[sub.topic]
                    if data is not None and (sub.topic == "status" or key != sub.last_key):
                        sub.last_key = key
                        sub.conn.notify(sub.topic, data, sub)
                sub.next_due = max(sub.next_due + sub.period, now)
            next_due = min(next_due, sub.next_due)
        if next_due < math.inf:
            self._timer = self.scheduler.call_at(next_due, self._tick)

    def _send_imu(self, sub: Subscription, built: dict[tuple[int, int, int, int], bytes]) -> None:
        """The samples after the last ``sub`` was sent, up to IMU_MAX_MESSAGE, in one notification (none
        if there is none); those the ring no longer holds are counted in ``sub.missed``."""
        with self._imu_lock:
            end = self._imu_seq
            oldest = self._imu_chunks[0][0] if self._imu_chunks else end
            start = sub.imu_next
            if start < oldest:
                sub.missed += oldest - start
                start = oldest
            if start >= end:
                sub.imu_next = end
                return
            end = min(end, start + IMU_MAX_MESSAGE)  # the rest goes on the next ticks
            parts = [
                c[max(0, start - s0) : end - s0]
                for s0, c in self._imu_chunks
                if s0 < end and s0 + len(c) > start
            ]
        key = (start, end, sub.imu_base, sub.missed)
        data = built.get(key)
        if data is None:
            data = built[key] = self._imu_message(start - sub.imu_base, np.concatenate(parts), sub.missed)
        sub.imu_next = end
        sub.imu_sent += end - start
        sub.conn.notify("imu", data, sub)

    def _imu_message(self, seq: int, s: Records, missed: int) -> bytes:
        """The imu notification: samples column by column (SAMPLE_DTYPE's units), the newest fusion
        state. Values are rounded to IMU_DECIMALS: the DK2 reports 1e-4 SI units and microseconds, so
        nothing it measured is lost, and the short numbers halve the serialisation (the loop's time)."""
        fusion = self._fusion
        r = IMU_DECIMALS
        params: JsonObject = {
            "seq": seq,
            "n": len(s),
            "missed": missed,
            "t_device_s": s["t_device_s"].round(r).tolist(),
            "sample_count": s["sample_count"].tolist(),
            "accel": s["accel"].round(r).tolist(),
            "gyro": s["gyro"].round(r).tolist(),
            "mag": s["mag"].round(r).tolist(),
            "temperature_c": s["temperature_c"].round(r).tolist(),
            "averaged": s["averaged"].tolist(),
            "fusion": None if fusion is None else {"t": fusion[0], **fusion[1].to_json()},
        }
        return dumps({"jsonrpc": "2.0", "method": "imu", "params": params})

    def _reschedule(self) -> None:
        """A subscription was added: run the ticker now (it reschedules itself)."""
        if self._timer is not None:
            self._timer.cancel()
        self._timer = self.scheduler.call_soon(self._tick)

    def _message(self, topic: str) -> tuple[object, bytes | None]:
        """(a key telling whether it changed, the serialised notification or None if nothing yet)."""
        if topic == "pose":
            pose = self.source.pose_message()
            if pose is None:
                return None, None
            key, data = pose
            return key, b'{"jsonrpc":"2.0","method":"pose","params":%s}\n' % data
        if topic == "frames":
            frame = self.source.last_frame()
            if frame is None:
                return None, None
            return frame.get("index"), dumps({"jsonrpc": "2.0", "method": "frame", "params": frame})
        status = self.source.status()
        return None, dumps({"jsonrpc": "2.0", "method": "status", "params": status})
