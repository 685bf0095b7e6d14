"""One connection (riftd.api.connection) driven by hand: bytes in through ``data_received``, replies out
through a recording transport, the event loop turned one step at a time. Framing, the per-turn limit,
backpressure, latest-only notifications, end of input, asynchronous replies and batches."""

from __future__ import annotations

import asyncio
import collections
import json
import logging
from collections.abc import Coroutine, Iterator

import pytest

from riftd.api import rpc
from riftd.api.connection import LINES_PER_TURN, Connection
from riftd.api.subscriptions import Subscription
from riftd.core.contracts import JsonObject
from riftd.core.logs import RateLimitedLog


class Transport(asyncio.Transport):
    """Records what is written; reading and closing are flags."""

    def __init__(self) -> None:
        super().__init__()
        self.out = bytearray()
        self.reading = True
        self.closed = False
        self.aborted = False

    def write(self, data: bytes | bytearray | memoryview) -> None:
        assert not self.closed
        self.out += data

    def pause_reading(self) -> None:
        self.reading = False

    def resume_reading(self) -> None:
        self.reading = True

    def close(self) -> None:
        self.closed = True

    def abort(self) -> None:
        self.aborted = self.closed = True

    def is_closing(self) -> bool:
        return self.closed

    def set_write_buffer_limits(self, high: int | None = None, low: int | None = None) -> None:
        pass

    def get_write_buffer_size(self) -> int:
        return 0

    def lines(self) -> list[object]:
        """Every complete line written so far, parsed (and cleared)."""
        data, self.out = bytes(self.out), bytearray()
        assert data.endswith(b"\n") or not data
        return [json.loads(line) for line in data.splitlines()]

    def ids(self) -> list[object]:
        """The ids of the replies written so far (and cleared)."""
        return [_obj(m).get("id") for m in self.lines()]


def _flags(conn: Connection) -> dict[str, bool]:
    """Whether the connection reads (its transport's reading), waits for a turn, or is producing a reply."""
    assert isinstance(conn.transport, Transport)
    return {"reading": conn.transport.reading, "scheduled": conn.scheduled, "busy": conn.busy}


def _obj(msg: object) -> JsonObject:
    assert isinstance(msg, dict), msg
    return msg


def _objs(msgs: object) -> list[JsonObject]:
    assert isinstance(msgs, list), msgs
    return [_obj(m) for m in msgs]


def _err(msg: object) -> JsonObject:
    return _obj(_obj(msg)["error"])


class Host:
    """The server's side of a connection: limits, faults, a small method table, an idle event loop."""

    def __init__(self, loop: asyncio.AbstractEventLoop):
        self.loop = loop
        self.limits = rpc.Limits(max_line_bytes=200, max_batch=4, max_reply_bytes=400)
        self.faults = RateLimitedLog(logging.getLogger("riftd.test.connection"))
        self.handle_times: collections.deque[float] | None = None
        self.forgotten: list[Connection] = []
        self.gate = asyncio.Event()  # "wait" answers once it is set
        self.handlers: dict[str, rpc.Handler[Connection]] = {"echo": self.echo, "wait": self.wait}

    def echo(self, conn: Connection, params: JsonObject) -> object:
        return params.get("x")

    async def wait(self, conn: Connection, params: JsonObject) -> object:
        await self.gate.wait()
        return "waited"

    def dispatch(self, conn: Connection, req: object) -> rpc.Reply | Coroutine[object, None, rpc.Reply]:
        return rpc.dispatch(conn, req, self.handlers, lambda method, exc: None)

    def forget(self, conn: Connection) -> None:
        self.forgotten.append(conn)


@pytest.fixture
def loop() -> Iterator[asyncio.AbstractEventLoop]:
    lp = asyncio.new_event_loop()
    yield lp
    lp.close()


def _turns(loop: asyncio.AbstractEventLoop, n: int = 1) -> None:
    """Let the loop run ``n`` turns (callbacks scheduled meanwhile run on the later ones)."""

    async def step() -> None:
        for _ in range(n):
            await asyncio.sleep(0)

    loop.run_until_complete(step())


def _connect(loop: asyncio.AbstractEventLoop) -> tuple[Connection, Transport, Host]:
    host = Host(loop)
    conn = Connection(host, (1, 2, 3), None)
    transport = Transport()
    conn.connection_made(transport)
    return conn, transport, host


def _line(id_: int, method: str = "echo", **params: object) -> bytes:
    return json.dumps({"jsonrpc": "2.0", "id": id_, "method": method, "params": params}).encode() + b"\n"


def test_a_request_split_over_several_reads_is_answered_once_complete(
    loop: asyncio.AbstractEventLoop,
) -> None:
    conn, transport, _ = _connect(loop)
    whole = _line(99, x="split")
    for piece in (whole[:5], whole[5:20], whole[20:-1]):
        conn.data_received(piece)
        assert transport.lines() == []
    conn.data_received(whole[-1:] + b"\n\n   \n")  # blank lines are not requests
    assert transport.lines() == [{"jsonrpc": "2.0", "id": 99, "result": "split"}]


def test_a_turn_answers_at_most_lines_per_turn(loop: asyncio.AbstractEventLoop) -> None:
    conn, transport, _ = _connect(loop)
    n = LINES_PER_TURN + 8
    conn.data_received(b"".join(_line(i, x=i) for i in range(n)))
    assert transport.ids() == list(range(LINES_PER_TURN))
    assert _flags(conn) == {"reading": False, "scheduled": True, "busy": False}  # the rest waits its turn
    _turns(loop)
    assert transport.ids() == list(range(LINES_PER_TURN, n))
    assert _flags(conn) == {"reading": True, "scheduled": False, "busy": False}


