"""The load of ``riftd bench serve``: one process, one asyncio loop, pose clients and pose subscribers,
its own CPU time reported with what it measured (so a reader sees what the load itself cost)."""

from __future__ import annotations

import asyncio
import json
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.queues import Queue

from riftd.cli.bench.hist import Histogram


@dataclass
class SubscriberResult:
    """What one subscriber saw: poses received over ``seconds``, those not newer than the one before,
    what the server counted as dropped for it (from its unsubscribe answer), and an error if any."""

    rate_hz: float
    received: int = 0
    non_increasing: int = 0
    seconds: float = 0.0
    dropped: int = 0
    error: object = None


@dataclass
class LoadResult:
    """The load process's report, sent back through its queue."""

    pose_bins: list[int]
    pose_max_s: float
    pose_errors: list[str]
    n_errors: int
    subscribers: list[SubscriberResult]
    wall_s: float = 0.0
    cpu_s: float = 0.0
    #: lateness of a 1 kHz timer on the load's own event loop: how long a reply can wait in this
    #: process before it is read (its scheduling and its other connections), part of every round trip
    loop_late_bins: list[int] = field(default_factory=list)
    priority: str = "default priority"


class _Lines(asyncio.Protocol):
    """A connection that hands each complete line to ``line``. Protocols, not streams: a stream's
    ``readline`` under ``wait_for`` costs a task and a timer per message, and at 10,000 messages a
    second that cost would be the load's, on the CPUs the daemon is measured on."""

    def __init__(self) -> None:
        self.transport: asyncio.Transport | None = None
        self.buf = b""
        self.done: asyncio.Future[None] = asyncio.get_running_loop().create_future()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self.start()

    def data_received(self, data: bytes) -> None:
        if not self.buf and data.endswith(b"\n") and data.count(b"\n") == 1:
            self.line(data[:-1])  # the usual read: one whole message
            return
        self.buf += data
        if b"\n" not in self.buf:
            return
        *lines, self.buf = self.buf.split(b"\n")
        for line in lines:
            self.line(line)

    def connection_lost(self, exc: Exception | None) -> None:
        self.finish("connection closed")

    def finish(self, error: str | None = None) -> None:
        if not self.done.done():
            if error is not None:
                self.failed(error)
            self.done.set_result(None)
            if self.transport is not None:
                self.transport.close()

    def start(self) -> None:
        """Connected: send the first request."""

    def line(self, line: bytes) -> None:
        """One reply or notification, without its newline."""

    def failed(self, error: str) -> None:
        """The connection ended before ``finish``: record why."""


@dataclass
class _PoseTally:
    """What the pose clients share: their round trips, the slowest, and the errors."""

    hist: Histogram = field(default_factory=Histogram)
    max_s: float = 0.0
    errors: list[str] = field(default_factory=list)


class _PoseClient(_Lines):
    """Calls ``pose`` in a loop: back to back, or at ``hz`` from ``phase`` (0..1 of a period) into it.
    Independent programs polling at the same rate are not in step, and clients in lock-step would
    measure a burst of all of them at once."""

    def __init__(self, deadline: float, hz: float, phase: float, tally: _PoseTally):
        super().__init__()
        self.deadline, self.tally = deadline, tally
        self.period = 1.0 / hz if hz > 0 else 0.0
        self.next_t = time.perf_counter() + phase * self.period
        self.i, self.t0 = 0, 0.0
        self.loop = asyncio.get_running_loop()

    def start(self) -> None:
        self._schedule()

    def _schedule(self) -> None:
        if not self.period:
            self._send()
            return
        now = time.perf_counter()
        self.loop.call_later(max(0.0, self.next_t - now), self._send)
        self.next_t += self.period

    def _send(self) -> None:
        if self.done.done() or self.transport is None:
            return
        if time.perf_counter() >= self.deadline:
            self.finish()
            return
        self.i += 1
        self.t0 = time.perf_counter()
        self.transport.write(b'{"jsonrpc":"2.0","id":%d,"method":"pose"}\n' % self.i)

    def line(self, line: bytes) -> None:
        dt = time.perf_counter() - self.t0
        self.tally.hist.append(dt)
        self.tally.max_s = max(self.tally.max_s, dt)
        if b'"error"' in line:
            self.tally.errors.append(line[:200].decode(errors="replace"))
        self._schedule()

    def failed(self, error: str) -> None:
        self.tally.errors.append(error)


#: The server's pose notification (riftd.api.server: the method, then the pose object, ``t`` first).
_POSE_T = re.compile(
    rb'\{"jsonrpc":"2\.0","method":"pose","params":\{"t":(-?[0-9]+(?:\.[0-9]+)?(?:[eE][-+]?[0-9]+)?),'
)


def _number(value: object) -> float | None:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


