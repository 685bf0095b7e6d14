"""A small blocking client for scripts: ``Client().call("pose")``, ``for msg in client.subscribe("pose")``.

Speaks the same newline-delimited JSON-RPC 2.0 as any other client (docs/api.md); nothing here is
needed to use the API.
"""

from __future__ import annotations

import itertools
import json
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from riftd import paths
from riftd.pose_reader import PoseReader as PoseReader  # the shared-memory pose channel (docs/api.md)


class RpcError(Exception):
    """The server answered with an error object."""

    def __init__(self, code: int, message: str, data: Any = None):
        super().__init__(f"{message} (code {code})")
        self.code, self.message, self.data = code, message, data


class Client:
    """One connection. Not thread-safe: use one Client per thread."""

    def __init__(self, socket_path: str | Path | None = None, timeout: float | None = 5.0):
        self.path = Path(socket_path) if socket_path else paths.default_socket()
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout)
        try:
            self.sock.connect(str(self.path))
        except OSError as exc:
            self.sock.close()
            raise ConnectionError(
                f"cannot connect to riftd at {self.path}: {exc.strerror or exc} "
                "(is `riftd run` or `riftd replay --serve` running?)"
            ) from None
        self._rfile = self.sock.makefile("rb")
        self._ids = itertools.count(1)
        self._notifications: list[dict[str, Any]] = []

    def close(self) -> None:
        self._rfile.close()
        self.sock.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _read(self) -> dict[str, Any]:
        line = self._rfile.readline()
        if not line:
            raise ConnectionError("riftd closed the connection")
        return json.loads(line)

    def call(self, method: str, /, **params: Any) -> Any:
        """Send one request and return its result (raises RpcError). Notifications that arrive
        meanwhile are kept for ``notifications``."""
        id_ = next(self._ids)
        req = {"jsonrpc": "2.0", "id": id_, "method": method}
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
                e = msg["error"]
                raise RpcError(e.get("code", 0), e.get("message", ""), e.get("data"))
            return msg["result"]

    def notifications(self) -> Iterator[dict[str, Any]]:
        """Notifications as ``{"method", "params"}``, buffered ones first, then from the socket."""
        while True:
            while self._notifications:
                yield self._notifications.pop(0)
            msg = self._read()
            if "method" in msg and "id" not in msg:
                yield msg

    def subscribe(self, topic: str, rate_hz: float | None = None) -> Iterator[dict[str, Any]]:
        """Subscribe and iterate over the topic's notification params."""
        params: dict[str, Any] = {"topic": topic}
        if rate_hz is not None:
            params["rate_hz"] = rate_hz
        self.call("subscribe", **params)
        for msg in self.notifications():
            yield msg["params"]
