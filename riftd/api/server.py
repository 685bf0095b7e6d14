"""The socket API's server: JSON-RPC 2.0, one UTF-8 JSON object per ``\\n``-terminated line, on a Unix
stream socket (docs/api.md is the reference). This module is its lifecycle: the listening socket, the
event-loop thread, start and stop, and the accept loop.

Shape (as in Monado's IPC server): one asyncio loop on its own thread serves every client, so nothing a
client does can stall the reader or the frame thread; handlers only read snapshots the pipeline
publishes or take the tracker lock for a few microseconds. The server sees the daemon only as a
:class:`riftd.core.contracts.PipelineView`. The parts: who is admitted (riftd.api.admission), one
client's connection (riftd.api.connection), the framing and dispatch (riftd.api.rpc), the methods
(riftd.api.methods), the subscriptions (riftd.api.subscriptions), the socket file, its directory and
lock (riftd.api.unix_socket).
"""

from __future__ import annotations

import asyncio
import collections
import logging
import socket
import threading
from collections.abc import Coroutine
from dataclasses import dataclass
from pathlib import Path

from riftd.api import rpc
from riftd.api.admission import REAP_INTERVAL_S, Admission, reap
from riftd.api.connection import Connection
from riftd.api.methods import Methods, default_snapshot_dir
from riftd.api.shm import PoseShmWriter
from riftd.api.unix_socket import SocketPath
from riftd.core import paths
from riftd.core.contracts import PipelineView
from riftd.core.errors import ConfigError
from riftd.core.logs import RateLimitedLog

__all__ = ["ACCEPTS_PER_TURN", "Server", "Settings"]

log = logging.getLogger("riftd.api.server")

ACCEPTS_PER_TURN = 16  # connections accepted per loop turn before the loop serves the others
ACCEPT_PAUSE_S = 0.1  # accepts pause this long when the process is out of descriptors or memory
START_TIMEOUT_S = 10.0  # how long start() waits for the loop thread to listen
STOP_TIMEOUT_S = 5.0  # how long stop() waits for the loop thread to end
CLOSE_WAIT_S = 1.0  # how long the loop waits for its connections to close when stopping


@dataclass(frozen=True)
class Settings:
    """The server's part of the configuration (``[server]``, and ``[render] snapshot_dir``)."""

    max_clients: int
    status_rate_hz: float
    connect_rate_hz: float
    insecure_socket_dir: bool
    snapshot_dir: Path
    limits: rpc.Limits

    @classmethod
    def from_view(
        cls,
        view: PipelineView,
        *,
        max_clients: int | None = None,
        max_line_bytes: int | None = None,
        status_rate_hz: float | None = None,
        snapshot_dir: Path | None = None,
        insecure_socket_dir: bool | None = None,
    ) -> Settings:
        """The pipeline's configuration, with the arguments given (not None, not 0) in its place."""
        return cls(
            max_clients=max_clients or _int(view, "server.max_clients"),
            status_rate_hz=status_rate_hz or _float(view, "server.status_rate_hz"),
            connect_rate_hz=_float(view, "server.connect_rate_hz"),
            insecure_socket_dir=(
                _bool(view, "server.insecure_socket_dir")
                if insecure_socket_dir is None
                else insecure_socket_dir
            ),
            snapshot_dir=(
                Path(snapshot_dir)
                if snapshot_dir
                else default_snapshot_dir(_str(view, "render.snapshot_dir"))
            ),
            limits=rpc.Limits(
                max_line_bytes=max_line_bytes or _int(view, "server.max_line_bytes"),
                max_batch=_int(view, "server.max_batch"),
                max_reply_bytes=_int(view, "server.max_reply_bytes"),
            ),
        )


def _int(view: PipelineView, key: str) -> int:
    v = view.config_get(key)
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(key, f"the server needs an integer here, got {v!r}")
    return v


def _float(view: PipelineView, key: str) -> float:
    v = view.config_get(key)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ConfigError(key, f"the server needs a number here, got {v!r}")
    return float(v)


