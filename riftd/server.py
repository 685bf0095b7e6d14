"""The socket API: JSON-RPC 2.0, one UTF-8 JSON object per ``\\n``-terminated line, on a Unix stream
socket (docs/api.md is the reference).

Shape (as in Monado's IPC server): one asyncio loop on its own thread serves every client, so nothing a
client does can stall the reader or the frame thread; handlers only read snapshots the pipeline
publishes or take the tracker lock for a few microseconds. Safety: each peer's uid is checked with
SO_PEERCRED (the socket file itself, its directory and lock: riftd.unix_socket). Slow clients: responses apply
backpressure (we stop reading a client whose replies it does not read), and subscriptions keep only
the latest message per topic while its socket buffer is full (queue of one, with a dropped count),
so no client can make the daemon's memory grow.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import json
import logging
import math
import os
import socket
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from riftd import PROTOCOL_VERSION, __version__, paths
from riftd.config import ConfigError
from riftd.logs import RateLimitedLog
from riftd.unix_socket import ServerError, SocketPath, sd_notify, systemd_listen_socket

__all__ = ["RpcError", "Server", "ServerError", "peer_credentials", "sd_notify", "systemd_listen_socket"]

log = logging.getLogger("riftd.server")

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
LINES_PER_TURN = 32  # requests answered per client before the loop serves the others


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
    __slots__ = ("conn", "delivered", "dropped", "last_key", "next_due", "period", "topic")

    def __init__(self, conn: Connection, topic: str, rate_hz: float, now: float):
        self.conn, self.topic = conn, topic
        self.period = 1.0 / rate_hz
        self.next_due = now
        self.delivered = 0
        self.dropped = 0
        self.last_key: Any = None


class Connection(asyncio.Protocol):
    """One client. Reads lines, answers requests in order, holds one pending message per topic."""

    def __init__(self, server: Server):
        self.server = server
        self.transport: asyncio.Transport | None = None
        self.buf = bytearray()
        self.paused = False  # its socket buffer is full (pause_writing)
        self.fair_paused = False  # reading paused to give other clients a turn
        self.yielding = False  # a _process continuation is scheduled
        self.closing = False
        self.pending: dict[str, tuple[bytes, _Subscription]] = {}  # topic -> newest undelivered message
        self.subs: dict[str, _Subscription] = {}
        self.peer: tuple[int, int, int] | None = None

    # asyncio.Protocol ---------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        sock = transport.get_extra_info("socket")
        try:
            self.peer = peer_credentials(sock)
        except OSError as exc:
            self._refuse(PERMISSION_DENIED, f"cannot read peer credentials: {exc}")
            return
        if self.peer[1] != os.getuid():
            self.server.faults(
                "foreign_uid", f"refused a connection from uid {self.peer[1]} (pid {self.peer[0]})"
            )
            self._refuse(PERMISSION_DENIED, "permission denied: riftd serves only its own user")
            return
        if len(self.server.connections) >= self.server.max_clients:
            self.server.faults("too_many_clients", f"refused a client: {self.server.max_clients} connected")
            self._refuse(TOO_MANY_CLIENTS, f"too many clients ({self.server.max_clients})")
            return
        self.server.connections.add(self)
        transport.set_write_buffer_limits(high=256 * 1024)  # type: ignore[attr-defined]

    def connection_lost(self, exc: Exception | None) -> None:
        self.closing = True
        self.server.connections.discard(self)
        for sub in self.subs.values():
            self.server.subscriptions.discard(sub)
        self.subs.clear()
        self.pending.clear()

    def pause_writing(self) -> None:
        # The client is not reading. Stop reading its requests too (their replies would pile up).
        self.paused = True
        if self.transport is not None and not self.closing:
            self.transport.pause_reading()

    def resume_writing(self) -> None:
        self.paused = False
        if self.transport is None or self.closing:
            return
        pending, self.pending = self.pending, {}
        for data, sub in pending.values():
            self.transport.write(data)
            sub.delivered += 1
        if not self.paused and not self.fair_paused:
            self.transport.resume_reading()

    def data_received(self, data: bytes) -> None:
        if self.closing:
            return
        self.buf += data
        if not self.yielding:
            self._process()

    def _process(self) -> None:
        """Answer the complete lines in the buffer, at most LINES_PER_TURN before letting the other
        clients have the loop (a client pipelining thousands of requests cannot hog it)."""
        self.yielding = False
        limit = self.server.max_line_bytes
        for _ in range(LINES_PER_TURN):
            if self.closing:
                return
            nl = self.buf.find(b"\n")
            if nl < 0:
                if len(self.buf) > limit:
                    self._too_long()
                elif self.fair_paused and not self.paused:
                    self.fair_paused = False
                    self.transport.resume_reading()  # type: ignore[union-attr]
                return
            if nl > limit:
                self._too_long()
                return
            line = bytes(self.buf[:nl])
            del self.buf[: nl + 1]
            self._handle_line(line)
        if not self.closing:  # more may be waiting: continue on the next loop turn
            if not self.fair_paused:
                self.fair_paused = True
                self.transport.pause_reading()  # type: ignore[union-attr]
            self.yielding = True
            self.server.loop.call_soon(self._process)

    def eof_received(self) -> bool | None:
        """The client finished sending: answer what it sent (a last line may lack its newline)."""
        while not self.closing and b"\n" in self.buf:
            self._process()
        if self.buf.strip() and not self.closing:
            line, self.buf = bytes(self.buf), bytearray()
            self._handle_line(line)
        return False

    # ------------------------------------------------------------------------
    def _refuse(self, code: int, message: str) -> None:
        self.closing = True
        assert self.transport is not None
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
            req = json.loads(line.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            self.server.faults("parse_error", "a client sent a line that is not UTF-8 JSON", logging.INFO)
            self.send(_dumps(_error(None, PARSE_ERROR, f"parse error: {exc}")))
            return
        if isinstance(req, list):
            if not req:
                self.send(_dumps(_error(None, INVALID_REQUEST, "invalid request: empty batch")))
                return
            self.server.loop.create_task(self._batch(req))
            return
        result = self.server.dispatch(self, req)
        if asyncio.iscoroutine(result):
            self.server.loop.create_task(self._finish(result))
        elif isinstance(result, bytes):
            self.send(result)
        elif result is not None:
            self.send(_dumps(result))

    async def _finish(self, coro: Any) -> None:
        reply = await coro
        if reply is not None:
            self.send(_dumps(reply))

    async def _batch(self, reqs: list[Any]) -> None:
        replies = []
        for i, r in enumerate(reqs):
            if i and i % LINES_PER_TURN == 0:
                await asyncio.sleep(0)  # let the other clients in
            out = self.server.dispatch(self, r)
            if asyncio.iscoroutine(out):
                out = await out
            if isinstance(out, bytes):
                out = json.loads(out)
            if out is not None:
                replies.append(out)
        if replies:
            self.send(_dumps(replies))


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
    ):
        cfg = pipeline.config
        self.pipeline = pipeline
        self.socket_path = Path(socket_path) if socket_path else None
        self._listen_sock = listen_sock
        self._owned_path: SocketPath | None = None
        self.max_clients = max_clients or cfg["server.max_clients"]
        self.max_line_bytes = max_line_bytes or cfg["server.max_line_bytes"]
        self.status_rate_hz = status_rate_hz or cfg["server.status_rate_hz"]
        self.snapshot_dir = Path(snapshot_dir) if snapshot_dir else _snapshot_dir(cfg["render.snapshot_dir"])
        self.faults = RateLimitedLog(log)
        self.connections: set[Connection] = set()
        self.subscriptions: set[_Subscription] = set()
        self.loop: asyncio.AbstractEventLoop = asyncio.new_event_loop()
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._stopped = asyncio.Event()
        self._timer: asyncio.Handle | None = None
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
            self._owned_path = SocketPath(self.socket_path)
            self._listen_sock = self._owned_path.bind()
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
        srv = await self.loop.create_unix_server(lambda: Connection(self), sock=self._listen_sock)
        self._ready.set()
        log.info("serving", extra={"fields": {"socket": str(self.socket_path or "systemd fd 3")}})
        await self._stopped.wait()
        if self._timer is not None:
            self._timer.cancel()
        srv.close()
        for c in list(self.connections):
            if c.transport is not None:
                c.transport.close()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(srv.wait_closed(), 1.0)

    def stop(self) -> None:
        """Stop serving, close clients, remove the socket and the lock (not a systemd-owned socket)."""
        if self._thread is not None and self._thread.is_alive():
            self.loop.call_soon_threadsafe(self._stopped.set)
            self._thread.join(5)
        if self._owned_path is not None:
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
        if req.get("jsonrpc") != "2.0" or not isinstance(req.get("method"), str):
            return _error(
                id_ if isinstance(id_, str | int) else None,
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
            log.exception("handler %s failed", req["method"])
            return None if is_notification else _error(id_, INTERNAL_ERROR, f"internal error: {exc!r}")
        if asyncio.iscoroutine(result):
            return self._await_reply(id_, is_notification, result)
        if is_notification:
            return None
        if isinstance(result, RawJson):  # pre-serialised (the pose hot path): splice, do not re-encode
            return b'{"jsonrpc":"2.0","id":%s,"result":%s}\n' % (json.dumps(id_).encode(), result.data)
        return {"jsonrpc": "2.0", "id": id_, "result": result}

    async def _await_reply(self, id_: Any, is_notification: bool, coro: Any) -> Any:
        try:
            result = await coro
        except RpcError as exc:
            return None if is_notification else _error(id_, exc.code, exc.message, exc.data)
        except Exception as exc:
            return None if is_notification else _error(id_, SERVER_ERROR, str(exc))
        return None if is_notification else {"jsonrpc": "2.0", "id": id_, "result": result}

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
        st["socket"] = str(self.socket_path) if self.socket_path else "systemd"
        return st

    def m_pose(self, conn: Connection, params: dict) -> dict:
        _only(params, {"at"})
        at = params.get("at")
        if at is not None and (
            isinstance(at, bool) or not isinstance(at, int | float) or not math.isfinite(at)
        ):
            raise RpcError(INVALID_PARAMS, "invalid params: at must be a finite number (device seconds)")
        try:
            pose = self.pipeline.pose(at)
        except ValueError as exc:
            raise RpcError(INVALID_PARAMS, f"invalid params: {exc}") from None
        if pose is None:
            raise RpcError(
                SERVER_ERROR, f"no pose yet: no samples have arrived (state: {self.pipeline.state()})"
            )
        if at is None:
            cached = self._pose_cache
            if cached is None or cached[0] is not pose:  # the pipeline publishes a new dict per update
                cached = self._pose_cache = (pose, _dumps(pose)[:-1])
            return RawJson(cached[1])
        return pose

    def m_stats(self, conn: Connection, params: dict) -> dict:
        _no_params(params)
        return self.pipeline.stats()

    def m_frames(self, conn: Connection, params: dict) -> list:
        _only(params, {"last"})
        n = params.get("last", 10)
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise RpcError(INVALID_PARAMS, "invalid params: last must be a non-negative integer")
        return self.pipeline.recent_frames(n)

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

    def m_config_set(self, conn: Connection, params: dict) -> dict:
        if not params:
            raise RpcError(INVALID_PARAMS, 'invalid params: nothing to set (e.g. {"render.mode": "full"})')
        try:
            changed = self.pipeline.set_config(params)
        except ConfigError as exc:
            raise RpcError(
                INVALID_PARAMS,
                f"invalid params: {exc.key}: {exc.reason}",
                {"key": exc.key, "reason": exc.reason},
            ) from None
        return {"changed": changed, "applies_from_frame": self.pipeline.frames}

    def m_recenter(self, conn: Connection, params: dict) -> dict:
        _no_params(params)
        if self.pipeline.pose_snapshot is None:
            raise RpcError(SERVER_ERROR, "cannot recenter: no samples have arrived yet")
        self.pipeline.recenter()
        return {"recentered": True, "t": self.pipeline.pose_snapshot["t"]}

    async def m_snapshot(self, conn: Connection, params: dict) -> dict:
        _only(params, {"path"})
        frame = self.pipeline.last_frame()
        index = frame["index"] if frame else 0
        path = params.get("path")
        if path is not None and not isinstance(path, str):
            raise RpcError(INVALID_PARAMS, "invalid params: path must be a string")
        target = Path(path) if path else self.snapshot_dir / f"snapshot_{int(time.time())}_{index:06d}.png"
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
        if topic not in TOPICS:
            raise RpcError(INVALID_PARAMS, f"invalid params: topic must be one of {sorted(TOPICS)}")
        rate = params.get("rate_hz", DEFAULT_RATE_HZ[topic] if topic != "status" else self.status_rate_hz)
        if isinstance(rate, bool) or not isinstance(rate, int | float) or not 0 < rate <= MAX_RATE_HZ:
            raise RpcError(INVALID_PARAMS, f"invalid params: rate_hz must be in (0, {MAX_RATE_HZ:g}]")
        old = conn.subs.pop(topic, None)
        if old is not None:
            self.subscriptions.discard(old)
        sub = _Subscription(conn, topic, float(rate), self.loop.time())
        conn.subs[topic] = sub
        self.subscriptions.add(sub)
        self._reschedule()
        return {"topic": topic, "rate_hz": float(rate), "method": TOPICS[topic]}

    def m_unsubscribe(self, conn: Connection, params: dict) -> dict:
        _only(params, {"topic"})
        topic = params.get("topic")
        sub = conn.subs.pop(topic, None) if isinstance(topic, str) else None
        if sub is None:
            raise RpcError(INVALID_PARAMS, f"invalid params: not subscribed to {topic!r}")
        self.subscriptions.discard(sub)
        conn.pending.pop(topic, None)
        return {"topic": topic, "delivered": sub.delivered, "dropped": sub.dropped}

    # notifications ---------------------------------------------------------------
    def _tick(self) -> None:
        """One timer for every subscription (a loop callback, rescheduled for the earliest due one):
        each message is built and serialised once per tick and handed to every due subscriber
        (latest-only for those whose socket is full)."""
        self._timer = None
        if not self.subscriptions:
            return
        now = self.loop.time()
        built: dict[str, tuple[Any, bytes | None]] = {}
        next_due = math.inf
        for sub in list(self.subscriptions):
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
            return pose["t"], _dumps({"jsonrpc": "2.0", "method": "pose", "params": pose})
        if topic == "frames":
            frame = self.pipeline.last_frame()
            if frame is None:
                return None, None
            return frame["index"], _dumps({"jsonrpc": "2.0", "method": "frame", "params": frame})
        status = self._status()
        return None, _dumps({"jsonrpc": "2.0", "method": "status", "params": status})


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
