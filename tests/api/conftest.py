"""Test doubles for the API's own tests: a pipeline view with fixed content, an event loop on a virtual
clock, a subscriber that records what it is sent, and a typed line client."""

from __future__ import annotations

import concurrent.futures
import heapq
import json
import socket
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import pytest

from riftd.api.subscriptions import Subscription
from riftd.core.contracts import ConfigChange, JsonObject, PipelineObserver
from riftd.daemon.config import Config
from riftd.tracking.history import PoseOutOfWindow


def pose_at(t: float) -> JsonObject:
    return {"t": t, "q": [1.0, 0.0, 0.0, 0.0], "angular_velocity": [0.0, 0.0, 0.0], "predicted": False}


class StandInView:
    """A PipelineView with fixed content: the bundled defaults as config, ``n_frames`` frame records,
    one pose at t = 1. Tests change the attributes to set what the server reads."""

    def __init__(self, n_frames: int = 8):
        self.config = Config.load(None, user_file=Path("/nonexistent/riftd.toml"))
        self.frames: list[JsonObject] = [
            {"index": i, "t": i / 75.0, "mode": "adaptive"} for i in range(n_frames)
        ]
        self.pose_snapshot: JsonObject | None = pose_at(1.0)
        self.window = (0.5, 1.0)  # the pose history: what pose(at) answers for
        self.observers: list[PipelineObserver] = []
        self.snapshots: list[Path] = []
        self.recentered = 0
        self.resolve_first_frame = True  # False: config.set's first frame is never made
        self.extra_status: JsonObject = {"render_process": None}

    def pose(self, at: float | None = None) -> JsonObject | None:
        if at is None or self.pose_snapshot is None:
            return self.pose_snapshot
        oldest, newest = self.window
        if not oldest <= at <= newest + 0.1:
            raise PoseOutOfWindow(at, oldest, newest, 0.1)
        return {**pose_at(at), "predicted": at > newest}

    def state(self) -> str:
        return "connected"

    def status(self) -> JsonObject:
        return {"source": "stand-in", "state": "connected", "samples": 1, **self.extra_status}

    def stats(self) -> JsonObject:
        return {"frames": len(self.frames)}

    def last_frame(self) -> JsonObject | None:
        return self.frames[-1] if self.frames else None

    def recent_frames(self, n: int) -> list[JsonObject]:
        return self.frames[-n:] if n > 0 else []

    def config_get(self, key: str | None = None) -> object:
        return self.config.get(key)

    def change_config(self, params: Mapping[str, object]) -> ConfigChange:
        first: concurrent.futures.Future[int] = concurrent.futures.Future()
        if self.resolve_first_frame:
            first.set_result(len(self.frames))
        return ConfigChange(self.config.set(params), 1, first)

    def recenter(self) -> None:
        self.recentered += 1

    def request_snapshot(self, path: Path) -> concurrent.futures.Future[str]:
        fut: concurrent.futures.Future[str] = concurrent.futures.Future()
        self.snapshots.append(path)
        fut.set_result(str(path))
        return fut

    def add_observer(self, observer: PipelineObserver) -> None:
        self.observers.append(observer)


class Handle:
    def __init__(self, when: float, callback: Callable[[], object]):
        self.when, self.callback = when, callback
        self.cancelled = False

    def cancel(self) -> None:
        self.cancelled = True


