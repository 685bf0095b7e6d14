"""Fakes for the daemon tests: a sensor source on a virtual capture clock, a tracker and a renderer
with deterministic, pose-dependent output. They let the pipeline and server be tested on their own;
the real ReplaySource, Tracker and Raycaster are exercised by the end-to-end tests when present.

The fakes keep the contracts of what they stand in for (riftd.core.sensor.SensorSource,
riftd.core.contracts.Tracker and Renderer): the source raises EndOfStream once its samples are
played and reports ENDED, as ReplaySource does; the tracker is thread-safe, as riftd.tracking.Tracker
is; the renderer's ray counts depend on the pose, as a real scene's shadow rays do."""

from __future__ import annotations

import json
import queue
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypedDict

import numpy as np
import pytest
from numpy.typing import NDArray

from riftd.core.contracts import (
    EyePositions,
    FusionState,
    Gaze,
    GovernorReport,
    JsonObject,
    PresentReport,
    RenderResult,
    empty_rays,
)
from riftd.core.device_info import DeviceInfo
from riftd.core.sensor import (
    REPORT_DTYPE,
    SAMPLE_DTYPE,
    EndOfStream,
    LinkState,
    SampleBatch,
    SensorSource,
    SourceCapabilities,
    StreamStats,
)
from riftd.daemon.config import Config
from riftd.daemon.render_process import RenderFault, ReplyWatch


