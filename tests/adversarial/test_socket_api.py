"""Attacks on the socket API: reply amplification, pipelining without reading, malformed and edge
JSON, connection churn. Each keeps a well-behaved client answered and memory bounded."""

from __future__ import annotations

import json
import logging
import socket
import threading
from pathlib import Path

import pytest

from riftd.api import client as client_mod
from riftd.api.admission import ConnectRate
from riftd.api.client import Client
from riftd.core.contracts import JsonObject
from riftd.core.logs import RateLimitedLog
from tests.support.wallclock import WaitUntil

from .conftest import (
    DAEMON_RSS_BOUND_BYTES,
    HANG_GUARD_S,
    MakeRaw,
    Serve,
    StandInPipeline,
    StartDaemon,
)

FRAMES_1024 = b'{"jsonrpc":"2.0","id":%d,"method":"frames","params":{"last":1024}}'


def _not_json(name: str) -> None:
    raise AssertionError(f"the reply contains {name}, which is not JSON")


def _error(reply: JsonObject) -> JsonObject:
    err = reply["error"]
    assert isinstance(err, dict), reply
    return err


def _result(reply: JsonObject) -> JsonObject:
    res = reply["result"]
    assert isinstance(res, dict), reply
    return res


def _batch_line(n: int) -> bytes:
    return b"[" + b",".join(FRAMES_1024 % i for i in range(n)) + b"]\n"


def test_amplifying_batch_is_refused_by_length(served: Serve, raw: MakeRaw) -> None:
    srv, path, _ = served()
    c = raw(path)
    c.send(_batch_line(srv.limits.max_batch + 1))
    err = _error(c.read())
    assert err["code"] == -32600 and f"the limit of {srv.limits.max_batch} ([server] max_batch)" in str(
        err["message"]
    )
    assert _result(c.request("version"))["protocol"] == 1  # the connection goes on


def test_batch_reply_is_bounded_element_by_element(served: Serve, raw: MakeRaw) -> None:
    srv, path, _ = served()
    srv.limits.max_reply_bytes = 200_000
    c = raw(path)
    c.send(_batch_line(20))
    replies = json.loads(c.line())
    assert len(replies) == 20
    assert len(json.dumps(replies)) <= srv.limits.max_reply_bytes + 1024
    over = [_error(r) for r in replies if "error" in r]
    assert over and all(e["code"] == -32602 and "max_reply_bytes" in str(e["message"]) for e in over)
    assert {r["id"] for r in replies} == set(range(20))  # each error carries its element's id


def test_large_frames_reply_names_the_limit(served: Serve, raw: MakeRaw) -> None:
    srv, path, _ = served()
    srv.limits.max_reply_bytes = 65536
    c = raw(path)
    err = _error(c.request("frames", {"last": 1024}))
    assert err["code"] == -32602 and "max_reply_bytes" in str(err["message"])
    frames = c.request("frames", {"last": 10})["result"]
    assert isinstance(frames, list) and len(frames) == 10


@pytest.mark.realtime
def test_client_that_never_reads_does_not_stall_the_others(served: Serve, raw: MakeRaw) -> None:
    """Pipelining thousands of large requests without reading: the server stops reading that client
    once its replies are unread; another client is answered meanwhile. (The hog takes a send that
    blocks for half a second as the sign that it is no longer read.)"""
    srv, path, _ = served()
    hog = raw(path)
    hog.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    # A Unix socket's unread data counts against its sender's buffer: a small one makes "the server
    # stopped reading us" show as a blocked send whatever the machine's default buffer sizes.
    hog.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    payload = b"".join(FRAMES_1024 % i + b"\n" for i in range(3000))
    sent = [0]

    def push() -> None:
        hog.sock.settimeout(0.5)
        try:
            while sent[0] < len(payload):
                sent[0] += hog.sock.send(payload[sent[0] : sent[0] + 65536])
        except OSError:
            pass  # the server stopped reading us: the point

    t = threading.Thread(target=push, daemon=True)
    t.start()
    good = raw(path)
    for _ in range(20):
        assert _result(good.request("pose"))["q"] == [1.0, 0.0, 0.0, 0.0]
    t.join(HANG_GUARD_S)
    conn = next(c for c in srv.connections if c.peer is not None and c.transport is not None and c.paused)
    # Held for the hog: one socket buffer of replies plus at most one reply being produced.
    assert conn.transport is not None
    assert conn.transport.get_write_buffer_size() <= 256 * 1024 + srv.limits.max_reply_bytes
    assert sent[0] < len(payload)  # it could not push everything: we stopped reading it