class VirtualLoop:
    """The scheduling part of an event loop on a virtual clock: callbacks run only in ``run_until``,
    in time order (ties in the order they were scheduled), with ``time()`` at each one's time."""

    def __init__(self, t0: float = 100.0):
        self.now = t0
        self._queue: list[tuple[float, int, Handle]] = []
        self._seq = 0
        self.threadsafe_calls = 0

    def time(self) -> float:
        return self.now

    def call_at(self, when: float, callback: Callable[[], object]) -> Handle:
        handle = Handle(when, callback)
        self._seq += 1
        heapq.heappush(self._queue, (when, self._seq, handle))
        return handle

    def call_soon(self, callback: Callable[[], object]) -> Handle:
        return self.call_at(self.now, callback)

    def call_soon_threadsafe(self, callback: Callable[[], object]) -> Handle:
        self.threadsafe_calls += 1
        return self.call_soon(callback)

    def pending(self) -> int:
        return sum(1 for _, _, h in self._queue if not h.cancelled)

    def run_until(self, t: float) -> None:
        """Run every callback due by ``t`` (and those they schedule by then); the clock ends at ``t``."""
        while self._queue and self._queue[0][0] <= t:
            when, _, handle = heapq.heappop(self._queue)
            if handle.cancelled:
                continue
            self.now = max(self.now, when)
            handle.callback()
        self.now = max(self.now, t)


class Inbox:
    """A Subscriber that records each notification with the virtual time it was sent at."""

    def __init__(self, loop: VirtualLoop):
        self.loop = loop
        self.subs: dict[str, Subscription] = {}
        self.got: list[tuple[float, str, JsonObject]] = []  # (time, method, params)
        self.dropped_topics: list[str] = []
        self.full = False  # True: a full socket, as riftd.api.connection.Connection keeps one per topic
        self.pending: dict[str, tuple[bytes, Subscription]] = {}

    def notify(self, topic: str, data: bytes, sub: Subscription) -> None:
        if self.full:
            if topic in self.pending:
                sub.dropped += 1
            self.pending[topic] = (data, sub)
            return
        self._receive(data, sub)

    def drain(self) -> None:
        """The socket drained: what was pending goes out (Connection.resume_writing)."""
        self.full = False
        pending, self.pending = self.pending, {}
        for data, sub in pending.values():
            self._receive(data, sub)

    def has_pending(self, topic: str) -> bool:
        return topic in self.pending

    def _receive(self, data: bytes, sub: Subscription) -> None:
        msg = json.loads(data)
        assert data.endswith(b"\n") and data.count(b"\n") == 1
        self.got.append((self.loop.now, msg["method"], msg["params"]))
        sub.delivered += 1

    def drop_pending(self, topic: str) -> None:
        self.dropped_topics.append(topic)
        self.pending.pop(topic, None)

    def poses(self) -> list[tuple[float, float]]:
        """(time sent, pose t) of each pose notification."""
        out = []
        for when, method, params in self.got:
            t = params["t"]
            if method == "pose" and isinstance(t, float):
                out.append((when, t))
        return out


class LineClient:
    """A JSON-RPC client over a plain socket: one JSON object per line, nothing from riftd."""

    def __init__(self, path: Path, timeout: float = 20.0):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout)
        self.sock.connect(str(path))
        self.rfile = self.sock.makefile("rb")
        self.ids = 0

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def read(self) -> JsonObject:
        line = self.rfile.readline()
        if not line:
            raise ConnectionError("closed")
        msg = json.loads(line)
        assert isinstance(msg, dict), msg
        return msg

    def request(self, method: str, params: JsonObject | None = None) -> JsonObject:
        """Send a request and return its reply (notifications that come first are skipped)."""
        self.ids += 1
        req: JsonObject = {"jsonrpc": "2.0", "id": self.ids, "method": method}
        if params is not None:
            req["params"] = params
        self.send(json.dumps(req).encode() + b"\n")
        while True:
            msg = self.read()
            if msg.get("id") == self.ids:
                return msg

    def close(self) -> None:
        self.rfile.close()
        self.sock.close()


@pytest.fixture
def view() -> StandInView:
    return StandInView()


@pytest.fixture
def vloop() -> VirtualLoop:
    return VirtualLoop()


@pytest.fixture
def line_client() -> Iterator[Callable[[Path], LineClient]]:
    made: list[LineClient] = []

    def make(path: Path) -> LineClient:
        c = LineClient(path)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()