class FakeSource(SensorSource):
    """``seconds`` of 1000 Hz samples, two per report, arriving 2 ms after their device time.
    speed 0 delivers as fast as read() is called; speed > 0 paces by the wall clock."""

    kind = "replay"
    capabilities = SourceCapabilities(virtual_clock=True, finite=True)

    def __init__(
        self,
        seconds: float = 2.0,
        speed: float = 0.0,
        yaw_rate: float = 0.5,
        chunk: int = 40,
        drop_every: int = 0,
    ) -> None:
        n = round(seconds * 1000)
        s = np.zeros(n, SAMPLE_DTYPE)
        s["t_device_s"] = np.arange(n) / 1000.0
        s["t_host_s"] = 100.0 + s["t_device_s"] + 0.002 + 0.0005 * ((np.arange(n) // 2) % 3)
        s["t_host_s"][0::2] = s["t_host_s"][1::2]  # a report's two samples arrive together
        s["sample_count"] = np.arange(n)
        s["gyro"][:, 1] = yaw_rate * np.sin(np.arange(n) / 500.0)
        s["accel"][:, 1] = 9.81
        if drop_every:
            s = s[np.arange(n) % drop_every != drop_every - 1]
        self.all = s
        self.speed, self.chunk = speed, chunk
        self._i = 0
        self._blocked = threading.Event()  # never set: what a read blocks on while no sample is due
        self._wall0 = time.monotonic()
        self._state = LinkState.DISCONNECTED
        self._stats = StreamStats()
        self.closed = False

    def open(self) -> None:
        self._wall0 = time.monotonic()
        self._state = LinkState.CONNECTED

    def _virtual_now(self) -> float:
        return float(self.all["t_host_s"][0]) + (time.monotonic() - self._wall0) * self.speed

    def read(self, timeout_s: float = 0.1) -> SampleBatch | None:
        if self._i >= len(self.all):
            self._state = LinkState.ENDED
            raise EndOfStream
        if self.speed == 0:
            j = min(len(self.all), self._i + self.chunk)
        else:
            now = self._virtual_now()
            j = int(np.searchsorted(self.all["t_host_s"], now, side="right"))
            if j <= self._i:
                wait = (self.all["t_host_s"][self._i] - now) / self.speed
                # a device read blocks until a report is due (or its timeout passes)
                self._blocked.wait(min(timeout_s, max(wait, 0.0005)))
                return None
        s = self.all[self._i : j]
        self._i = j
        self._stats.samples += len(s)
        r = np.zeros(len(s) // 2 + 1, REPORT_DTYPE)
        r["t_host_s"][: len(s[::2])] = s["t_host_s"][::2]
        return SampleBatch(s, r[: len(s[::2])])

    def close(self) -> None:
        self.closed = True

    @property
    def state(self) -> LinkState:
        return self._state

    @property
    def stats(self) -> StreamStats:
        return self._stats

    @property
    def device(self) -> DeviceInfo:
        return DeviceInfo(serial="FAKE0001", product="Fake DK2")

    def clock(self) -> float:
        if self.speed == 0:
            return float(self.all["t_host_s"][max(0, self._i - 1)])
        return self._virtual_now()


class FedSource(FakeSource):
    """The fake capture, delivered as the test hands it over (``deliver``) and ended by ``end``: the
    source stays connected, on its capture clock, for as long as the test needs. A read waits for the
    next delivery (bounded by its timeout), as a live read waits for the next report."""

    def __init__(self, seconds: float) -> None:
        super().__init__(seconds=seconds)
        self._deliveries: queue.Queue[SampleBatch | None] = queue.Queue()
        self._t = float(self.all["t_host_s"][0])
        self._sent = 0

    def deliver(self, n: int) -> None:
        s = self.all[self._sent : self._sent + n]
        self._sent += len(s)
        self._deliveries.put(SampleBatch(s, np.zeros(0, REPORT_DTYPE)))

    def end(self) -> None:
        self._deliveries.put(None)

    def read(self, timeout_s: float = 0.1) -> SampleBatch | None:
        try:
            batch = self._deliveries.get(timeout=timeout_s)
        except queue.Empty:
            return None
        if batch is None:
            self._state = LinkState.ENDED
            raise EndOfStream
        self._t = float(batch.samples["t_host_s"][-1])
        return batch

    def clock(self) -> float:
        return self._t


class RecordingSource(FakeSource):
    """The fake capture played by a source that records, as a live link with ``--record`` does
    (``riftd.drivers.dk2.link.Dk2Link.recording_status``: the recorder's own report)."""

    def recording_status(self) -> JsonObject | None:
        return {"path": "/tmp/rec.pcapng", "error": None, "written": 3, "dropped": 0, "queued": 0}


@dataclass
class Pose:
    t: float
    q: NDArray[np.float64]
    angular_velocity: NDArray[np.float64]
    predicted: bool


def _yaw_q(yaw: float) -> NDArray[np.float64]:
    return np.array([np.cos(yaw / 2), 0.0, np.sin(yaw / 2), 0.0])


class FakeTracker:
    """Integrates the gyro's Y axis into a yaw angle: enough to make poses data-dependent. Thread-safe,
    as the Tracker contract asks (one lock around every method)."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self.ts, self.yaws = [0.0], [0.0]
        self.w: NDArray[np.float64] = np.zeros(3)
        self.t = 0.0
        self.offset = 0.0
        self.updates = 0

    def update(self, samples: NDArray[np.void]) -> None:
        self.process(samples)

    def process(self, samples: NDArray[np.void]) -> NDArray[np.float64]:
        """``update``, returning the orientation after each sample, shape (n, 4), as
        riftd.tracking.Tracker.process does."""
        with self._lock:
            self.updates += 1
            out = np.empty((len(samples), 4))
            for i, s in enumerate(samples):
                dt = float(s["t_device_s"]) - self.t if len(self.ts) > 1 else 0.0
                self.yaws.append(self.yaws[-1] + float(s["gyro"][1]) * max(dt, 0.0))
                self.ts.append(float(s["t_device_s"]))
                self.t = float(s["t_device_s"])
                self.w = np.array(s["gyro"], dtype=np.float64)
                out[i] = _yaw_q(self.yaws[-1] - self.offset)
            return out

    @property
    def orientation(self) -> NDArray[np.float64]:
        with self._lock:
            return _yaw_q(self.yaws[-1] - self.offset)

    @property
    def angular_velocity(self) -> NDArray[np.float64]:
        with self._lock:
            return self.w.copy()

    def pose_at(self, t: float) -> Pose:
        with self._lock:
            if t > self.t:
                return self.predict(t)
            yaw = float(np.interp(t, self.ts, self.yaws))
            return Pose(t, _yaw_q(yaw - self.offset), self.w.copy(), False)

    def predict(
        self, t_display: float, method: str = "constant_velocity", speed_scaled: bool = False
    ) -> Pose:
        with self._lock:
            h = min(max(t_display - self.t, 0.0), 0.1)
            yaw = self.yaws[-1] - self.offset + float(self.w[1]) * h
            return Pose(self.t + h, _yaw_q(yaw), self.w.copy(), True)

    def recenter(self) -> None:
        with self._lock:
            self.offset = self.yaws[-1]

    def eye_positions(self, q: NDArray[np.float64], ipd_m: float) -> EyePositions:
        return (np.array([-ipd_m / 2, 0.0, 0.0]), np.array([ipd_m / 2, 0.0, 0.0]))

    def fusion_state(self) -> FusionState:
        """No bias model: VQF's state before it has learnt a bias (zero, no flags raised)."""
        return FusionState((0.0, 0.0, 0.0), False, False, False, False)


@dataclass
class Stats:
    """What the fake renderer reports (:class:`riftd.core.contracts.RenderStats`)."""

    rays: dict[str, object]
    pixels_reconstructed: int
    gpu_ms: float
    wall_ms: float
    governor: GovernorReport | None = None
    present: PresentReport | None = None


class FakeRenderer:
    """Ray counts depend on the pose (as shadow/reflection rays do in a real scene)."""

    def __init__(self, config: Config) -> None:
        self.mode: str = config["render.mode"]
        self.applied = 0
        self.q: NDArray[np.float64] = np.array([1.0, 0.0, 0.0, 0.0])
        self.closed = False

    def render(
        self,
        q: NDArray[np.float64],
        eye_positions: EyePositions | None = None,
        gaze: Gaze | None = None,
        index: int = 0,
    ) -> Stats:
        self.q = np.asarray(q, dtype=np.float64)
        extra = int(abs(self.q[2]) * 10_000)
        return Stats(
            {
                "primary": 2000 + extra,
                "primary_by_eye": [1000, 1000 + extra],
                "primary_by_tier": {"0": 2000 + extra},
                "shadow": extra,
                "reflection": 0,
            },
            10,
            0.5,
            1.0,
        )

    def read_image(self) -> NDArray[np.uint8]:
        img = np.zeros((54, 96, 3), np.uint8)
        img[..., 1] = int(abs(self.q[2]) * 255)
        return img

    def apply(self, config: Config) -> None:
        self.applied += 1
        self.mode = config["render.mode"]

    def close(self) -> None:
        self.closed = True


class Fakes(TypedDict):
    source: type[FakeSource]
    tracker: type[FakeTracker]
    renderer: type[FakeRenderer]


@pytest.fixture
def fakes() -> Fakes:
    return {"source": FakeSource, "tracker": FakeTracker, "renderer": FakeRenderer}


def fake_tracker(config: Config, device: DeviceInfo) -> FakeTracker:
    """A ``tracker_factory`` for the pipeline."""
    return FakeTracker()


@pytest.fixture
def config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Config:
    """Defaults only: the user's own config file must not leak into tests."""
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg-config"))
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg-state"))
    return Config.load()


class RawClient:
    """An independent JSON-RPC client: a plain socket and json, nothing from riftd. What it reads is
    JSON as the wire carries it (``json.loads``: any JSON value)."""

    def __init__(self, path: Path, timeout: float = 10.0) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout)
        self.sock.connect(str(path))
        self.buf = b""
        self.next_id = 0
        self.notes: list[Any] = []

    def send_raw(self, data: bytes) -> None:
        self.sock.sendall(data)

    def read_msg(self) -> Any:
        """The next message: a JSON object, or an array (the answer to a batch)."""
        while b"\n" not in self.buf:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("closed")
            self.buf += chunk
        line, _, self.buf = self.buf.partition(b"\n")
        return json.loads(line)

    def request(self, method: str, params: object = None) -> dict[str, Any]:
        self.next_id += 1
        req: dict[str, object] = {"jsonrpc": "2.0", "id": self.next_id, "method": method}
        if params is not None:
            req["params"] = params
        self.send_raw(json.dumps(req).encode() + b"\n")
        while True:
            msg = self.read_msg()
            if isinstance(msg, dict) and msg.get("id") == self.next_id:
                return msg
            self.notes.append(msg)

    def call(self, method: str, params: object = None) -> Any:
        msg = self.request(method, params)
        assert "error" not in msg, msg
        return msg["result"]

    def close(self) -> None:
        self.sock.close()


#: ``raw_client(path, timeout=10.0)``: a RawClient, closed after the test.
RawClientFactory = Callable[..., RawClient]


@pytest.fixture
def raw_client() -> Iterator[RawClientFactory]:
    made: list[RawClient] = []

    def make(path: Path, timeout: float = 10.0) -> RawClient:
        c = RawClient(path, timeout)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


class Daemons:
    """The riftd subprocesses of one test. ``stop`` is the clean stop under test; whatever is still
    running at teardown (a test that failed before stopping it) is killed, so none outlives its test."""

    STOP_GUARD_S = 60.0  # a daemon that has not exited this long after SIGTERM has hung

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[str]] = []

    def watch(self, proc: subprocess.Popen[str]) -> subprocess.Popen[str]:
        self.procs.append(proc)
        return proc

    def stop(self, proc: subprocess.Popen[str]) -> tuple[str, str]:
        """SIGTERM, wait (hang guard) and require exit code 0; returns (stdout, stderr)."""
        self.watch(proc)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=self.STOP_GUARD_S)
        assert proc.returncode == 0, err[-2000:]
        return out, err

    def kill_left(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait(self.STOP_GUARD_S)


@pytest.fixture
def daemons() -> Iterator[Daemons]:
    d = Daemons()
    yield d
    d.kill_left()


@pytest.fixture
def sock_path() -> Iterator[Path]:
    # Unix socket paths are limited to 107 bytes: keep it short.
    d = Path(tempfile.mkdtemp(prefix="rfd-", dir="/tmp"))
    yield d / "run" / "riftd.sock"
    shutil.rmtree(d, ignore_errors=True)


class StandInProcess:
    """A render process without a child or GL (``riftd.daemon.render_process.RenderProcess``'s
    interface): it renders until told to fail, as the real one fails: ``broken`` as a dead child
    (RenderFault), ``erring`` as a child that answers the frame with an error (RuntimeError)."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.priority: dict[str, int | str] = {}
        self.broken = False
        self.erring = False
        self.closed = False
        self.rendered = 0

    def render(
        self,
        q: NDArray[np.float64],
        eye_positions: EyePositions | None,
        gaze: Gaze | None,
        index: int,
        watch: ReplyWatch | None,
    ) -> RenderResult:
        if self.broken:
            raise RenderFault(f"the render process died (exit code -9), pid {self.pid}")
        if self.erring:
            raise RuntimeError("render process: ValueError: RenderSettings: density must be in [0.1, 3]")
        self.rendered += 1
        rays = empty_rays()
        rays["primary"] = 10
        return RenderResult(rays, 0, 1.0, 1.0)

    def read_image(self, watch: ReplyWatch | None) -> NDArray[np.uint8]:
        return np.zeros((54, 96, 3), np.uint8)

    def apply(self, config: Config, watch: ReplyWatch | None) -> None:
        pass

    def close(self, deadline_s: float) -> None:
        self.closed = True


@dataclass
class StandInStarts:
    """The supervisor's ``start``: stand-in processes, counted; ``fail_next`` starts fail first, as
    RenderProcess fails when its child cannot create a GL context."""

    fail_next: int = 0
    procs: list[StandInProcess] = field(default_factory=list)
    stopping: list[threading.Event] = field(default_factory=list)  # the event each start was given

    def __call__(self, config: Config, display: str | None, stopping: threading.Event) -> StandInProcess:
        self.stopping.append(stopping)
        if self.fail_next:
            self.fail_next -= 1
            raise RuntimeError("render process: cannot create an EGL context")
        proc = StandInProcess(1001 + len(self.procs))
        self.procs.append(proc)
        return proc
