"""The socket API: JSON-RPC 2.0, one UTF-8 JSON object per ``\\n``-terminated line, on a Unix stream
socket (docs/api.md is the reference).

Shape (as in Monado's IPC server): one asyncio loop on its own thread serves every client, so nothing a
client does can stall the reader or the frame thread; handlers only read snapshots the pipeline
publishes or take the tracker lock for a few microseconds. Safety: each peer's uid is checked with
SO_PEERCRED (the socket file itself, its directory and lock: riftd.api.unix_socket). Slow clients: responses apply
backpressure (we stop reading a client whose replies it does not read), and subscriptions keep only
the latest message per topic while its socket buffer is full (queue of one, with a dropped count),
so no client can make the daemon's memory grow.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import json
import logging
import math
import os
import re
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

from riftd import PROTOCOL_VERSION, __version__
from riftd.api.unix_socket import ServerError, SocketPath, sd_notify, systemd_listen_socket
from riftd.core import paths
from riftd.core.errors import ConfigError
from riftd.core.logs import RateLimitedLog
from riftd.tracking.history import PoseOutOfWindow

__all__ = ["RpcError", "Server", "ServerError", "peer_credentials", "sd_notify", "systemd_listen_socket"]

log = logging.getLogger("riftd.api.server")

PARSE_ERROR, INVALID_REQUEST, METHOD_NOT_FOUND, INVALID_PARAMS, INTERNAL_ERROR = (
    -32700,
    -32600,
    -32601,
    -32602,
    -32603,
)
SERVER_ERROR, PERMISSION_DENIED, TOO_MANY_CLIENTS, LINE_TOO_LONG = -32000, -32001, -32002, -32003

TOPICS = {"pose": "pose", "frames": "frame", "status": "status"}  # topic -> notification method
DEFAULT_RATE_HZ = {"pose": 60.0, "frames": 75.0, "status": 1.0}
MAX_RATE_HZ = 1000.0
#: A pose subscription's rate limit is a token bucket this deep: poses come at the sample rate with
#: jitter, so a subscriber at the sample rate gets every one, and none gets more than rate_hz x T + 2
#: in any T seconds.
POSE_BURST = 2.0
LINES_PER_TURN = 32  # requests answered per client before the loop serves the others
WRITE_HIGH_WATER = 256 * 1024  # unread reply bytes a client may hold before we stop reading it
ACCEPTS_PER_TURN = 16  # connections accepted per loop turn before the loop serves the others
REAP_INTERVAL_S = 1.0  # how often connections whose reading is paused are checked for a hang-up
FRAMES_PER_CHUNK = 32  # frame records serialised per loop turn (each turn well under a millisecond)
CONFIG_SET_TIMEOUT_S = 10.0  # a config.set that loads a scene runs off the loop, for at most this long
#: How long config.set waits for the first frame made with its settings before answering null.
APPLIES_WAIT_S = 2.0
SNAPSHOT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}\.png")


class RawJson:
    """A result already serialised to JSON bytes."""

    __slots__ = ("data",)

    def __init__(self, data: bytes):
        self.data = data


class RpcError(Exception):
    def __init__(self, code: int, message: str, data: Any = None):
        super().__init__(message)
        self.code, self.message, self.data = code, message, data


def peer_credentials(sock: socket.socket) -> tuple[int, int, int]:
    """(pid, uid, gid) of the process at the other end of a Unix socket (Linux SO_PEERCRED)."""
    raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    return struct.unpack("3i", raw)


def _dumps(obj: Any) -> bytes:
    try:
        text = json.dumps(obj, separators=(",", ":"), allow_nan=False)
    except ValueError:  # NaN/Inf somewhere: JSON has no such numbers, send null instead
        text = json.dumps(json_safe(obj), separators=(",", ":"))
    return text.encode() + b"\n"


def json_safe(v: Any) -> Any:
    """``v`` with every NaN/Inf float replaced by None: strict JSON has no such numbers."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_safe(x) for x in v]
    return v


def _error(id_: Any, code: int, message: str, data: Any = None) -> dict[str, Any]:
    err: dict[str, Any] = {"code": code, "message": message}
    if data is not None:
        err["data"] = data
    return {"jsonrpc": "2.0", "id": id_, "error": err}


# ----------------------------------------------------------------------------- connections


class _Subscription:
    __slots__ = (
        "conn",
        "delivered",
        "dropped",
        "last_key",
        "next_due",
        "period",
        "rate",
        "t_tokens",
        "tokens",
        "topic",
    )

    def __init__(self, conn: Connection, topic: str, rate_hz: float, now: float):
        self.conn, self.topic = conn, topic
        self.rate = rate_hz
        self.period = 1.0 / rate_hz
        self.next_due = now  # frames and status: the ticker's schedule
        self.tokens, self.t_tokens = 1.0, now  # pose: the token bucket (POSE_BURST deep)
        self.delivered = 0
        self.dropped = 0
        self.last_key: Any = None

    def admit(self, now: float) -> float:
        """Pose topic: 0 if a message may go now (the token is taken), else the seconds until one may."""
        self.tokens = min(POSE_BURST, self.tokens + (now - self.t_tokens) * self.rate)
        self.t_tokens = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return 0.0
        return (1.0 - self.tokens) / self.rate