def test_a_line_over_the_limit_is_refused_and_the_connection_closed(loop: asyncio.AbstractEventLoop) -> None:
    conn, transport, host = _connect(loop)
    conn.data_received(b"[" + b"1," * 150)  # 301 bytes, no newline yet: over the 200-byte limit
    assert transport.lines() == [
        {
            "jsonrpc": "2.0",
            "id": None,
            "error": {"code": -32003, "message": "request line longer than 200 bytes; closing"},
        }
    ]
    assert transport.closed and conn.closing and host.faults.counts == {"line_too_long": 1}
    conn.data_received(_line(1))  # after the refusal nothing more is read
    assert transport.out == b""


def test_a_client_that_does_not_read_keeps_only_the_newest_message_per_topic(
    loop: asyncio.AbstractEventLoop,
) -> None:
    conn, transport, _ = _connect(loop)
    pose = Subscription(conn, "pose", 100.0, 0.0)
    status = Subscription(conn, "status", 1.0, 0.0)
    conn.pause_writing()  # the socket buffer is over its high-water mark
    assert not _flags(conn)["reading"]
    conn.data_received(_line(1))
    for k in range(5):
        conn.notify("pose", b'{"k":%d}\n' % k, pose)
    conn.notify("status", b'{"s":1}\n', status)
    assert transport.out == b"" and pose.dropped == 4 and status.dropped == 0
    assert set(conn.pending) == {"pose", "status"}
    conn.resume_writing()
    assert transport.lines() == [{"k": 4}, {"s": 1}, {"jsonrpc": "2.0", "id": 1, "result": None}]
    assert pose.delivered == 1 and status.delivered == 1 and _flags(conn)["reading"]
    conn.notify("pose", b'{"k":5}\n', pose)  # writable again: sent at once
    assert transport.lines() == [{"k": 5}] and pose.delivered == 2


def test_the_last_line_without_a_newline_is_answered_at_end_of_input(loop: asyncio.AbstractEventLoop) -> None:
    conn, transport, _ = _connect(loop)
    conn.data_received(_line(1) + _line(2)[:-1])
    assert conn.eof_received() is True  # kept open until the answers are written
    assert transport.ids() == [1, 2]
    assert transport.closed and not transport.aborted


def test_an_asynchronous_reply_holds_the_next_request_back(loop: asyncio.AbstractEventLoop) -> None:
    conn, transport, host = _connect(loop)
    conn.data_received(_line(1, "wait") + _line(2, x="after"))
    _turns(loop, 3)
    assert transport.lines() == [] and _flags(conn) == {"reading": False, "scheduled": False, "busy": True}
    host.gate.set()
    _turns(loop, 3)
    assert transport.lines() == [
        {"jsonrpc": "2.0", "id": 1, "result": "waited"},
        {"jsonrpc": "2.0", "id": 2, "result": "after"},
    ]
    assert _flags(conn) == {"reading": True, "scheduled": False, "busy": False}


def test_batches(loop: asyncio.AbstractEventLoop) -> None:
    conn, transport, host = _connect(loop)
    batch = [
        {"jsonrpc": "2.0", "id": 1, "method": "echo", "params": {"x": 1}},
        {"jsonrpc": "2.0", "method": "echo"},  # a notification: no element in the reply
        {"jsonrpc": "2.0", "id": 3, "method": "nope"},
    ]
    conn.data_received(json.dumps(batch).encode() + b"\n")
    _turns(loop, 5)
    (line,) = transport.lines()
    replies = _objs(line)
    assert [r["id"] for r in replies] == [1, 3] and _err(replies[1])["code"] == -32601
    conn.data_received(b"[]\n" + json.dumps([1] * 5).encode() + b"\n")
    _turns(loop, 2)
    empty, long = transport.lines()
    assert _err(empty) == {"code": -32600, "message": "invalid request: empty batch"}
    assert _err(long)["data"] == {"limit": 4, "max_batch": 4}
    assert host.faults.counts == {"batch_too_long": 1}
    big = [{"jsonrpc": "2.0", "id": i, "method": "echo", "params": {"x": "y" * 150}} for i in range(4)]
    conn.data_received(json.dumps(big).encode()[:180] + b"\n")  # a line within the limit, cut: not JSON
    (cut,) = transport.lines()
    assert _err(cut)["code"] == -32700
    host.limits.max_line_bytes = 2000
    conn.data_received(json.dumps(big).encode() + b"\n")
    _turns(loop, 6)
    (line,) = transport.lines()
    over = _objs(line)
    assert [r["id"] for r in over] == [0, 1, 2, 3]
    assert ["result" in r for r in over] == [True, True, False, False]  # 400 bytes: two results fit
    assert conn.transport is transport and not conn.closing


def test_a_closed_connection_is_forgotten(loop: asyncio.AbstractEventLoop) -> None:
    conn, transport, host = _connect(loop)
    conn.pending["pose"] = (b"{}\n", Subscription(conn, "pose", 1.0, 0.0))
    conn.connection_lost(None)
    assert host.forgotten == [conn] and conn.pending == {} and conn.closing
    other, transport, host = _connect(loop)
    other.hang_up()
    assert host.forgotten == [other] and transport.aborted
