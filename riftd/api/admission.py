"""Who gets a connection (docs/security.md, "The socket"): the peer's uid (SO_PEERCRED), a per-uid
connect-rate bucket, the ``max_clients`` seats, and reaping the seats of peers that have gone.

A refused connection is answered with one error line and closed before any transport exists, so a
connect/close storm costs the other clients little.
"""

from __future__ import annotations

import os
import select
import socket
import struct
from collections.abc import Callable, Collection, Iterable
from typing import Protocol

from riftd.api.rpc import PERMISSION_DENIED, TOO_MANY_CLIENTS, dumps, error

__all__ = ["REAP_INTERVAL_S", "Admission", "ConnectRate", "Peer", "Seat", "peer_credentials", "reap"]

REAP_INTERVAL_S = 1.0  # how often connections whose reading is paused are checked for a hang-up

#: (pid, uid, gid) of a connection's peer.
Peer = tuple[int, int, int]


def peer_credentials(sock: socket.socket) -> Peer:
    """(pid, uid, gid) of the process at the other end of a Unix socket (Linux SO_PEERCRED)."""
    raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    pid, uid, gid = struct.unpack("3i", raw)
    return int(pid), int(uid), int(gid)


def refuse_raw(sock: socket.socket, code: int, message: str) -> None:
    """Answer a connection that is not admitted with one error line and close it, without the cost
    of a transport (this path runs for every refused connect, so it stays cheap)."""
    try:
        sock.setblocking(False)
        sock.send(dumps(error(None, code, message)))
    except OSError:
        pass
    sock.close()


class ConnectRate:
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


class Seat(Protocol):
    """A connection as admission sees it: the accepted socket, and how to drop it."""

    @property
    def sock(self) -> socket.socket | None: ...
    @property
    def closing(self) -> bool: ...
    def hang_up(self) -> None: ...


def reap(seats: Iterable[Seat]) -> int:
    """Drop connections whose peer has closed; returns how many. A connection whose reading is paused
    (its replies unread, or waiting for its turn) would otherwise not notice, and keep its seat."""
    poller = select.poll()
    by_fd: dict[int, Seat] = {}
    for c in seats:
        fd = c.sock.fileno() if c.sock is not None else -1
        if fd >= 0 and not c.closing:
            poller.register(fd, select.POLLHUP | select.POLLERR)  # POLLHUP: both directions closed
            by_fd[fd] = c
    gone = [by_fd[fd] for fd, _ev in poller.poll(0) if fd in by_fd]
    for c in gone:
        c.hang_up()
    return len(gone)


class Admission:
    """Decides each accepted connection. ``clock`` (seconds) paces the connect rate: the server's
    event loop time, or a virtual clock in tests."""

    def __init__(
        self,
        max_clients: int,
        connect_rate_hz: float,
        faults: Callable[[str, str], None],
        clock: Callable[[], float],
    ):
        self.max_clients = max_clients
        self.rate = ConnectRate(connect_rate_hz, max(connect_rate_hz, float(max_clients)))
        self.faults = faults
        self.clock = clock

    def admit(self, sock: socket.socket, seated: Collection[Seat]) -> Peer | None:
        """The peer, if ``sock`` may have a seat among ``seated`` (reaped first when they fill every
        seat); else ``sock`` is answered with the reason and closed, and None returned."""
        try:
            peer = peer_credentials(sock)
        except OSError as exc:
            refuse_raw(sock, PERMISSION_DENIED, f"cannot read peer credentials: {exc}")
            return None
        pid, uid, _gid = peer
        if uid != os.getuid():
            self.faults("foreign_uid", f"refused a connection from uid {uid} (pid {pid})")
            refuse_raw(sock, PERMISSION_DENIED, "permission denied: riftd serves only its own user")
            return None
        if not self.rate.allow(uid, self.clock()):
            rate = self.rate.rate
            self.faults("connect_rate", f"refused a connection from uid {uid}: over {rate:g} connects/s")
            refuse_raw(
                sock,
                TOO_MANY_CLIENTS,
                f"too many new connections: over {rate:g} per second from uid {uid} "
                "([server] connect_rate_hz); keep one connection open, or retry later",
            )
            return None
        if len(seated) >= self.max_clients:
            reap(seated)
        if len(seated) >= self.max_clients:
            self.faults("too_many_clients", f"refused a client: {self.max_clients} connected")
            refuse_raw(sock, TOO_MANY_CLIENTS, f"too many clients ({self.max_clients})")
            return None
        return peer