@pytest.mark.slow
@pytest.mark.realtime
def test_amplification_against_the_daemon_keeps_memory_and_sensor_path(
    wait_until: WaitUntil, daemon: StartDaemon, raw: MakeRaw
) -> None:
    """The reported attack end to end: 64 KB batches of frames{last: 1024}, never read, against a
    replaying daemon under an address-space limit; the pose keeps advancing, peak RSS stays bounded."""
    d = daemon("replay", "--serve", "--no-render", "--loop")
    good = raw(d.socket)
    wait_until(lambda: "result" in good.request("pose"), "a first pose")
    wait_until(lambda: _number(_result(good.request("status"))["frames"]) >= 300, "300 frames in the ring")
    t0 = _number(_result(good.request("pose"))["t"])
    hogs = [raw(d.socket) for _ in range(3)]
    lines = [_batch_line(860)] * 4 + [_batch_line(60)] * 20  # the reported 64 KB line, then smaller ones
    for h in hogs:
        h.sock.settimeout(0.2)
        try:
            for line in lines:
                h.sock.sendall(line)
        except OSError:
            pass  # the daemon stopped reading this hog
    wait_until(
        lambda: _number(_result(good.request("pose"))["t"]) > t0 + 0.5,
        "the pose to advance during the attack",
    )
    assert _result(good.request("status"))["state"] in ("connected", "ended")
    assert d.alive()
    assert d.peak_rss() < DAEMON_RSS_BOUND_BYTES


# ----------------------------------------------------------------------------- JSON edges


@pytest.mark.parametrize(
    ("line", "code"),
    [
        (b'{"jsonrpc":"2.0","id":1,"method":"pose","params":{"at":1' + b"0" * 400 + b"}}", -32602),
        (b'{"jsonrpc":"2.0","id":1,"method":"subscribe","params":{"topic":[]}}', -32602),
        (
            b'{"jsonrpc":"2.0","id":1,"method":"subscribe","params":{"topic":"pose","rate_hz":1'
            + b"0" * 400
            + b"}}",
            -32602,
        ),
        (b'{"jsonrpc":"2.0","id":1,"method":"unsubscribe","params":{"topic":{}}}', -32602),
        (b'{"jsonrpc":"2.0","id":NaN,"method":"version"}', -32700),
        (b'{"jsonrpc":"2.0","id":Infinity,"method":"version"}', -32700),
        (b'{"jsonrpc":"2.0","id":' + b"7" * 5000 + b',"method":"version"}', -32700),
        (b"[" * 20000 + b"]" * 20000, -32700),
        (b'{"a":' * 5000 + b"1" + b"}" * 5000, -32700),
        (b"\xff\xfe{}", -32700),
        (b'{"jsonrpc":"2.0","id":[1],"method":"version"}', -32600),
        (b'{"jsonrpc":"2.0","id":true,"method":"version"}', -32600),
        (b'{"jsonrpc":"2.0","id":1e400,"method":"version"}', -32600),
        (b'{"jsonrpc":"2.0","id":-1e400,"method":"version"}', -32600),
    ],
    ids=[
        "pose-at-400-digits",
        "subscribe-topic-list",
        "subscribe-rate-400-digits",
        "unsubscribe-topic-object",
        "nan-id",
        "infinity-id",
        "5000-digit-id",
        "nested-arrays",
        "nested-objects",
        "not-utf8",
        "list-id",
        "bool-id",
        "1e400-id",
        "minus-1e400-id",
    ],
)
def test_edge_json_gets_a_clear_error_and_the_connection_stays(
    served: Serve, raw: MakeRaw, line: bytes, code: int
) -> None:
    _, path, _ = served()
    c = raw(path)
    c.send(line + b"\n")
    reply_line = c.line()
    reply = json.loads(reply_line, parse_constant=_not_json)  # strict: the reply itself is JSON
    assert reply["error"]["code"] == code, reply
    assert "result" not in reply and (code == -32602 or reply["id"] is None), reply
    assert _result(c.request("version"))["protocol"] == 1