class _Subscriber(_Lines):
    """Subscribes to the pose topic at ``rate``, counts what arrives until ``deadline``, and checks
    that each pose is newer than the one before; then unsubscribes for the server's own counts."""

    def __init__(self, rate: float, deadline: float, out: SubscriberResult):
        super().__init__()
        self.rate, self.out = rate, out
        self.n, self.stale = 0, 0
        self.t_first: float | None = None
        self.t_last: float | None = None
        self.last_t: float | None = None
        self.unsubscribed = False
        asyncio.get_running_loop().call_later(max(0.0, deadline - time.perf_counter()), self._unsubscribe)

    def start(self) -> None:
        assert self.transport is not None
        req = {
            "jsonrpc": "2.0",
            "id": 1,
            "method": "subscribe",
            "params": {"topic": "pose", "rate_hz": self.rate},
        }
        self.transport.write(json.dumps(req).encode() + b"\n")

    def _unsubscribe(self) -> None:
        if self.done.done() or self.transport is None:
            return
        self.unsubscribed = True
        self.transport.write(b'{"jsonrpc":"2.0","id":2,"method":"unsubscribe","params":{"topic":"pose"}}\n')

    def line(self, line: bytes) -> None:
        m = _POSE_T.match(line)  # a pose notification: its time is all this counts (json.loads is dearer)
        if m is not None:
            self._pose(float(m.group(1)))
            return
        msg: object = json.loads(line)
        if not isinstance(msg, dict):
            self.out.error = f"not a JSON object: {line[:200].decode(errors='replace')}"
            self.finish()
        elif msg.get("method") == "pose":
            params = msg.get("params")
            self._pose(_number(params.get("t")) if isinstance(params, dict) else None)
        elif msg.get("id") == 1 and "error" in msg:
            self.out.error = msg["error"]
            self.finish()
        elif msg.get("id") == 2:
            result = msg.get("result")
            dropped = result.get("dropped") if isinstance(result, dict) else None
            if isinstance(dropped, int):
                self.out.dropped = dropped
            self.finish()

    def _pose(self, t: float | None) -> None:
        if self.unsubscribed:
            return  # sent before the server had the unsubscribe: not counted in its window
        now = time.perf_counter()
        self.n += 1
        self.t_first = self.t_first or now
        self.t_last = now
        if t is None or (self.last_t is not None and t <= self.last_t):
            self.stale += 1  # not newer than the last (or no time at all)
        else:
            self.last_t = t

    def failed(self, error: str) -> None:
        if self.out.error is None:
            self.out.error = error

    def finish(self, error: str | None = None) -> None:
        first, last = self.t_first, self.t_last
        self.out.received = self.n
        self.out.non_increasing = self.stale
        self.out.seconds = (last - first) if first and last and last > first else 0.0
        super().finish(error)


@dataclass(frozen=True)
class LoadSpec:
    """The load: connections looping ``pose`` (at ``pose_hz`` each, 0: back to back) and pose
    subscribers at ``rate`` Hz, for ``seconds``, on the socket at ``path``."""

    path: str
    clients: int
    subscribers: int
    seconds: float
    pose_hz: float
    rate: float
    #: "default", or "daemon": the load asks for the priority the daemon's server thread asks for
    #: (riftd.daemon.priority), as a compositor or game asks for its own frame threads
    priority: str = "default"


class _LoopLateness:
    """A timer chain at LATE_HZ on the running loop, recording how late each tick fires. A round trip
    that is long while this is not was spent in the daemon; one that is long when this is too may have
    waited in this process (for a CPU, or behind the other connections' messages)."""

    def __init__(self, deadline: float) -> None:
        self.loop = asyncio.get_running_loop()
        self.hist = Histogram()
        self.deadline = deadline
        self.due = self.loop.time() + 1.0 / LATE_HZ
        self.loop.call_at(self.due, self._tick)

    def _tick(self) -> None:
        now = self.loop.time()
        self.hist.append(max(0.0, now - self.due))
        if time.perf_counter() >= self.deadline:
            return
        self.due = max(self.due + 1.0 / LATE_HZ, now)  # after a long stall: no burst of catch-up ticks
        self.loop.call_at(self.due, self._tick)


LATE_HZ = 1000


async def _load(spec: LoadSpec) -> LoadResult:
    loop = asyncio.get_running_loop()
    deadline = time.perf_counter() + spec.seconds
    tally = _PoseTally()
    subs = [SubscriberResult(rate_hz=spec.rate) for _ in range(spec.subscribers)]
    conns: list[_Lines] = []
    late = _LoopLateness(deadline)

    def client(phase: float) -> Callable[[], _Lines]:
        return lambda: _PoseClient(deadline, spec.pose_hz, phase, tally)

    def subscriber(out: SubscriberResult) -> Callable[[], _Lines]:
        return lambda: _Subscriber(spec.rate, deadline, out)

    factories = [client(k / spec.clients) for k in range(spec.clients)] + [subscriber(s) for s in subs]
    for make in factories:
        _, c = await loop.create_unix_connection(make, spec.path)
        conns.append(c)
    await asyncio.wait_for(asyncio.gather(*(c.done for c in conns)), spec.seconds + 30)
    return LoadResult(
        pose_bins=tally.hist.bins,
        pose_max_s=tally.max_s,
        pose_errors=tally.errors[:10],
        n_errors=len(tally.errors),
        subscribers=subs,
        loop_late_bins=late.hist.bins,
    )


def load_process(spec: LoadSpec, q: Queue[LoadResult]) -> None:
    """All the load in one process, one event loop: its CPU time is the load's cost."""
    got = "default priority"
    if spec.priority == "daemon":
        from riftd.daemon.priority import ThreadPriorities

        got = ThreadPriorities().raise_current("load")
    wall0, cpu0 = time.perf_counter(), time.process_time()
    out = asyncio.run(_load(spec))
    out.priority = got
    out.wall_s = time.perf_counter() - wall0
    out.cpu_s = time.process_time() - cpu0
    q.put(out)
