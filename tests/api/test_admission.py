"""Admission (riftd.api.admission) on socket pairs and a virtual clock: the peer's uid, the per-uid
connect rate (exact counts), the max_clients seats and reaping the seats of peers that have gone."""

from __future__ import annotations

import json
import logging
import os
import socket
from collections.abc import Iterator

import pytest

from riftd.api import admission
from riftd.api.admission import Admission, ConnectRate, peer_credentials, reap
from riftd.core.contracts import JsonObject
from riftd.core.logs import RateLimitedLog


class Seat:
    """A seated connection: one end of a socket pair (the server's), the client's end beside it."""

    def __init__(self, seats: list[Seat]):
        self.sock, self.peer = socket.socketpair()
        self.closing = False
        self.seats = seats
        seats.append(self)

    def hang_up(self) -> None:
        self.closing = True
        self.seats.remove(self)

    def close(self) -> None:
        self.sock.close()
        self.peer.close()


@pytest.fixture
def seats() -> Iterator[list[Seat]]:
    made: list[Seat] = []
    yield made
    for s in list(made):
        s.close()


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _admission(max_clients: int = 4, rate: float = 1.0) -> tuple[Admission, RateLimitedLog, Clock]:
    faults = RateLimitedLog(logging.getLogger("riftd.test.admission"))
    clock = Clock()
    return Admission(max_clients, rate, faults, clock), faults, clock


def _connect() -> tuple[socket.socket, socket.socket]:
    """(the server's end, the client's end)."""
    server_end, client_end = socket.socketpair()
    client_end.settimeout(10.0)
    return server_end, client_end


def _refusal(client_end: socket.socket) -> JsonObject:
    """The one error line a refused client reads, after which the server's end is closed."""
    data = b""
    while chunk := client_end.recv(4096):
        data += chunk
    client_end.close()
    assert data.endswith(b"\n") and data.count(b"\n") == 1, data
    msg = json.loads(data)
    assert isinstance(msg, dict) and msg["id"] is None
    err = msg["error"]
    assert isinstance(err, dict)
    return err


def test_peer_credentials_are_the_process_at_the_other_end() -> None:
    a, b = socket.socketpair()
    try:
        assert peer_credentials(a) == (os.getpid(), os.getuid(), os.getgid())
    finally:
        a.close()
        b.close()


def test_connect_rate_is_a_token_bucket_per_uid() -> None:
    rate = ConnectRate(rate_hz=2.0, burst=5.0)
    assert [rate.allow(1000, 0.0) for _ in range(7)] == [True] * 5 + [False] * 2
    assert rate.allow(1001, 0.0)  # another uid has its own bucket
    assert not rate.allow(1000, 0.49) and rate.allow(1000, 0.5)  # one token per 1 / rate_hz
    assert [rate.allow(1000, 100.0) for _ in range(6)] == [True] * 5 + [False]  # never more than burst


def test_the_own_user_is_admitted_and_another_uid_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    adm, faults, _ = _admission()
    server_end, client_end = _connect()
    assert adm.admit(server_end, []) == (os.getpid(), os.getuid(), os.getgid())
    server_end.close()
    client_end.close()
    monkeypatch.setattr(admission, "peer_credentials", lambda sock: (4242, os.getuid() + 1, 100))
    server_end, client_end = _connect()
    assert adm.admit(server_end, []) is None
    err = _refusal(client_end)
    assert err == {"code": -32001, "message": "permission denied: riftd serves only its own user"}
    assert faults.counts == {"foreign_uid": 1}


def test_unreadable_credentials_are_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    def fail(sock: socket.socket) -> tuple[int, int, int]:
        raise OSError("ENOTSOCK")

    monkeypatch.setattr(admission, "peer_credentials", fail)
    adm, _, _ = _admission()
    server_end, client_end = _connect()
    assert adm.admit(server_end, []) is None
    err = _refusal(client_end)
    assert err["code"] == -32001 and "cannot read peer credentials" in str(err["message"])


def test_connect_rate_refuses_exactly_past_the_burst_and_names_the_setting() -> None:
    adm, faults, clock = _admission(max_clients=5, rate=1.0)  # bursts of max(rate, max_clients) = 5
    outcomes = []
    for _ in range(20):
        server_end, client_end = _connect()
        peer = adm.admit(server_end, [])
        outcomes.append(peer is not None)
        if peer is None:
            err = _refusal(client_end)
            assert err["code"] == -32002 and "[server] connect_rate_hz" in str(err["message"])
        else:
            server_end.close()
            client_end.close()
    assert outcomes == [True] * 5 + [False] * 15
    assert faults.counts["connect_rate"] == 15
    clock.now += 1.0  # one second later: one more
    for expect in (True, False):
        server_end, client_end = _connect()
        assert (adm.admit(server_end, []) is not None) is expect
        server_end.close()
        client_end.close()


def test_full_seats_refuse_until_a_gone_peer_is_reaped(seats: list[Seat]) -> None:
    adm, faults, _ = _admission(max_clients=3, rate=1000.0)
    for _ in range(3):
        Seat(seats)
    server_end, client_end = _connect()
    assert adm.admit(server_end, seats) is None
    assert _refusal(client_end) == {"code": -32002, "message": "too many clients (3)"}
    assert faults.counts["too_many_clients"] == 1
    seats[1].peer.close()  # that client vanished: its seat goes to the next one
    gone = seats[1]
    server_end, client_end = _connect()
    assert adm.admit(server_end, seats) is not None
    assert gone.closing and gone not in seats and len(seats) == 2
    gone.sock.close()
    server_end.close()
    client_end.close()


def test_reap_drops_only_the_connections_whose_peer_is_gone(seats: list[Seat]) -> None:
    for _ in range(6):
        Seat(seats)
    first = list(seats)
    gone = [first[0], first[3], first[5]]
    for s in gone:
        s.peer.close()
    closing = first[4]
    closing.closing = True  # already being closed: not the reaper's
    closing.peer.close()
    assert reap(list(seats)) == 3
    assert all(s.closing and s not in seats for s in gone)
    assert seats == [first[1], first[2], closing]
    assert reap(list(seats)) == 0
    for s in gone:
        s.close()