def _bool(view: PipelineView, key: str) -> bool:
    v = view.config_get(key)
    if not isinstance(v, bool):
        raise ConfigError(key, f"the server needs true or false here, got {v!r}")
    return v


def _str(view: PipelineView, key: str) -> str:
    v = view.config_get(key)
    if not isinstance(v, str):
        raise ConfigError(key, f"the server needs a string here, got {v!r}")
    return v


class Server:
    """Serves a pipeline's view on a Unix socket from its own thread (``start``/``stop``).

    ``listen_sock``: a listening socket handed over (systemd's), served instead of binding
    ``socket_path``. ``pose_channel``: the shared-memory pose writer served beside the socket, which
    ``status`` names. ``faults``: where client faults are counted and logged, rate-limited (by default
    on this module's logger and the monotonic clock). The other keyword arguments given (not None)
    replace the configuration's values.
    """

    def __init__(
        self,
        view: PipelineView,
        socket_path: Path | None = None,
        *,
        listen_sock: socket.socket | None = None,
        max_clients: int | None = None,
        max_line_bytes: int | None = None,
        status_rate_hz: float | None = None,
        snapshot_dir: Path | None = None,
        insecure_socket_dir: bool | None = None,
        pose_channel: PoseShmWriter | None = None,
        faults: RateLimitedLog | None = None,
    ):
        self.view = view
        self.settings = Settings.from_view(
            view,
            max_clients=max_clients,
            max_line_bytes=max_line_bytes,
            status_rate_hz=status_rate_hz,
            snapshot_dir=snapshot_dir,
            insecure_socket_dir=insecure_socket_dir,
        )
        self.socket_path = Path(socket_path) if socket_path else None
        self._listen_sock = listen_sock
        self._owned_path: SocketPath | None = None
        self.limits = self.settings.limits
        self.faults = RateLimitedLog(log) if faults is None else faults
        self.loop: asyncio.AbstractEventLoop = asyncio.new_event_loop()
        self.admission = Admission(
            self.settings.max_clients, self.settings.connect_rate_hz, self.faults, self.loop.time
        )
        self.connections: set[Connection] = set()
        self.methods = Methods(
            view,
            self.loop,
            limits=self.limits,
            snapshot_dir=self.settings.snapshot_dir,
            status_rate_hz=self.settings.status_rate_hz,
            clients=lambda: len(self.connections),
            socket_label=lambda: str(self.socket_path) if self.socket_path else "systemd",
            pose_channel=pose_channel,
        )
        self.subscriptions = self.methods.subscriptions
        self.handlers = self.methods.table()
        self.requests = 0
        #: set to a deque to record each request's handling time (parse, answer, hand to the socket):
        #: the daemon's own share of a request's latency, for `riftd bench serve`
        self.handle_times: collections.deque[float] | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._stopped = asyncio.Event()
        self._reaper: asyncio.TimerHandle | None = None
        self._accept_resume: asyncio.TimerHandle | None = None

    # lifecycle -------------------------------------------------------------------
    def start(self) -> None:
        """Bind (or adopt the systemd socket) in the caller's thread so errors surface here, then serve."""
        if self._listen_sock is None:
            if self.socket_path is None:
                self.socket_path = paths.default_socket()
            self._owned_path = SocketPath(self.socket_path, insecure=self.settings.insecure_socket_dir)
            self._listen_sock = self._owned_path.bind()
        self.view.add_observer(self.subscriptions)  # on_pose: poses go to subscribers as they are fused
        self._thread = threading.Thread(target=self._run, name="riftd-server", daemon=True)
        self._thread.start()
        self._ready.wait(START_TIMEOUT_S)

    @property
    def thread_id(self) -> int | None:
        """The server thread's native id (its priority is raised by TID), None before ``start``."""
        thread = self._thread
        return None if thread is None else thread.native_id

    def stop(self) -> None:
        """Stop serving, close clients, remove the socket and the lock (not a systemd-owned socket)."""
        if self._thread is not None and self._thread.is_alive():
            self.loop.call_soon_threadsafe(self._stopped.set)
            self._thread.join(STOP_TIMEOUT_S)
        if self._owned_path is not None:
            if self._listen_sock is not None:
                self._listen_sock.close()
            self._owned_path.release()
            self._owned_path = None

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        try:
            self.loop.run_until_complete(self._main())
        finally:
            self.loop.close()

    async def _main(self) -> None:
        assert self._listen_sock is not None
        self._listen_sock.setblocking(False)
        self.loop.add_reader(self._listen_sock.fileno(), self._accept)
        self._reaper = self.loop.call_later(REAP_INTERVAL_S, self._reap_tick)
        self._ready.set()
        log.info("serving", extra={"fields": {"socket": str(self.socket_path or "systemd fd 3")}})
        await self._stopped.wait()
        self.subscriptions.cancel()
        for handle in (self._reaper, self._accept_resume):
            if handle is not None:
                handle.cancel()
        self.loop.remove_reader(self._listen_sock.fileno())
        for c in list(self.connections):
            c.closing = True
            if c.transport is not None:
                c.transport.close()
        deadline = self.loop.time() + CLOSE_WAIT_S
        while self.connections and self.loop.time() < deadline:
            await asyncio.sleep(0.01)
        await self._cancel_tasks()

    async def _cancel_tasks(self) -> None:
        """End every task still running (a request waiting on a snapshot, a connection being attached):
        a loop closed with pending tasks destroys them, and asyncio logs each ("Task was destroyed but
        it is pending!"). Their clients are already disconnected."""
        me = asyncio.current_task()
        tasks = [t for t in asyncio.all_tasks(self.loop) if t is not me and not t.done()]
        for task in tasks:
            task.cancel()
        if tasks:
            await asyncio.gather(*tasks, return_exceptions=True)

    # the accept loop ---------------------------------------------------------------
    def _accept(self) -> None:
        """Accept up to ACCEPTS_PER_TURN connections; refuse the ones not admitted before any
        transport exists (a connect/close storm must not cost the other clients their turns)."""
        assert self._listen_sock is not None
        for _ in range(ACCEPTS_PER_TURN):
            try:
                sock, _addr = self._listen_sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # EMFILE, ENFILE, ENOBUFS: out of descriptors or memory for now
                self.faults("accept_failed", f"accept failed: {exc.strerror or exc}; pausing accepts 100 ms")
                self._pause_accepting(ACCEPT_PAUSE_S)
                return
            peer = self.admission.admit(sock, self.connections)
            if peer is not None:
                conn = Connection(self, peer, sock)
                self.connections.add(conn)
                self.loop.create_task(self._attach(conn, sock))

    def _pause_accepting(self, seconds: float) -> None:
        assert self._listen_sock is not None
        fd = self._listen_sock.fileno()
        self.loop.remove_reader(fd)

        def resume() -> None:
            self._accept_resume = None
            self.loop.add_reader(fd, self._accept)

        self._accept_resume = self.loop.call_later(seconds, resume)

    async def _attach(self, conn: Connection, sock: socket.socket) -> None:
        try:
            await self.loop.connect_accepted_socket(lambda: conn, sock)
        except OSError as exc:
            self.forget(conn)
            sock.close()
            self.faults("attach_failed", f"could not set up a connection: {exc}")

    def _reap_tick(self) -> None:
        reap(self.connections)
        self._reaper = self.loop.call_later(REAP_INTERVAL_S, self._reap_tick)

    # what a connection asks of its server --------------------------------------------
    def forget(self, conn: Connection) -> None:
        self.connections.discard(conn)
        self.subscriptions.forget(conn)

    def dispatch(self, conn: Connection, req: object) -> rpc.Reply | Coroutine[object, None, rpc.Reply]:
        """One request value -> a reply, None (a notification), or a coroutine giving either."""
        self.requests += 1
        return rpc.dispatch(conn, req, self.handlers, self._handler_failed)

    def _handler_failed(self, method: str, exc: Exception) -> None:
        self.faults("handler_failed", f"handler {method} failed", logging.ERROR, exc_info=exc)
