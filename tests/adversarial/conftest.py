"""The standing attack suite's harness: a real daemon in a child process under an address-space
limit (so an attack that makes memory grow kills it instead of the machine), raw socket clients,
and an in-process server over a small pipeline stand-in for the attacks that only need the API.

Waits are for events (a line from the daemon, a reply) bounded by a hang guard; the ``wait_until``
fixture (tests/support/wallclock.py) polls a condition, for the tests marked realtime only. None is a
timed assertion."""

from __future__ import annotations

import concurrent.futures
import json
import os
import resource
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import IO, TypedDict, Unpack

import pytest

from riftd.api.server import Server
from riftd.core.contracts import ConfigChange, JsonObject, PipelineObserver, PoseObserver, PoseSnapshot
from riftd.core.logs import RateLimitedLog
from riftd.daemon.config import Config

HANG_GUARD_S = 20.0
#: Address space for a daemon child: ample for an idle replay daemon (numpy, the tracker, one capture),
#: far below what an amplification or bomb attack takes from a daemon whose memory it can grow.
DAEMON_AS_BYTES = 1536 * 1024 * 1024
#: Resident memory a daemon may reach during an attack (VmHWM), checked after it.
DAEMON_RSS_BOUND_BYTES = 160 * 1024 * 1024


class Raw:
    """A raw line client: send bytes, read JSON lines, each read bounded by a timeout."""

    def __init__(self, path: Path, timeout: float = HANG_GUARD_S):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout)
        self.sock.connect(str(path))
        self.rfile = self.sock.makefile("rb")
        self.ids = 0

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def line(self) -> bytes:
        line = self.rfile.readline()
        if not line:
            raise ConnectionError("closed")
        return line

    def read(self) -> JsonObject:
        msg = json.loads(self.line())
        assert isinstance(msg, dict), msg
        return msg

    def request(self, method: str, params: JsonObject | None = None) -> JsonObject:
        self.ids += 1
        req: JsonObject = {"jsonrpc": "2.0", "id": self.ids, "method": method}
        if params is not None:
            req["params"] = params
        self.send(json.dumps(req).encode() + b"\n")
        while True:
            msg = self.read()
            if "id" in msg:
                return msg

    def close(self) -> None:
        self.rfile.close()
        self.sock.close()


MakeRaw = Callable[..., Raw]


@pytest.fixture
def raw() -> Iterator[MakeRaw]:
    opened: list[Raw] = []

    def make(path: Path, timeout: float = HANG_GUARD_S) -> Raw:
        c = Raw(path, timeout)
        opened.append(c)
        return c

    yield make
    for c in opened:
        c.close()


def limit_child(as_bytes: int | None = None, fsize: int | None = None) -> Callable[[], None]:
    """A preexec_fn: an address-space limit, and a file-size limit that makes writes past it fail
    with EFBIG (SIGXFSZ ignored), the unprivileged stand-in for a full disk."""

    def apply() -> None:
        if as_bytes is not None:
            resource.setrlimit(resource.RLIMIT_AS, (as_bytes, as_bytes))
        if fsize is not None:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))

    return apply


class Daemon:
    """``riftd`` in a child process. Its stderr is copied line by line to a file by a thread, which
    also says when the daemon announces that it serves (``riftd: serving on ...``) or exits."""

    SERVING = b"riftd: serving on "

    def __init__(
        self, tmp: Path, args: list[str], *, as_bytes: int = DAEMON_AS_BYTES, fsize: int | None = None
    ):
        self.tmp = tmp
        self.socket = tmp / "riftd" / "riftd.sock"  # the default under XDG_RUNTIME_DIR=tmp
        self.stderr_path = tmp / "daemon.stderr"
        self.serving = threading.Event()
        self._news = threading.Event()  # set when it serves, or when its stderr ends (it exited)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "riftd", *args],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            env=child_env(tmp),
            preexec_fn=limit_child(as_bytes, fsize),
        )
        assert self.proc.stderr is not None
        self._copier = threading.Thread(target=self._copy, args=(self.proc.stderr,), daemon=True)
        self._copier.start()

    def _copy(self, err: IO[bytes]) -> None:
        with open(self.stderr_path, "wb") as out:
            for line in err:
                out.write(line)
                out.flush()
                if line.startswith(self.SERVING):
                    self.serving.set()
                    self._news.set()
        self._news.set()

    def wait_serving(self) -> None:
        """Until the daemon says it serves; a daemon that exits first fails the test with its stderr."""
        if not self._news.wait(HANG_GUARD_S):
            pytest.fail("timed out waiting for the daemon to serve")
        if not self.serving.is_set():
            self._copier.join(HANG_GUARD_S)
            pytest.fail(f"daemon exited {self.proc.wait(HANG_GUARD_S)}: {self.stderr()[-2000:]}")

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace") if self.stderr_path.exists() else ""

    def peak_rss(self) -> int:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
        raise AssertionError("no VmHWM")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = HANG_GUARD_S) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._copier.join(HANG_GUARD_S)
        return self.proc.returncode