class Connection(asyncio.Protocol):
    """One client. Answers its lines in order, one at a time, and holds one pending message per topic.

    It reads only while it can answer: never while its replies are unread (``paused``: the socket
    buffer is over the high-water mark), while an asynchronous reply is being produced (``busy``), or
    while it waits for its next turn (``scheduled``). So a client that sends and never reads costs at
    most one reply plus the socket buffer, however much it sends.
    """

    def __init__(self, server: Server, peer: tuple[int, int, int], sock: socket.socket | None):
        self.server = server
        self.peer = peer
        self.sock = sock  # the accepted socket, polled for a hang-up while reading is paused
        self.transport: asyncio.Transport | None = None
        self.buf = bytearray()
        self.paused = False
        self.busy = False
        self.scheduled = False
        self.reading = True
        self.eof = False
        self.closing = False
        self.pending: dict[str, tuple[bytes, _Subscription]] = {}  # topic -> newest undelivered message
        self.subs: dict[str, _Subscription] = {}

    # asyncio.Protocol ---------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        transport.set_write_buffer_limits(high=WRITE_HIGH_WATER)
        if self.closing:  # hung up (reaped) before the transport existed
            transport.abort()

    def connection_lost(self, exc: Exception | None) -> None:
        self.closing = True
        self.server.forget(self)
        self.pending.clear()

    def pause_writing(self) -> None:
        self.paused = True
        self._update_reading()

    def resume_writing(self) -> None:
        self.paused = False
        if self.transport is None or self.closing:
            return
        pending, self.pending = self.pending, {}
        for data, sub in pending.values():
            self.transport.write(data)
            sub.delivered += 1
        self._process()

    def data_received(self, data: bytes) -> None:
        if self.closing:
            return
        self.buf += data
        if not self.scheduled:
            self._process()

    def eof_received(self) -> bool:
        """The client finished sending: answer what it sent (a last line may lack its newline),
        then close. True keeps the transport open until then."""
        self.eof = True
        if not self.scheduled:
            self._process()
        return True

    # ------------------------------------------------------------------------
    def _ready(self) -> bool:
        return not (self.closing or self.paused or self.busy)

    def _process(self) -> None:
        """Answer the complete lines in the buffer, at most LINES_PER_TURN before letting the other
        clients have the loop (a client pipelining thousands of requests cannot hog it)."""
        self.scheduled = False
        limit = self.server.max_line_bytes
        for _ in range(LINES_PER_TURN):
            if not self._ready():
                break
            nl = self.buf.find(b"\n")
            if nl < 0:
                if len(self.buf) > limit:
                    self._too_long()
                    return
                if self.eof:
                    self._finish_eof()
                break
            if nl > limit:
                self._too_long()
                return
            line = bytes(self.buf[:nl])
            del self.buf[: nl + 1]
            self._handle_line(line)
        else:
            if self._ready():  # the turn is used up: continue after the other clients
                self.scheduled = True
                self.server.loop.call_soon(self._process)
        self._update_reading()

    def _finish_eof(self) -> None:
        line, self.buf = bytes(self.buf), bytearray()
        if line.strip():
            self._handle_line(line)
        if not self.busy and not self.closing and self.transport is not None:
            self.closing = True
            self.transport.close()  # after the buffered replies are written

    def _update_reading(self) -> None:
        if self.transport is None or self.closing or self.eof:
            return
        want = self._ready() and not self.scheduled
        if want != self.reading:
            self.reading = want
            if want:
                self.transport.resume_reading()
            else:
                self.transport.pause_reading()

    def hang_up(self) -> None:
        """The peer is gone (found by the reaper while reading was paused): drop it now."""
        self.closing = True
        self.server.forget(self)
        if self.transport is not None:
            self.transport.abort()

    def _refuse(self, code: int, message: str) -> None:
        self.closing = True
        if self.transport is not None:
            self.transport.write(_dumps(_error(None, code, message)))
            self.transport.close()

    def _too_long(self) -> None:
        self.server.faults("line_too_long", "a client sent a line over the limit; disconnected")
        self.buf.clear()
        self._refuse(LINE_TOO_LONG, f"request line longer than {self.server.max_line_bytes} bytes; closing")

    def send(self, data: bytes) -> None:
        if self.transport is not None and not self.closing:
            self.transport.write(data)

    def notify(self, topic: str, data: bytes, sub: _Subscription) -> None:
        if self.closing:
            return
        if self.paused:
            if topic in self.pending:
                sub.dropped += 1
            self.pending[topic] = (data, sub)
            return
        self.send(data)
        sub.delivered += 1

    def _handle_line(self, line: bytes) -> None:
        times = self.server.handle_times
        if times is None:
            self._answer(line)
            return
        t0 = time.perf_counter()
        self._answer(line)
        times.append(time.perf_counter() - t0)

    def _answer(self, line: bytes) -> None:
        if not line.strip():
            return
        try:
            req = parse_line(line)
        except ValueError as exc:
            self.server.faults("parse_error", "a client sent a line that is not UTF-8 JSON", logging.INFO)
            self.send(_dumps(_error(None, PARSE_ERROR, f"parse error: {exc}")))
            return
        if isinstance(req, list):
            limit = self.server.max_batch
            if not req:
                self.send(_dumps(_error(None, INVALID_REQUEST, "invalid request: empty batch")))
            elif len(req) > limit:
                self.server.faults("batch_too_long", f"refused a batch of {len(req)} requests", logging.INFO)
                self.send(
                    _dumps(
                        _error(
                            None,
                            INVALID_REQUEST,
                            f"invalid request: a batch of {len(req)} requests is over the limit of {limit} "
                            "([server] max_batch); send fewer per batch",
                            {"limit": limit, "max_batch": limit},
                        )
                    )
                )
            else:
                self._start(self._batch(req))
            return
        result = self.server.dispatch(self, req)
        if asyncio.iscoroutine(result):
            self._start(self._finish(result))
        elif isinstance(result, bytes):
            self.send(result)
        elif result is not None:
            self.send(_dumps(result))

    def _start(self, coro: Coroutine[Any, Any, None]) -> None:
        """Run an asynchronous reply; this connection answers nothing else until it is sent."""
        self.busy = True
        task = self.server.loop.create_task(coro)
        task.add_done_callback(self._done)

    def _done(self, task: asyncio.Task[None]) -> None:
        self.busy = False
        if not task.cancelled() and task.exception() is not None:
            self.server.faults("reply_failed", f"a reply failed: {task.exception()!r}", logging.ERROR)
        if not self.closing and not self.scheduled:
            self._process()

    async def _finish(self, coro: Any) -> None:
        reply = await coro
        if isinstance(reply, bytes):
            self.send(reply)
        elif reply is not None:
            self.send(_dumps(reply))

    async def _batch(self, reqs: list[Any]) -> None:
        """Each element is answered and serialised on its own loop turn (the other clients go in
        between); the batch's reply stays under [server] max_reply_bytes: elements past it get an
        error instead of their result."""
        parts: list[bytes] = []
        total, budget = 2, self.server.max_reply_bytes
        for r in reqs:
            out = self.server.dispatch(self, r)
            if asyncio.iscoroutine(out):
                out = await out
            else:
                await asyncio.sleep(0)
            if self.closing:
                return
            if out is None:
                continue
            data = (out if isinstance(out, bytes) else _dumps(out)).rstrip(b"\n")
            if total + len(data) + 1 > budget:
                data = _dumps(_reply_too_large(_request_id(r), total + len(data) + 1, budget)).rstrip(b"\n")
            total += len(data) + 1
            parts.append(data)
        if parts:
            self.send(b"[" + b",".join(parts) + b"]\n")


