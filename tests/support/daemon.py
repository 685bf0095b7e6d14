"""Fakes for the daemon tests: a sensor source on a virtual capture clock, a tracker and a renderer
with deterministic, pose-dependent output. They let the pipeline and server be tested on their own;
the real ReplaySource, Tracker and Raycaster are exercised by the end-to-end tests when present."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from riftd.core.sensor import (
    REPORT_DTYPE,
    SAMPLE_DTYPE,
    DeviceInfo,
    EndOfStream,
    LinkState,
    SampleBatch,
    SensorSource,
    SourceCapabilities,
    StreamStats,
)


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
    ):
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
        self._wall0 = None
        self._state = LinkState.DISCONNECTED
        self._stats = StreamStats()
        self.closed = False

    def open(self):
        self._wall0 = time.monotonic()
        self._state = LinkState.CONNECTED

    def _virtual_now(self):
        return self.all["t_host_s"][0] + (time.monotonic() - self._wall0) * self.speed

    def read(self, timeout_s=0.1):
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
                time.sleep(min(timeout_s, max(wait, 0.0005)))
                return None
        s = self.all[self._i : j]
        self._i = j
        self._stats.samples += len(s)
        r = np.zeros(len(s) // 2 + 1, REPORT_DTYPE)
        r["t_host_s"][: len(s[::2])] = s["t_host_s"][::2]
        return SampleBatch(s, r[: len(s[::2])])

    def close(self):
        self.closed = True

    @property
    def state(self):
        return self._state

    @property
    def stats(self):
        return self._stats

    @property
    def device(self):
        return DeviceInfo(serial="FAKE0001", product="Fake DK2")

    def clock(self):
        if self.speed == 0:
            return float(self.all["t_host_s"][max(0, self._i - 1)])
        return self._virtual_now()


@dataclass
class Pose:
    t: float
    q: np.ndarray
    angular_velocity: np.ndarray
    predicted: bool


def _yaw_q(yaw):
    return np.array([np.cos(yaw / 2), 0.0, np.sin(yaw / 2), 0.0])


class FakeTracker:
    """Integrates the gyro's Y axis into a yaw angle: enough to make poses data-dependent. Thread-safe,
    as the Tracker contract asks (one lock around every method)."""

    def __init__(self, *a, **k):
        self._lock = threading.RLock()
        self.ts, self.yaws = [0.0], [0.0]
        self.w = np.zeros(3)
        self.t = 0.0
        self.offset = 0.0
        self.updates = 0

    def update(self, samples):
        with self._lock:
            self._update(samples)

    def _update(self, samples):
        self.updates += 1
        for s in samples:
            dt = s["t_device_s"] - self.t if len(self.ts) > 1 else 0.0
            self.yaws.append(self.yaws[-1] + s["gyro"][1] * max(dt, 0.0))
            self.ts.append(float(s["t_device_s"]))
            self.t = float(s["t_device_s"])
            self.w = np.array(s["gyro"], float)

    @property
    def orientation(self):
        with self._lock:
            return _yaw_q(self.yaws[-1] - self.offset)

    @property
    def angular_velocity(self):
        with self._lock:
            return self.w.copy()

    def pose_at(self, t):
        with self._lock:
            if t > self.t:
                return self.predict(t)
            yaw = float(np.interp(t, self.ts, self.yaws))
            return Pose(t, _yaw_q(yaw - self.offset), self.w.copy(), False)

    def predict(self, t_display, method="constant_velocity", speed_scaled=False):
        with self._lock:
            h = min(max(t_display - self.t, 0.0), 0.1)
            return Pose(self.t + h, _yaw_q(self.yaws[-1] - self.offset + self.w[1] * h), self.w.copy(), True)

    def recenter(self):
        with self._lock:
            self.offset = self.yaws[-1]

    def eye_positions(self, q, ipd_m):
        return (np.array([-ipd_m / 2, 0, 0]), np.array([ipd_m / 2, 0, 0]))


@dataclass
class Stats:
    rays: dict
    pixels_reconstructed: int
    gpu_ms: float
    wall_ms: float


class FakeRenderer:
    """Ray counts depend on the pose (as shadow/reflection rays do in a real scene)."""

    def __init__(self, config):
        self.mode = config["render.mode"]
        self.applied = 0
        self.q = np.array([1.0, 0, 0, 0])
        self.closed = False

    def render(self, q, eye_positions=None, gaze=None, index=0):
        self.q = np.asarray(q)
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

    def read_image(self):
        img = np.zeros((54, 96, 3), np.uint8)
        img[..., 1] = int(abs(self.q[2]) * 255)
        return img

    def apply(self, config):
        self.applied += 1
        self.mode = config["render.mode"]

    def close(self):
        self.closed = True


@pytest.fixture
def fakes():
    return {"source": FakeSource, "tracker": FakeTracker, "renderer": FakeRenderer}


@pytest.fixture
def config(tmp_path, monkeypatch):
    """Defaults only: the user's own config file must not leak into tests."""
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg-config"))
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg-state"))
    from riftd.daemon.config import Config

    return Config.load()


class RawClient:
    """An independent JSON-RPC client: a plain socket and json, nothing from riftd."""

    def __init__(self, path, timeout=10.0):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout)
        self.sock.connect(str(path))
        self.buf = b""
        self.next_id = 0
        self.notes = []

    def send_raw(self, data: bytes):
        self.sock.sendall(data)

    def read_msg(self):
        while b"\n" not in self.buf:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("closed")
            self.buf += chunk
        line, _, self.buf = self.buf.partition(b"\n")
        return json.loads(line)

    def request(self, method, params=None):
        self.next_id += 1
        req = {"jsonrpc": "2.0", "id": self.next_id, "method": method}
        if params is not None:
            req["params"] = params
        self.send_raw(json.dumps(req).encode() + b"\n")
        while True:
            msg = self.read_msg()
            if msg.get("id") == self.next_id:
                return msg
            self.notes.append(msg)

    def call(self, method, params=None):
        msg = self.request(method, params)
        assert "error" not in msg, msg
        return msg["result"]

    def close(self):
        self.sock.close()


@pytest.fixture
def raw_client():
    made = []

    def make(path, timeout=10.0):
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

    def __init__(self):
        self.procs: list[subprocess.Popen] = []

    def watch(self, proc: subprocess.Popen) -> subprocess.Popen:
        self.procs.append(proc)
        return proc

    def stop(self, proc: subprocess.Popen) -> tuple[str, str]:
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
def daemons():
    d = Daemons()
    yield d
    d.kill_left()


@pytest.fixture
def sock_path(tmp_path) -> Path:
    # Unix socket paths are limited to 107 bytes: keep it short.
    import tempfile

    d = Path(tempfile.mkdtemp(prefix="rfd-", dir="/tmp"))
    yield d / "run" / "riftd.sock"
    import shutil

    shutil.rmtree(d, ignore_errors=True)