def child_env(tmp: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.update(
        XDG_RUNTIME_DIR=str(tmp),
        XDG_STATE_HOME=str(tmp / "state"),
        XDG_CONFIG_HOME=str(tmp / "config"),
        OPENBLAS_NUM_THREADS="1",
        OMP_NUM_THREADS="1",
        PYTHONFAULTHANDLER="1",
    )
    env.pop("RIFTD_SOCKET", None)
    return env


StartDaemon = Callable[..., Daemon]


@pytest.fixture
def daemon(tmp_path: Path) -> Iterator[StartDaemon]:
    started: list[Daemon] = []

    def start(*args: str, as_bytes: int = DAEMON_AS_BYTES, fsize: int | None = None) -> Daemon:
        d = Daemon(tmp_path, list(args), as_bytes=as_bytes, fsize=fsize)
        started.append(d)
        if "--serve" in args:
            d.wait_serving()
        return d

    yield start
    for d in started:
        d.stop()


# ----------------------------------------------------------------------------- in-process server


def bundled_config() -> Config:
    """The bundled defaults alone (no user file)."""
    return Config.load(None, user_file=Path("/nonexistent/riftd.toml"))


class StandInPipeline:
    """A PipelineView with fixed content: enough to attack the API alone. ``n_frames`` records of
    about 450 bytes each (large replies), one pose at t = 1 that changes only when a test publishes."""

    def __init__(
        self,
        n_frames: int = 1024,
        render_check: Callable[[str, Config], None] | None = None,
        config: Config | None = None,
    ):
        """``render_check``: the scene check ``config.set`` runs (with ``config``: the bundled
        defaults when None)."""
        self.config = config or bundled_config()
        self.frames = n_frames
        self._frames: list[JsonObject] = [
            {
                "index": i,
                "t": i / 75.0,
                "q": [1.0, 0.0, 0.0, 0.0],
                "rays": {"primary": 1000 + i},
                "pad": "x" * 400,
            }
            for i in range(n_frames)
        ]
        self.pose_snapshot: JsonObject | None = {
            "t": 1.0,
            "q": [1.0, 0.0, 0.0, 0.0],
            "angular_velocity": [0.0, 0.0, 0.0],
            "predicted": False,
        }
        self.render_check = render_check
        self.snapshots: list[Path] = []
        self.fail_status = False
        self.observers: list[PipelineObserver] = []

    def status(self) -> JsonObject:
        if self.fail_status:
            raise RuntimeError("status exploded")
        return {"source": "stand-in", "state": "connected", "samples": 1, "frames": self.frames}

    def state(self) -> str:
        return "connected"

    def config_get(self, key: str | None = None) -> object:
        return self.config.get(key)

    def add_observer(self, observer: PipelineObserver) -> None:
        self.observers.append(observer)

    def publish(self, t: float) -> None:
        """What the pipeline's reader thread does for each fused batch: a new pose, then on_pose."""
        self.pose_snapshot = {"t": t, "q": [1.0, 0.0, 0.0, 0.0], "angular_velocity": [0.0, 0.0, 0.0]}
        snapshot = PoseSnapshot(t, t, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, "connected")
        for obs in self.observers:
            if isinstance(obs, PoseObserver):
                obs.on_pose(snapshot)

    def pose(self, at: float | None = None) -> JsonObject | None:
        if at is not None and abs(at) > 1e6:
            raise ValueError("at is too far from now")
        return self.pose_snapshot

    def stats(self) -> JsonObject:
        return {"frames": self.frames}

    def recent_frames(self, n: int) -> list[JsonObject]:
        return self._frames[-n:] if n > 0 else []

    def last_frame(self) -> JsonObject | None:
        return self._frames[-1] if self._frames else None

    def change_config(self, params: Mapping[str, object]) -> ConfigChange:
        scene = params.get("render.scene")
        if isinstance(scene, str) and self.render_check is not None:
            self.render_check(scene, self.config)
        first: concurrent.futures.Future[int] = concurrent.futures.Future()
        first.set_result(self.frames)  # a stand-in: the next frame it would make
        return ConfigChange(self.config.set(params), 0, first)

    def recenter(self) -> None:
        pass

    def request_snapshot(self, path: Path) -> concurrent.futures.Future[str]:
        fut: concurrent.futures.Future[str] = concurrent.futures.Future()
        self.snapshots.append(Path(path))
        fut.set_result(str(path))
        return fut


class ServerArgs(TypedDict, total=False):
    """What a test may ask of the in-process server (the rest as Server's defaults)."""

    max_clients: int
    faults: RateLimitedLog


Served = tuple[Server, Path, StandInPipeline]
Serve = Callable[..., Served]


@pytest.fixture
def served(tmp_path: Path) -> Iterator[Serve]:
    """An in-process Server over a StandInPipeline; ``served(pipeline, **ServerArgs)`` gives (server,
    socket path, pipeline)."""
    made: list[Server] = []

    def make(pipeline: StandInPipeline | None = None, **kw: Unpack[ServerArgs]) -> Served:
        pipe = pipeline or StandInPipeline()
        path = tmp_path / "run" / f"s{len(made)}.sock"
        srv = Server(pipe, path, snapshot_dir=tmp_path / "snaps", **kw)
        srv.start()
        made.append(srv)
        return srv, path, pipe

    yield make
    for srv in made:
        srv.stop()