def _reply(id_: Any, result: Any) -> Any:
    """The reply to a request: a dict to serialise, or bytes when the result is pre-serialised (the
    pose hot path: spliced in, not encoded again; an integer id, the usual kind, without json)."""
    if isinstance(result, RawJson):
        ident = b"%d" % id_ if type(id_) is int else json.dumps(id_).encode()
        return b'{"jsonrpc":"2.0","id":%s,"result":%s}\n' % (ident, result.data)
    return {"jsonrpc": "2.0", "id": id_, "result": result}


def parse_line(line: bytes) -> Any:
    """One request line -> a JSON value; ValueError says what is wrong. Strict JSON: no NaN or
    Infinity (a reply echoing such an id would not be JSON), bounded nesting, bounded integers."""
    try:
        return _DECODER.decode(line.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ValueError(f"not UTF-8 (byte {exc.start}: {exc.reason})") from None
    except RecursionError:
        raise ValueError("nested too deeply") from None
    except ValueError as exc:  # JSONDecodeError, and int() refusing a number of thousands of digits
        raise ValueError(str(exc)) from None


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


# Made once: json.loads with any option builds a new decoder on every call.
_DECODER = json.JSONDecoder(parse_constant=_no_constant)


def _request_id(req: Any) -> Any:
    id_ = req.get("id") if isinstance(req, dict) else None
    return id_ if _valid_id(id_) else None


def _valid_id(id_: Any) -> bool:
    return id_ is None or (isinstance(id_, str | int | float) and not isinstance(id_, bool))


def _reply_too_large(id_: Any, size: int, budget: int) -> dict[str, Any]:
    return _error(
        id_,
        INVALID_PARAMS,
        f"invalid params: the reply would be {size} bytes, over the limit of {budget} "
        "([server] max_reply_bytes); ask for less (e.g. a smaller frames last, fewer per batch)",
        {"limit": budget, "size": size},
    )


def _refuse_raw(sock: socket.socket, code: int, message: str) -> None:
    """Answer a connection that is not admitted with one error line and close it, without the cost
    of a transport (this path runs for every refused connect, so it stays cheap)."""
    try:
        sock.setblocking(False)
        sock.send(_dumps(_error(None, code, message)))
    except OSError:
        pass
    sock.close()


class _ConnectRate:
    """Token bucket per uid: at most ``rate_hz`` new connections per second, bursts of ``burst``."""

    def __init__(self, rate_hz: float, burst: float):
        self.rate, self.burst = rate_hz, burst
        self.buckets: dict[int, tuple[float, float]] = {}  # uid -> (tokens, time)

    def allow(self, uid: int, now: float) -> bool:
        tokens, then = self.buckets.get(uid, (self.burst, now))
        tokens = min(self.burst, tokens + (now - then) * self.rate)
        ok = tokens >= 1.0
        self.buckets[uid] = (tokens - 1.0 if ok else tokens, now)
        return ok


# ----------------------------------------------------------------------------- the server


class Server:
    """Serves a Pipeline on a Unix socket from its own thread (``start``/``stop``)."""

    def __init__(
        self,
        pipeline: Any,
        socket_path: Path | None = None,
        *,
        listen_sock: socket.socket | None = None,
        max_clients: int | None = None,
        max_line_bytes: int | None = None,
        status_rate_hz: float | None = None,
        snapshot_dir: Path | None = None,
        insecure_socket_dir: bool | None = None,
    ):
        cfg = pipeline.config
        self.pipeline = pipeline
        self.socket_path = Path(socket_path) if socket_path else None
        self._listen_sock = listen_sock
        self._owned_path: SocketPath | None = None
        self.max_clients = max_clients or cfg["server.max_clients"]
        self.max_line_bytes = max_line_bytes or cfg["server.max_line_bytes"]
        self.status_rate_hz = status_rate_hz or cfg["server.status_rate_hz"]
        self.insecure_socket_dir = (
            cfg["server.insecure_socket_dir"] if insecure_socket_dir is None else insecure_socket_dir
        )
        self.snapshot_dir = Path(snapshot_dir) if snapshot_dir else _snapshot_dir(cfg["render.snapshot_dir"])
        self.max_batch: int = cfg["server.max_batch"]
        self.max_reply_bytes: int = cfg["server.max_reply_bytes"]
        rate = cfg["server.connect_rate_hz"]
        self._connect_rate = _ConnectRate(rate, max(rate, float(self.max_clients)))
        self.faults = RateLimitedLog(log)
        self.connections: set[Connection] = set()
        self.subscriptions: set[_Subscription] = set()
        self.pose_subscribers = 0  # read by the reader thread's on_pose: wake the loop only if any
        self._pose_wake_pending = False  # a _pose_tick is queued (set by on_pose, cleared by the tick)
        self._pose_retry: asyncio.TimerHandle | None = None
        self.loop: asyncio.AbstractEventLoop = asyncio.new_event_loop()
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._stopped = asyncio.Event()
        self._timer: asyncio.Handle | None = None
        self._reaper: asyncio.Handle | None = None
        self._accept_resume: asyncio.Handle | None = None
        self._pose_cache: tuple[dict, bytes] | None = None
        self._started = time.monotonic()
        self.requests = 0
        #: set to a deque to record each request's handling time (parse, answer, hand to the socket):
        #: the daemon's own share of a request's latency, for `riftd bench serve`
        self.handle_times: collections.deque[float] | None = None
        self.methods: dict[str, Callable[[Connection, dict[str, Any]], Any]] = {
            "version": self.m_version,
            "status": self.m_status,
            "pose": self.m_pose,
            "stats": self.m_stats,
            "frames": self.m_frames,
            "config.get": self.m_config_get,
            "config.set": self.m_config_set,
            "recenter": self.m_recenter,
            "snapshot": self.m_snapshot,
            "subscribe": self.m_subscribe,
            "unsubscribe": self.m_unsubscribe,
        }

    # lifecycle -------------------------------------------------------------------
    def start(self) -> None:
        """Bind (or adopt the systemd socket) in the caller's thread so errors surface here, then serve."""
        if self._listen_sock is None:
            if self.socket_path is None:
                self.socket_path = paths.default_socket()
            self._owned_path = SocketPath(self.socket_path, insecure=self.insecure_socket_dir)
            self._listen_sock = self._owned_path.bind()
        self.pipeline.add_observer(self)  # on_pose: poses go to subscribers as they are fused
        self._thread = threading.Thread(target=self._run, name="riftd-server", daemon=True)
        self._thread.start()
        self._ready.wait(10)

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
        for handle in (self._timer, self._reaper, self._accept_resume, self._pose_retry):
            if handle is not None:
                handle.cancel()
        self.loop.remove_reader(self._listen_sock.fileno())
        for c in list(self.connections):
            c.closing = True
            if c.transport is not None:
                c.transport.close()
        deadline = self.loop.time() + 1.0
        while self.connections and self.loop.time() < deadline:
            await asyncio.sleep(0.01)

    # admission -------------------------------------------------------------------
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
                self._pause_accepting(0.1)
                return
            self._admit(sock)

    def _pause_accepting(self, seconds: float) -> None:
        assert self._listen_sock is not None
        fd = self._listen_sock.fileno()
        self.loop.remove_reader(fd)

        def resume() -> None:
            self._accept_resume = None
            self.loop.add_reader(fd, self._accept)

        self._accept_resume = self.loop.call_later(seconds, resume)

    def _admit(self, sock: socket.socket) -> None:
        try:
            peer = peer_credentials(sock)
        except OSError as exc:
            _refuse_raw(sock, PERMISSION_DENIED, f"cannot read peer credentials: {exc}")
            return
        pid, uid, _gid = peer
        if uid != os.getuid():
            self.faults("foreign_uid", f"refused a connection from uid {uid} (pid {pid})")
            _refuse_raw(sock, PERMISSION_DENIED, "permission denied: riftd serves only its own user")
            return
        if not self._connect_rate.allow(uid, self.loop.time()):
            rate = self._connect_rate.rate
            self.faults("connect_rate", f"refused a connection from uid {uid}: over {rate:g} connects/s")
            _refuse_raw(
                sock,
                TOO_MANY_CLIENTS,
                f"too many new connections: over {rate:g} per second from uid {uid} "
                "([server] connect_rate_hz); keep one connection open, or retry later",
            )
            return
        if len(self.connections) >= self.max_clients:
            self.reap()
        if len(self.connections) >= self.max_clients:
            self.faults("too_many_clients", f"refused a client: {self.max_clients} connected")
            _refuse_raw(sock, TOO_MANY_CLIENTS, f"too many clients ({self.max_clients})")
            return
        conn = Connection(self, peer, sock)
        self.connections.add(conn)
        self.loop.create_task(self._attach(conn, sock))

    async def _attach(self, conn: Connection, sock: socket.socket) -> None:
        try:
            await self.loop.connect_accepted_socket(lambda: conn, sock)
        except OSError as exc:
            self.forget(conn)
            sock.close()
            self.faults("attach_failed", f"could not set up a connection: {exc}")

    def forget(self, conn: Connection) -> None:
        self.connections.discard(conn)
        for sub in conn.subs.values():
            self.subscriptions.discard(sub)
        conn.subs.clear()
        self._subscriptions_changed()

    def reap(self) -> int:
        """Drop connections whose peer has closed. A connection whose reading is paused (its replies
        unread, or waiting for its turn) would otherwise not notice, and keep its max_clients seat."""
        poller = select.poll()
        by_fd: dict[int, Connection] = {}
        for c in self.connections:
            fd = c.sock.fileno() if c.sock is not None else -1
            if fd >= 0 and not c.closing:
                poller.register(fd, select.POLLHUP | select.POLLERR)  # POLLHUP: both directions closed
                by_fd[fd] = c
        gone = [by_fd[fd] for fd, _ev in poller.poll(0) if fd in by_fd]
        for c in gone:
            c.hang_up()
        return len(gone)

    def _reap_tick(self) -> None:
        self.reap()
        self._reaper = self.loop.call_later(REAP_INTERVAL_S, self._reap_tick)

    def stop(self) -> None:
        """Stop serving, close clients, remove the socket and the lock (not a systemd-owned socket)."""
        if self._thread is not None and self._thread.is_alive():
            self.loop.call_soon_threadsafe(self._stopped.set)
            self._thread.join(5)
        if self._owned_path is not None:
            if self._listen_sock is not None:
                self._listen_sock.close()
            self._owned_path.release()
            self._owned_path = None

    # dispatch --------------------------------------------------------------------
    def dispatch(self, conn: Connection, req: Any) -> Any:
        """One request object -> a reply dict, None (notification), or a coroutine giving either."""
        self.requests += 1
        if not isinstance(req, dict):
            return _error(None, INVALID_REQUEST, "invalid request: expected a JSON object")
        id_ = req.get("id")
        is_notification = "id" not in req
        if not _valid_id(id_):
            return _error(None, INVALID_REQUEST, "invalid request: id must be a string, a number or null")
        if req.get("jsonrpc") != "2.0" or not isinstance(req.get("method"), str):
            return _error(
                id_,
                INVALID_REQUEST,
                'invalid request: needs "jsonrpc": "2.0" and a string "method"',
            )
        handler = self.methods.get(req["method"])
        if handler is None:
            return (
                None
                if is_notification
                else _error(
                    id_,
                    METHOD_NOT_FOUND,
                    f"method not found: {req['method']}",
                    {"methods": sorted(self.methods)},
                )
            )
        params = req.get("params", {})
        if params is None:
            params = {}
        if not isinstance(params, dict):
            return (
                None
                if is_notification
                else _error(id_, INVALID_PARAMS, "invalid params: expected an object (named params)")
            )
        try:
            result = handler(conn, params)
        except RpcError as exc:
            return None if is_notification else _error(id_, exc.code, exc.message, exc.data)
        except Exception as exc:
            self.faults("handler_failed", f"handler {req['method']} failed", logging.ERROR, exc_info=exc)
            return None if is_notification else _error(id_, INTERNAL_ERROR, f"internal error: {exc!r}")
        if asyncio.iscoroutine(result):
            return self._await_reply(id_, is_notification, result)
        if is_notification:
            return None
        return _reply(id_, result)

    async def _await_reply(self, id_: Any, is_notification: bool, coro: Any) -> Any:
        try:
            result = await coro
        except RpcError as exc:
            return None if is_notification else _error(id_, exc.code, exc.message, exc.data)
        except Exception as exc:
            return None if is_notification else _error(id_, SERVER_ERROR, str(exc))
        if is_notification:
            return None
        return _reply(id_, result)

    # methods ---------------------------------------------------------------------
    def m_version(self, conn: Connection, params: dict) -> dict:
        _no_params(params)
        return {"riftd": __version__, "protocol": PROTOCOL_VERSION}

    def m_status(self, conn: Connection, params: dict) -> dict:
        _no_params(params)
        return self._status()

    def _status(self) -> dict:
        st = self.pipeline.status()
        st["clients"] = len(self.connections)
        recording = getattr(getattr(self.pipeline, "source", None), "recording_status", None)
        if callable(recording):
            st["recording"] = recording()
        st["socket"] = str(self.socket_path) if self.socket_path else "systemd"
        return st

    def m_pose(self, conn: Connection, params: dict) -> dict | RawJson:
        _only(params, {"at"})
        at = _finite(params.get("at"))
        if at is _INVALID:
            raise RpcError(INVALID_PARAMS, "invalid params: at must be a finite number (device seconds)")
        try:
            pose = self.pipeline.pose(at)
        except PoseOutOfWindow as exc:  # the message and data name the window held
            raise RpcError(INVALID_PARAMS, f"invalid params: {exc}", exc.window()) from None
        except ValueError as exc:
            raise RpcError(INVALID_PARAMS, f"invalid params: {exc}") from None
        if pose is None:
            raise RpcError(
                SERVER_ERROR, f"no pose yet: no samples have arrived (state: {self.pipeline.state()})"
            )
        if at is None:
            return RawJson(self._pose_json(pose))
        return pose

    def _pose_json(self, pose: dict) -> bytes:
        """The newest pose serialised once, for every ``pose`` reply and notification made from it
        (the pipeline publishes a new dict per update, so identity says when it changed)."""
        cached = self._pose_cache
        if cached is None or cached[0] is not pose:
            cached = self._pose_cache = (pose, _dumps(pose)[:-1])
        return cached[1]

    def m_stats(self, conn: Connection, params: dict) -> dict:
        _no_params(params)
        return self.pipeline.stats()

    async def m_frames(self, conn: Connection, params: dict) -> RawJson:
        """Serialised FRAMES_PER_CHUNK records per loop turn, so a large ``last`` never holds the
        loop; the reply is bounded by [server] max_reply_bytes."""
        _only(params, {"last"})
        n = params.get("last", 10)
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise RpcError(INVALID_PARAMS, "invalid params: last must be a non-negative integer")
        frames = self.pipeline.recent_frames(min(n, 1 << 20))
        parts: list[bytes] = []
        size, budget = 2, self.max_reply_bytes - 64  # 64: room for the envelope
        for i in range(0, len(frames), FRAMES_PER_CHUNK):
            if i:
                await asyncio.sleep(0)
            chunk = _dumps(frames[i : i + FRAMES_PER_CHUNK])[1:-2]  # the elements, without [ ] and newline
            size += len(chunk) + 1
            if size > budget:
                raise RpcError(
                    INVALID_PARAMS,
                    f"invalid params: {len(frames)} frames would take over {budget} bytes "
                    f"([server] max_reply_bytes); ask for fewer (about {max(1, i)} fit)",
                    {"limit": self.max_reply_bytes},
                )
            parts.append(chunk)
        return RawJson(b"[" + b",".join(parts) + b"]")

    def m_config_get(self, conn: Connection, params: dict) -> Any:
        _only(params, {"key"})
        key = params.get("key")
        if key is not None and not isinstance(key, str):
            raise RpcError(INVALID_PARAMS, 'invalid params: key must be a string like "render.mode"')
        try:
            return self.pipeline.config.get(key)
        except ConfigError as exc:
            raise RpcError(
                INVALID_PARAMS, f"invalid params: {exc}", {"key": exc.key, "reason": exc.reason}
            ) from None

    async def m_config_set(self, conn: Connection, params: dict) -> dict:
        """Runs on a worker thread: a change of scene reads and parses a file, which must not hold
        the loop (the file itself is checked before it is opened: render_stage.read_scene_text)."""
        if not params:
            raise RpcError(INVALID_PARAMS, 'invalid params: nothing to set (e.g. {"render.mode": "full"})')
        work = self.loop.run_in_executor(None, self.pipeline.change_config, params)
        try:
            change = await asyncio.wait_for(work, CONFIG_SET_TIMEOUT_S)
        except TimeoutError:
            raise RpcError(
                SERVER_ERROR, f"config.set took over {CONFIG_SET_TIMEOUT_S:g} s; not applied"
            ) from None
        except ConfigError as exc:
            raise RpcError(
                INVALID_PARAMS,
                f"invalid params: {exc.key}: {exc.reason}",
                {"key": exc.key, "reason": exc.reason},
            ) from None
        # The index of the first frame made with the new settings, once that frame exists. Bounded: a
        # paused or starved renderer answers null (the frame records carry the mode they used).
        # shield: a timeout must not cancel the pipeline's future, which the frame thread resolves.
        first: int | None
        try:
            first = await asyncio.wait_for(
                asyncio.shield(asyncio.wrap_future(change.first_frame)), APPLIES_WAIT_S
            )
        except TimeoutError:
            first = None
        return {"changed": change.changes, "applies_from_frame": first}

    def m_recenter(self, conn: Connection, params: dict) -> dict:
        _no_params(params)
        if self.pipeline.pose_snapshot is None:
            raise RpcError(SERVER_ERROR, "cannot recenter: no samples have arrived yet")
        self.pipeline.recenter()
        return {"recentered": True, "t": self.pipeline.pose_snapshot["t"]}

    async def m_snapshot(self, conn: Connection, params: dict) -> dict:
        """Snapshots go to one directory, fixed at start; a client names a file in it, never a path."""
        _only(params, {"name"})
        frame = self.pipeline.last_frame()
        index = frame["index"] if frame else 0
        name = params.get("name")
        if name is not None and (not isinstance(name, str) or not SNAPSHOT_NAME.fullmatch(name)):
            raise RpcError(
                INVALID_PARAMS,
                "invalid params: name must be a file name ending in .png (letters, digits, . _ -), "
                "not a path: snapshots are written to the snapshot directory set at start "
                "([render] snapshot_dir)",
                {"snapshot_dir": str(self.snapshot_dir)},
            )
        try:
            paths.private_dir(self.snapshot_dir)
        except paths.UnsafePathError as exc:
            raise RpcError(SERVER_ERROR, f"cannot write snapshots: {exc}") from None
        target = self.snapshot_dir / (name or f"snapshot_{int(time.time())}_{index:06d}.png")
        fut = self.pipeline.request_snapshot(target)
        try:
            written = await asyncio.wait_for(asyncio.wrap_future(fut), 30.0)
        except concurrent.futures.CancelledError:
            raise RpcError(SERVER_ERROR, "snapshot cancelled") from None
        except TimeoutError:
            raise RpcError(SERVER_ERROR, "snapshot timed out (frame thread busy)") from None
        return {"path": written, "frame": index}

    def m_subscribe(self, conn: Connection, params: dict) -> dict:
        _only(params, {"topic", "rate_hz"})
        topic = params.get("topic")
        if not isinstance(topic, str) or topic not in TOPICS:
            raise RpcError(INVALID_PARAMS, f"invalid params: topic must be one of {sorted(TOPICS)}")
        rate = params.get("rate_hz", DEFAULT_RATE_HZ[topic] if topic != "status" else self.status_rate_hz)
        rate = _finite(rate)
        if rate is _INVALID or rate is None or not 0 < rate <= MAX_RATE_HZ:
            raise RpcError(INVALID_PARAMS, f"invalid params: rate_hz must be in (0, {MAX_RATE_HZ:g}]")
        old = conn.subs.pop(topic, None)
        if old is not None:
            self.subscriptions.discard(old)
        sub = _Subscription(conn, topic, float(rate), self.loop.time())
        conn.subs[topic] = sub
        self.subscriptions.add(sub)
        self._subscriptions_changed()
        if topic == "pose":
            self.loop.call_soon(self._pose_tick)  # the current pose at once
        else:
            self._reschedule()
        return {"topic": topic, "rate_hz": float(rate), "method": TOPICS[topic]}

    def m_unsubscribe(self, conn: Connection, params: dict) -> dict:
        _only(params, {"topic"})
        topic = params.get("topic")
        sub = conn.subs.pop(topic, None) if isinstance(topic, str) else None
        if sub is None:
            raise RpcError(INVALID_PARAMS, f"invalid params: not subscribed to {topic!r}")
        self.subscriptions.discard(sub)
        self._subscriptions_changed()
        conn.pending.pop(sub.topic, None)
        return {"topic": topic, "delivered": sub.delivered, "dropped": sub.dropped}

    # notifications ---------------------------------------------------------------
    def _subscriptions_changed(self) -> None:
        self.pose_subscribers = sum(1 for s in self.subscriptions if s.topic == "pose")

    def on_pose(self, pose: Any) -> None:
        """Pipeline observer, on the reader thread: a new pose wakes the loop to send it (one wake-up
        queued at a time; nothing at all without pose subscribers). A timer would alias with the
        sample clock: polling at 1000 Hz for poses made at 1000 Hz sees some twice and misses others."""
        if not self.pose_subscribers or self._pose_wake_pending:
            return
        self._pose_wake_pending = True
        try:
            self.loop.call_soon_threadsafe(self._pose_tick)
        except RuntimeError:  # the loop has closed (the server stopped before the pipeline)
            pass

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
        now = self.loop.time()
        retry = math.inf
        for sub in list(self.subscriptions):
            if sub.topic != "pose" or key == sub.last_key:
                continue
            wait = sub.admit(now)
            if wait > 0.0:
                retry = min(retry, wait)
                continue
            sub.last_key = key
            sub.conn.notify("pose", data, sub)
        if retry < math.inf:
            self._pose_retry = self.loop.call_at(now + retry, self._pose_tick)

    def _tick(self) -> None:
        """One timer for the frames and status subscriptions (a loop callback, rescheduled for the
        earliest due one): each message is built and serialised once per tick and handed to every due
        subscriber (latest-only for those whose socket is full)."""
        self._timer = None
        if not self.subscriptions:
            return
        now = self.loop.time()
        built: dict[str, tuple[Any, bytes | None]] = {}
        next_due = math.inf
        for sub in list(self.subscriptions):
            if sub.topic == "pose":
                continue
            if sub.next_due <= now:
                if sub.topic not in built:
                    built[sub.topic] = self._message(sub.topic)
                key, data = built[sub.topic]
                if data is not None and (sub.topic == "status" or key != sub.last_key):
                    sub.last_key = key
                    sub.conn.notify(sub.topic, data, sub)
                sub.next_due = max(sub.next_due + sub.period, now)
            next_due = min(next_due, sub.next_due)
        if next_due < math.inf:
            self._timer = self.loop.call_at(next_due, self._tick)

    def _reschedule(self) -> None:
        """A subscription was added: run the ticker now (it reschedules itself)."""
        if self._timer is not None:
            self._timer.cancel()
        self._timer = self.loop.call_soon(self._tick)

    def _message(self, topic: str) -> tuple[Any, bytes | None]:
        """(a key telling whether it changed, the serialised notification or None if nothing yet)."""
        if topic == "pose":
            pose = self.pipeline.pose_snapshot
            if pose is None:
                return None, None
            return pose["t"], b'{"jsonrpc":"2.0","method":"pose","params":%s}\n' % self._pose_json(pose)
        if topic == "frames":
            frame = self.pipeline.last_frame()
            if frame is None:
                return None, None
            return frame["index"], _dumps({"jsonrpc": "2.0", "method": "frame", "params": frame})
        status = self._status()
        return None, _dumps({"jsonrpc": "2.0", "method": "status", "params": status})


_INVALID: Any = object()


def _finite(v: Any) -> Any:
    """``v`` as a finite float, None if absent, or _INVALID (bools, strings, NaN, and integers too
    large for a float, which ``math.isfinite`` would answer with OverflowError)."""
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float):
        return _INVALID
    try:
        f = float(v)
    except OverflowError:
        return _INVALID
    return f if math.isfinite(f) else _INVALID


def _no_params(params: dict) -> None:
    if params:
        raise RpcError(INVALID_PARAMS, f"invalid params: this method takes none (got {sorted(params)})")


def _only(params: dict, allowed: set[str]) -> None:
    extra = set(params) - allowed
    if extra:
        raise RpcError(
            INVALID_PARAMS, f"invalid params: unknown {sorted(extra)} (allowed: {sorted(allowed)})"
        )


def _snapshot_dir(configured: str) -> Path:
    if configured:
        return Path(configured).expanduser()
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "riftd" / "snapshots"
