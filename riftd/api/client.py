"""A small blocking client for scripts: ``Client().call("pose")``, ``for msg in client.subscribe("pose")``.

Speaks the same newline-delimited JSON-RPC 2.0 as any other client (docs/api.md); nothing here is
needed to use the API.
"""

from __future__ import annotations

import errno
import itertools
import json
import os
import socket
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from riftd.core import paths
from riftd.core.contracts import JsonObject


class RpcError(Exception):
    """The server answered with an error object."""

    def __init__(self, code: int, message: str, data: object = None):
        super().__init__(f"{message} (code {code})")
        self.code, self.message, self.data = code, message, data


#: connect() errors worth another try: the listen queue is full (EAGAIN) or the server is between a
#: stale socket's removal and its bind (ECONNREFUSED right after a restart is not retried: nothing serves)
_RETRY_ERRNOS = (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR)


def server_uid(sock: socket.socket) -> int:
    """The uid of the process serving at the other end (Linux SO_PEERCRED)."""
    raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    return int(struct.unpack("3i", raw)[1])


def check_server(sock: socket.socket, path: Path) -> None:
    """Refuse a server that is neither this user nor root: in a directory others can write, someone
    else may have put their socket in riftd's place (and would be fed our requests, or feed us poses)."""
    uid, me = server_uid(sock), os.getuid()
    if uid not in (me, 0):
        raise ConnectionError(
            f"refusing the server at {path}: it runs as uid {uid}, not as you (uid {me}) or root; "
            "someone else may have replaced riftd's socket"
        )


def connect(
    path: Path,
    timeout: float | None,
    *,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> socket.socket:
    """Connect to the socket at ``path``, retrying with backoff (5 ms doubling to 250 ms) while the
    server's listen queue is full (EAGAIN), for up to ``timeout`` seconds (5 s when there is none).
    ``clock`` and ``sleep`` pace the retries."""
    deadline = clock() + (timeout if timeout is not None else 5.0)
    delay = 0.005
    while True:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(timeout)
        try:
            sock.connect(str(path))
            return sock
        except OSError as exc:
            sock.close()
            if exc.errno in _RETRY_ERRNOS and clock() + delay < deadline:
                sleep(delay)
                delay = min(delay * 2, 0.25)
                continue
            raise ConnectionError(
                f"cannot connect to riftd at {path}: {exc.strerror or exc} "
                "(is `riftd run` or `riftd replay --serve` running?)"
            ) from None


class Client:
    """One connection. Not thread-safe: use one Client per thread."""

    def __init__(self, socket_path: str | Path | None = None, timeout: float | None = 5.0):
        self.path = Path(socket_path) if socket_path else paths.default_socket()
        self.sock = connect(self.path, timeout)
        try:
            check_server(self.sock, self.path)
        except BaseException:
            self.sock.close()
            raise
        self._rfile = self.sock.makefile("rb")
        self._ids = itertools.count(1)
        self._notifications: list[JsonObject] = []

    def close(self) -> None:
        self._rfile.close()
        self.sock.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _read(self) -> JsonObject:
        line = self._rfile.readline()
        if not line:
            raise ConnectionError("riftd closed the connection")
        try:
            msg: object = json.loads(line)
        except ValueError as exc:
            raise ConnectionError(f"riftd sent a line that is not JSON: {exc}") from None
        if not isinstance(msg, dict):
            raise ConnectionError(f"riftd sent {type(msg).__name__} where a JSON-RPC object belongs")
        return msg

    def call(self, method: str, /, **params: object) -> Any:
        """Send one request and return its result (raises RpcError). Notifications that arrive
        meanwhile are kept for ``notifications``.

        The result is JSON from the wire, typed Any here only: its shape is the method's (docs/api.md),
        and the caller reads what it asked for."""
        id_ = next(self._ids)
        req: JsonObject = {"jsonrpc": "2.0", "id": id_, "method": method}
        if params:
            req["params"] = params
        self.sock.sendall(json.dumps(req).encode() + b"\n")
        while True:
            msg = self._read()
            if "id" not in msg and "method" in msg:
                self._notifications.append(msg)
                continue
            if msg.get("id") not in (id_, None):
                continue
            if "error" in msg:
                raise _error(msg["error"])
            return msg.get("result")

    def notifications(self) -> Iterator[JsonObject]:
        """Notifications as ``{"method", "params"}``, buffered ones first, then from the socket."""
        while True:
            while self._notifications:
                yield self._notifications.pop(0)
            msg = self._read()
            if "method" in msg and "id" not in msg:
                yield msg

    def subscribe(self, topic: str, rate_hz: float | None = None) -> Iterator[JsonObject]:
        """Subscribe and iterate over the topic's notification params."""
        params: JsonObject = {"topic": topic}
        if rate_hz is not None:
            params["rate_hz"] = rate_hz
        self.call("subscribe", **params)
        for msg in self.notifications():
            body = msg.get("params")
            if isinstance(body, dict):
                yield body


def _error(err: object) -> RpcError:
    """The exception for an error object from the wire (fields that are missing or of the wrong type
    read as 0 and "")."""
    if not isinstance(err, dict):
        return RpcError(0, repr(err))
    code, message = err.get("code", 0), err.get("message", "")
    return RpcError(
        code if isinstance(code, int) else 0,
        message if isinstance(message, str) else repr(message),
        err.get("data"),
    )