def test_handler_tracebacks_are_rate_limited(
    served: Serve, raw: MakeRaw, caplog: pytest.LogCaptureFixture
) -> None:
    pipe = StandInPipeline()
    pipe.fail_status = True
    frozen = RateLimitedLog(logging.getLogger("riftd.api.server"), clock=lambda: 0.0)  # one interval
    srv, path, _ = served(pipeline=pipe, faults=frozen)
    c = raw(path)
    with caplog.at_level(logging.ERROR, logger="riftd.api.server"):
        for i in range(300):
            c.send(b'{"jsonrpc":"2.0","id":%d,"method":"status"}\n' % i)
        codes = [_error(c.read())["code"] for _ in range(300)]
    assert codes == [-32603] * 300
    with_tb = [r for r in caplog.records if r.exc_info]
    assert len(with_tb) == 1  # one interval: one traceback
    assert srv.faults.counts["handler_failed"] == 300  # every one counted


def test_rate_limited_log_attaches_one_traceback_per_interval() -> None:
    records: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record)

    logger = logging.getLogger("riftd.test.ratelimit")
    logger.addHandler(Keep())
    logger.propagate = False
    now = [0.0]
    faults = RateLimitedLog(logger, interval_s=5.0, clock=lambda: now[0])
    for i in range(1000):
        now[0] = i * 0.001
        faults("boom", "it failed", logging.ERROR, exc_info=RuntimeError("x"))
    assert len(records) == 1 and records[0].exc_info is not None
    now[0] = 10.0
    faults("boom", "it failed", logging.ERROR, exc_info=RuntimeError("x"))
    assert len(records) == 2 and "999 more" in records[1].getMessage()


# ----------------------------------------------------------------------------- churn


def test_connection_churn_keeps_clients_served_and_seats_free(served: Serve, raw: MakeRaw) -> None:
    _, path, _ = served(max_clients=32)
    good = raw(path)
    stop, enough = threading.Event(), threading.Event()
    churned = [0, 0]  # per thread

    def churn(k: int) -> None:
        while not stop.is_set():
            s = socket.socket(socket.AF_UNIX)
            s.setblocking(False)
            try:
                s.connect(str(path))
            except OSError:
                pass
            s.close()
            churned[k] += 1
            if sum(churned) > 2000:
                enough.set()

    threads = [threading.Thread(target=churn, args=(k,), daemon=True) for k in range(2)]
    for t in threads:
        t.start()
    try:
        assert enough.wait(HANG_GUARD_S), "churn"
        for _ in range(10):
            assert _result(good.request("pose"))["t"] == 1.0
    finally:
        stop.set()
        for t in threads:
            t.join(HANG_GUARD_S)
    assert _result(good.request("version"))["protocol"] == 1


