"""One client's connection: line framing, backpressure, asynchronous replies and batches.

A connection answers its lines in order, one at a time, and holds one pending notification per topic.
It reads only while it can answer: never while its replies are unread (``paused``: the socket buffer
is over the high-water mark), while an asynchronous reply is being produced (``busy``), or while it
waits for its next turn (``scheduled``). So a client that sends and never reads costs at most one
reply plus the socket buffer, however much it sends.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import socket
import time
from collections.abc import Coroutine
from typing import Protocol

from riftd.api import rpc
from riftd.api.admission import Peer
from riftd.api.subscriptions import Subscription
from riftd.core.logs import RateLimitedLog

__all__ = ["LINES_PER_TURN", "WRITE_HIGH_WATER", "Connection", "Host"]

LINES_PER_TURN = 32  # requests answered per client before the loop serves the others
WRITE_HIGH_WATER = 256 * 1024  # unread reply bytes a client may hold before we stop reading it


class Host(Protocol):
    """What a connection needs of the server that accepted it."""

    @property
    def loop(self) -> asyncio.AbstractEventLoop: ...
    @property
    def limits(self) -> rpc.Limits: ...
    @property
    def faults(self) -> RateLimitedLog: ...
    @property
    def handle_times(self) -> collections.deque[float] | None: ...

    def dispatch(self, conn: Connection, req: object) -> rpc.Reply | Coroutine[object, None, rpc.Reply]:
        """One request value -> its reply (see :func:`riftd.api.rpc.dispatch`)."""

    def forget(self, conn: Connection) -> None:
        """``conn`` is closed: free its seat and end its subscriptions."""


class Connection(asyncio.Protocol):
    """One client (see the module docstring)."""

    def __init__(self, server: Host, peer: Peer, sock: socket.socket | None):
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
        self.pending: dict[str, tuple[bytes, Subscription]] = {}  # topic -> newest undelivered message
        self.subs: dict[str, Subscription] = {}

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

    # framing ------------------------------------------------------------------
    def _ready(self) -> bool:
        return not (self.closing or self.paused or self.busy)

    def _process(self) -> None:
        """Answer the complete lines in the buffer, at most LINES_PER_TURN before letting the other
        clients have the loop (a client pipelining thousands of requests cannot hog it)."""
        self.scheduled = False
        limit = self.server.limits.max_line_bytes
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
            self.transport.write(rpc.dumps(rpc.error(None, code, message)))
            self.transport.close()

    def _too_long(self) -> None:
        self.server.faults("line_too_long", "a client sent a line over the limit; disconnected")
        self.buf.clear()
        limit = self.server.limits.max_line_bytes
        self._refuse(rpc.LINE_TOO_LONG, f"request line longer than {limit} bytes; closing")

    # sending ------------------------------------------------------------------
    def send(self, data: bytes) -> None:
        if self.transport is not None and not self.closing:
            self.transport.write(data)

    def _send_reply(self, reply: rpc.Reply) -> None:
        if isinstance(reply, bytes):
            self.send(reply)
        elif reply is not None:
            self.send(rpc.dumps(reply))

    def notify(self, topic: str, data: bytes, sub: Subscription) -> None:
        """Send a notification now, or, while the socket is full, keep it as the topic's newest."""
        if self.closing:
            return
        if self.paused:
            if topic in self.pending:
                sub.dropped += 1
            self.pending[topic] = (data, sub)
            return
        self.send(data)
        sub.delivered += 1

    def drop_pending(self, topic: str) -> None:
        self.pending.pop(topic, None)

    def has_pending(self, topic: str) -> bool:
        return topic in self.pending

    # answering ------------------------------------------------------------------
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
            req = rpc.parse_line(line)
        except ValueError as exc:
            self.server.faults("parse_error", "a client sent a line that is not UTF-8 JSON", logging.INFO)
            self.send(rpc.dumps(rpc.error(None, rpc.PARSE_ERROR, f"parse error: {exc}")))
            return
        if isinstance(req, list):
            refused = rpc.batch_error(req, self.server.limits.max_batch)
            if refused is None:
                self._start(self._batch(req))
                return
            if req:
                self.server.faults("batch_too_long", f"refused a batch of {len(req)} requests", logging.INFO)
            self.send(rpc.dumps(refused))
            return
        result = self.server.dispatch(self, req)
        if asyncio.iscoroutine(result):
            self._start(self._finish(result))
        else:
            self._send_reply(result)

    def _start(self, coro: Coroutine[object, None, None]) -> None:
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

    async def _finish(self, coro: Coroutine[object, None, rpc.Reply]) -> None:
        self._send_reply(await coro)

    async def _batch(self, reqs: list[object]) -> None:
        """Each element is answered and serialised on its own loop turn (the other clients go in
        between); the batch's reply stays under [server] max_reply_bytes: elements past it get an
        error instead of their result."""
        out = rpc.BatchReply(self.server.limits.max_reply_bytes)
        for r in reqs:
            answer = self.server.dispatch(self, r)
            if asyncio.iscoroutine(answer):
                answer = await answer
            else:
                await asyncio.sleep(0)
            if self.closing:
                return
            if answer is not None:
                out.add(r, answer)
        line = out.line()
        if line is not None:
            self.send(line)