def test_connect_rate_per_uid_refuses_with_a_named_error(served: Serve) -> None:
    srv, path, _ = served()
    srv.admission.rate = ConnectRate(1.0, 5.0)  # 1 per second, bursts of 5
    srv.admission.clock = lambda: 0.0  # and no time passes: exactly the burst is admitted
    replies: list[JsonObject] = []
    for _ in range(20):
        s = socket.socket(socket.AF_UNIX)
        s.settimeout(HANG_GUARD_S)
        s.connect(str(path))
        try:
            s.sendall(b'{"jsonrpc":"2.0","id":1,"method":"version"}\n')
        except OSError:
            pass  # refused: the server already wrote its error line and closed
        replies.append(json.loads(s.makefile("rb").readline()))
        s.close()
    refused = [_error(r) for r in replies if "error" in r]
    assert ["error" in r for r in replies] == [False] * 5 + [True] * 15
    assert all(e["code"] == -32002 and "connect_rate_hz" in str(e["message"]) for e in refused)
    assert srv.faults.counts["connect_rate"] == len(refused) == 15


@pytest.mark.realtime
def test_vanished_clients_give_their_seats_back(wait_until: WaitUntil, served: Serve) -> None:
    """Clients that stall (replies unread, so their reading is paused) and then vanish must not keep
    their max_clients seats: the next clients are all admitted. (The reaper runs each second: this
    waits for it; the reaping itself is tests/api/test_admission.py.)"""
    srv, path, _ = served(max_clients=32)
    for _ in range(32):
        s = socket.socket(socket.AF_UNIX)
        s.connect(str(path))
        s.sendall(b"".join(FRAMES_1024 % i + b"\n" for i in range(40)))
        s.close()
    wait_until(lambda: not srv.connections, "closed connections to be reaped")
    clients = [Client(path) for _ in range(32)]
    try:
        assert all(c.call("version")["protocol"] == 1 for c in clients)
    finally:
        for c in clients:
            c.close()


def _fill(path: Path) -> list[socket.socket]:
    """Connect to ``path`` until its listen queue is full (connect says EAGAIN)."""
    fillers: list[socket.socket] = []
    for _ in range(8):
        s = socket.socket(socket.AF_UNIX)
        s.setblocking(False)
        try:
            s.connect(str(path))
        except BlockingIOError:
            s.close()
            return fillers
        fillers.append(s)
    for s in fillers:
        s.close()
    pytest.skip("could not fill the listen queue on this kernel")


def test_client_retries_a_full_listen_queue(tmp_path: Path) -> None:
    """EAGAIN from connect (the server's backlog is full) is retried with backoff until the server
    accepts, instead of failing at once; past the timeout it is an error. The backoff's sleep is where
    the queue is drained, so each retry is known to have found the queue full or free."""
    path = tmp_path / "q.sock"
    lsock = socket.socket(socket.AF_UNIX)
    lsock.bind(str(path))
    lsock.listen(0)
    fillers = _fill(path)
    accepted: list[socket.socket] = []
    waits: list[float] = []

    def drain_on_the_third_wait(seconds: float) -> None:
        waits.append(seconds)
        if len(waits) == 3:
            accepted.extend(lsock.accept()[0] for _ in fillers)

    sock = client_mod.connect(path, HANG_GUARD_S, clock=lambda: 0.0, sleep=drain_on_the_third_wait)
    assert waits == [0.005, 0.01, 0.02]  # refused while full, then connected
    conn, _ = lsock.accept()
    conn.settimeout(HANG_GUARD_S)
    sock.sendall(b"ping")
    assert conn.recv(4) == b"ping"
    fillers += _fill(path)
    times = iter([0.0, HANG_GUARD_S])  # the first try, then one after the whole timeout

    def never(seconds: float) -> None:
        raise AssertionError("no retry past the timeout")

    with pytest.raises(ConnectionError, match=f"cannot connect to riftd at {path}"):
        client_mod.connect(path, HANG_GUARD_S, clock=lambda: next(times), sleep=never)
    for s in [*fillers, *accepted, sock, conn]:
        s.close()
    lsock.close()


def _number(v: object) -> float:
    assert isinstance(v, int | float) and not isinstance(v, bool), v
    return float(v)
