"""``--output vrpn[:[HOST:]PORT]``: a VRPN server with one ``vrpn_Tracker`` (``Tracker0`` unless
``?name=``), so ``vrpn_print_devices Tracker0@localhost``, VRPN's Unity/Unreal clients and lab tools
receive the head pose. The wire format is in :mod:`riftd.outputs.vrpn_wire`.

How a client connects (``vrpn_Connection.C``): it either opens TCP to PORT itself (``tcp://``) or, by
default, listens on a TCP port of its own and lobs ``"HOST PORT"`` at PORT over UDP until the server
connects back. Both ends then exchange cookies and their sender and type names; the client offers a UDP
port (a UDP description) for low-latency messages, which is where VRPN servers send tracker reports, and
pings the device once a second until the server pongs. This server listens for both, TCP and UDP, on
HOST:PORT (127.0.0.1 unless a host is given). A lob is answered by connecting to the named port at the
datagram's source address, not the host it names, and a UDP offer is taken at the TCP peer's address.

Never blocking, bounded. ``on_pose`` (the pipeline's reader thread) swaps in the newest pose; the
server thread sends it to every client ``rate`` times a second (when new, and the newest once to each
client on connect). Every socket is non-blocking with a 64 KiB kernel send buffer. A client that does
not read loses reports, counted per client as ``dropped``, once 16 KiB wait for it; one that lets the
reliable messages (descriptions, pongs) pile past 256 KiB, sends a malformed stream or no cookie within
10 s is disconnected with a one-line reason. At most ``MAX_CLIENTS`` at once.

Parameters: ``rate`` (Hz, default 60), ``name`` (the tracker's name), ``velocity=1`` (also send
``vrpn_Tracker Velocity``), ``predict=MS`` (send the pose extrapolated MS ms ahead at the current
angular velocity, stamped MS ms later), ``udp=0`` (send reports over TCP even when a client offers UDP),
``neck=1`` (position from the neck model: the centre eye's displacement from where it is when looking
straight ahead, in metres; else position is zero: riftd tracks orientation only).
"""

from __future__ import annotations

import contextlib
import errno
import logging
import selectors
import socket
import threading
import time
from collections.abc import Callable

from riftd.core.contracts import PoseSnapshot
from riftd.core.errors import UserError
from riftd.core.logs import RateLimitedLog
from riftd.outputs import vrpn_wire as wire
from riftd.outputs.base import HeadPosition, OutputTarget, PoseOutput

log = logging.getLogger("riftd.outputs.vrpn")

DEFAULT_PORT = wire.DEFAULT_PORT
DEFAULT_NAME = "Tracker0"
MAX_CLIENTS = 16
SNDBUF = 64 * 1024
REPORT_BACKLOG = 16 * 1024  # pending bytes past which a client's reports are dropped
RELIABLE_BACKLOG = 256 * 1024  # pending bytes past which a client is disconnected
HANDSHAKE_S = 10.0
VEL_QUAT_DT = 0.01  # s: the interval vel_quat rotates over
_RECV = 65536

# Our own ids (per connection the client learns them from our descriptions).
_SENDER = 0
_TYPES = (wire.POS_QUAT, wire.VELOCITY, wire.PONG)
_T_POS, _T_VEL, _T_PONG = range(3)


def encode(pose: PoseSnapshot) -> bytes:
    """The ``vrpn_Tracker Pos_Quat`` payload of a pose (sensor 0, position zero)."""
    return wire.pos_quat(0, (0.0, 0.0, 0.0), pose.q)


class _Peer:
    """One client connection: its streams, what it told us, what waits for it."""

    def __init__(self, sock: socket.socket, addr: tuple[str, int], t: float, connecting: bool):
        self.sock, self.addr, self.t_open = sock, addr, t
        self.connecting = connecting  # a connect-back still in progress
        self.ready = False  # cookies exchanged
        self.reader = wire.Reader()
        self.cookie_in = bytearray()
        self.out = bytearray()
        self.senders: dict[int, str] = {}
        self.types: dict[int, str] = {}
        self.udp: socket.socket | None = None
        self.seq = 0
        self.sent = 0
        self.dropped = 0

    def name(self) -> str:
        return f"{self.addr[0]}:{self.addr[1]}"


class VrpnServer:
    """The output's observer: ``on_pose``, ``close``, ``stats`` (as :class:`riftd.outputs.base.PoseSender`).
    With ``start=False`` no thread runs and a caller drives :meth:`poll` (the tests do, on their clock)."""

    def __init__(
        self,
        target: OutputTarget,
        head_position: HeadPosition | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        wallclock: Callable[[], float] = time.time,
        start: bool = True,
    ):
        self.target, self.name = target, target.text or target.scheme
        p = target.params
        self.tracker = p.get("name", DEFAULT_NAME)
        if not self.tracker or len(self.tracker) > 100 or not self.tracker.isprintable():
            raise UserError(f"--output {target.text!r}: name must be 1-100 printable characters")
        self.velocity = _flag(target, "velocity", False)
        self.use_udp = _flag(target, "udp", True)
        self.predict_s = _predict_s(target)
        self.head_position = head_position if _flag(target, "neck", False) else None
        if _flag(target, "neck", False) and head_position is None:
            raise UserError(
                f"--output {target.text!r}: neck=1 needs the neck model, which this command lacks"
            )
        self._clock, self._wall = clock, wallclock
        self._sel = selectors.DefaultSelector()
        self._tcp, self._udp = _listen(target)
        self._sel.register(self._tcp, selectors.EVENT_READ, None)
        self._sel.register(self._udp, selectors.EVENT_READ, None)
        self.port = self._tcp.getsockname()[1]
        self._peers: dict[socket.socket, _Peer] = {}
        self._latest: tuple[PoseSnapshot, float] | None = None
        self._sent_pose: PoseSnapshot | None = None
        self.received = 0
        self.poses = 0  # poses picked for sending
        self.errors = 0
        self.connections = 0
        self.refused = 0
        self.dropped = 0
        self._sent_closed = 0  # reports sent to clients since gone
        self._faults = RateLimitedLog(log)
        self._period = 1.0 / target.rate_hz
        self._next = clock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if start:
            self._thread = threading.Thread(target=self._run, name="riftd-output-vrpn", daemon=True)
            self._thread.start()

    # -- observer ------------------------------------------------------------------------------------
    def on_pose(self, pose: PoseSnapshot) -> None:
        self._latest = (pose, self._wall())  # one reference swap: never blocks
        self.received += 1

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self._send_newest()
        for peer in list(self._peers.values()):
            self._flush(peer)
            self._drop(peer, None)
        self._sel.close()
        self._tcp.close()
        self._udp.close()
        log.info("output closed", extra={"fields": {"output": self.name, **self.stats()}})

    def thread_ids(self) -> list[int]:
        tid = self._thread.native_id if self._thread is not None else None
        return [] if tid is None else [tid]

    def stats(self) -> dict[str, int]:
        peers = list(self._peers.values())  # a copy: the server thread may add or drop a client meanwhile
        return {
            "received": self.received,
            "sent": self._sent_closed + sum(p.sent for p in peers),
            "superseded": max(0, self.received - self.poses),
            "errors": self.errors,
            "clients": len(peers),
            "connections": self.connections,
            "refused": self.refused,
            "dropped": self.dropped,
        }

    # -- the server thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.poll(min(self._period, 0.1))  # wakes often enough for close() and handshake limits
            except Exception as exc:  # a bug must not kill the output silently
                self.errors += 1
                self._faults("loop", f"output {self.name}: {type(exc).__name__}: {exc}")

    def poll(self, timeout: float) -> None:
        """One turn: wait up to ``timeout`` (or the next send) for sockets, handle them, send if due."""
        now = self._clock()
        wait = max(0.0, min(timeout, self._next - now))
        for key, events in self._sel.select(wait):
            sock = key.fileobj
            assert isinstance(sock, socket.socket)
            if sock is self._tcp:
                self._accept()
            elif sock is self._udp:
                self._lob()
            elif sock in self._peers:
                self._service(self._peers[sock], events)
        now = self._clock()
        for peer in list(self._peers.values()):
            if not peer.ready and now - peer.t_open > HANDSHAKE_S:
                self._drop(peer, f"no VRPN cookie within {HANDSHAKE_S:g} s")
        if now >= self._next:
            self._next = max(self._next + self._period, now)
            self._send_newest()

    def _accept(self) -> None:
        for _ in range(MAX_CLIENTS):  # every connection waiting, a bounded number per turn
            try:
                sock, addr = self._tcp.accept()
            except OSError:
                return
            self._add(sock, (addr[0], addr[1]), connecting=False)

    def _lob(self) -> None:
        try:
            data, src = self._udp.recvfrom(512)
            _, port = wire.parse_lob(data)
        except (OSError, wire.WireError) as exc:
            self.refused += 1
            self._faults("lob", f"output {self.name}: UDP datagram ignored: {exc}")
            return
        addr = (src[0], port)
        if any(p.addr == addr for p in self._peers.values()):
            return  # the client lobs once a second until connected; this one is connecting
        sock = socket.socket(self._tcp.family, socket.SOCK_STREAM)
        sock.setblocking(False)
        err = sock.connect_ex(addr)
        if err not in (0, errno.EINPROGRESS):
            sock.close()
            self.refused += 1
            self._faults("lob", f"output {self.name}: cannot connect back to {addr[0]}:{port}: errno {err}")
            return
        self._add(sock, addr, connecting=err != 0)

    def _add(self, sock: socket.socket, addr: tuple[str, int], *, connecting: bool) -> None:
        if len(self._peers) >= MAX_CLIENTS:
            sock.close()
            self.refused += 1
            self._faults("full", f"output {self.name}: {addr[0]}:{addr[1]} refused: {MAX_CLIENTS} clients")
            return
        sock.setblocking(False)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SNDBUF)
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        peer = _Peer(sock, addr, self._clock(), connecting)
        self._peers[sock] = peer
        self.connections += 1
        peer.out += wire.cookie()
        self._sel.register(sock, selectors.EVENT_READ | selectors.EVENT_WRITE, None)
        self._flush(peer)

    def _service(self, peer: _Peer, events: int) -> None:
        if peer.connecting and events & selectors.EVENT_WRITE:
            err = peer.sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
            if err:
                self._drop(peer, f"connect back failed: errno {err}")
                return
            peer.connecting = False
        if events & selectors.EVENT_READ:
            try:
                data = peer.sock.recv(_RECV)
            except BlockingIOError:
                data = None
            except OSError as exc:
                self._drop(peer, f"receive failed: {exc}")
                return
            if data == b"":
                self._drop(peer, None)
                return
            if data:
                try:
                    self._received(peer, data)
                except wire.WireError as exc:
                    self._drop(peer, str(exc))
                    return
        self._flush(peer)

    def _received(self, peer: _Peer, data: bytes) -> None:
        if not peer.ready:
            need = wire.COOKIE_SIZE - len(peer.cookie_in)
            peer.cookie_in += data[:need]
            data = data[need:]
            if len(peer.cookie_in) < wire.COOKIE_SIZE:
                return
            why = wire.check_cookie(bytes(peer.cookie_in))
            if why:
                raise wire.WireError(why)
            peer.ready = True
            self._describe(peer)
            if self._sent_pose is not None and self._latest is not None:
                self._report(peer, *self._latest)  # a late client gets the newest pose at once
        for msg in peer.reader.feed(data):
            self._handle(peer, msg)

    def _describe(self, peer: _Peer) -> None:
        now = self._wall()
        self._queue(peer, wire.SENDER_DESCRIPTION, _SENDER, wire.name_payload(self.tracker), now)
        for i, name in enumerate(_TYPES):
            self._queue(peer, wire.TYPE_DESCRIPTION, i, wire.name_payload(name), now)

    def _handle(self, peer: _Peer, msg: wire.Message) -> None:
        if msg.msg_type == wire.SENDER_DESCRIPTION:
            peer.senders[msg.sender] = wire.parse_name(msg.payload)
        elif msg.msg_type == wire.TYPE_DESCRIPTION:
            peer.types[msg.sender] = wire.parse_name(msg.payload)
        elif msg.msg_type == wire.UDP_DESCRIPTION:
            self._offer_udp(peer, msg.sender)
        elif msg.msg_type == wire.DISCONNECT_MESSAGE:
            raise wire.WireError("client sent disconnect")
        elif msg.msg_type >= 0 and peer.types.get(msg.msg_type) == wire.PING:
            if peer.senders.get(msg.sender) == self.tracker:
                self._queue(peer, _T_PONG, _SENDER, b"", self._wall())
            else:
                self._faults(
                    "name",
                    f"output {self.name}: {peer.name()} asks for {peer.senders.get(msg.sender)!r}; "
                    f"this server serves {self.tracker!r} (?name=)",
                )
        # Log descriptions and the tracker's requests (To_Room, workspace, update rate) need no answer.

    def _offer_udp(self, peer: _Peer, port: int) -> None:
        if not self.use_udp or peer.udp is not None or not 0 < port < 65536:
            return
        udp = socket.socket(peer.sock.family, socket.SOCK_DGRAM)
        udp.setblocking(False)
        try:
            udp.connect((peer.addr[0], port))
        except OSError as exc:
            udp.close()
            self._faults("udp", f"output {self.name}: {peer.name()}: UDP offer not taken: {exc}")
            return
        peer.udp = udp

    def _queue(self, peer: _Peer, msg_type: int, sender: int, payload: bytes, t_wall: float) -> None:
        """A reliable message (TCP): a client that lets these pile up is disconnected."""
        peer.out += wire.message(msg_type, sender, payload, t_wall, peer.seq)
        peer.seq += 1
        if len(peer.out) > RELIABLE_BACKLOG:
            self._drop(peer, f"not reading: {len(peer.out)} bytes wait for it")

    # -- sending -------------------------------------------------------------------------------------
    def _send_newest(self) -> None:
        latest = self._latest
        if latest is None or latest[0] is self._sent_pose:
            return
        self._sent_pose = latest[0]
        self.poses += 1
        for peer in list(self._peers.values()):
            if peer.ready:
                self._report(peer, *latest)
                if peer.sock in self._peers:
                    self._flush(peer)

    def _report(self, peer: _Peer, pose: PoseSnapshot, t_wall: float) -> None:
        """The pose (and velocity) messages, over the client's UDP port when it offered one."""
        q, stamp = pose.q, t_wall
        try:
            if self.predict_s > 0.0:
                q, stamp = wire.predicted(q, pose.angular_velocity, self.predict_s), t_wall + self.predict_s
            pos = self.head_position(q) if self.head_position is not None else (0.0, 0.0, 0.0)
            data = wire.message(_T_POS, _SENDER, wire.pos_quat(0, pos, q), stamp, peer.seq)
            peer.seq += 1
            if self.velocity:
                body = wire.velocity(0, q, pose.angular_velocity, VEL_QUAT_DT)
                data += wire.message(_T_VEL, _SENDER, body, stamp, peer.seq)
                peer.seq += 1
        except (ValueError, OverflowError) as exc:
            self.errors += 1
            self._faults("encode", f"output {self.name}: pose not encodable: {exc}")
            return
        if peer.udp is not None:
            try:
                peer.udp.send(data)
                peer.sent += 1
            except BlockingIOError:
                peer.dropped += 1
                self.dropped += 1
            except OSError as exc:  # the client's UDP port closed: count, keep TCP
                self.errors += 1
                self._faults("udp-send", f"output {self.name}: {peer.name()}: UDP send failed: {exc}")
            return
        if len(peer.out) > REPORT_BACKLOG:
            peer.dropped += 1
            self.dropped += 1
            return
        peer.out += data
        peer.sent += 1

    def _flush(self, peer: _Peer) -> None:
        """Send what waits; watch for writability only while something waits (else select spins)."""
        if not peer.connecting and peer.out:
            try:
                n = peer.sock.send(peer.out)
            except BlockingIOError:
                n = 0
            except OSError as exc:
                self._drop(peer, f"send failed: {exc}")
                return
            del peer.out[:n]
        want = selectors.EVENT_READ | (selectors.EVENT_WRITE if peer.connecting or peer.out else 0)
        if peer.sock in self._peers and self._sel.get_key(peer.sock).events != want:
            self._sel.modify(peer.sock, want, None)

    def _drop(self, peer: _Peer, why: str | None) -> None:
        if self._peers.pop(peer.sock, None) is None:
            return
        self._sent_closed += peer.sent
        if why is not None:
            self.refused += 1
            log.warning(f"output {self.name}: client {peer.name()} disconnected: {why}")
        with contextlib.suppress(KeyError, ValueError):
            self._sel.unregister(peer.sock)
        peer.sock.close()
        if peer.udp is not None:
            peer.udp.close()


def _flag(target: OutputTarget, key: str, default: bool) -> bool:
    text = target.params.get(key)
    if text is None:
        return default
    if text.lower() in ("1", "true", "yes", "on", ""):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise UserError(f"--output {target.text!r}: {key} must be 0 or 1, got {text!r}")


def _predict_s(target: OutputTarget) -> float:
    text = target.params.get("predict", "0")
    try:
        ms = float(text)
    except ValueError:
        raise UserError(f"--output {target.text!r}: predict must be milliseconds, got {text!r}") from None
    if not 0.0 <= ms <= 1000.0:
        raise UserError(f"--output {target.text!r}: predict must be in [0, 1000] ms, got {ms:g}")
    return ms / 1000.0


def _listen(target: OutputTarget) -> tuple[socket.socket, socket.socket]:
    """TCP and UDP sockets on HOST:PORT (PORT 0: any free port, the same for both)."""
    try:
        infos = socket.getaddrinfo(target.host, target.port, type=socket.SOCK_STREAM)
        family, _, _, _, addr = infos[0]
        tcp = socket.socket(family, socket.SOCK_STREAM)
        tcp.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        tcp.bind(addr)
        tcp.listen(MAX_CLIENTS)
        udp = socket.socket(family, socket.SOCK_DGRAM)
        try:
            udp.bind((addr[0], tcp.getsockname()[1], *addr[2:]))
        except OSError:
            tcp.close()
            udp.close()
            raise
    except OSError as exc:
        raise UserError(
            f"--output {target.text!r}: cannot listen on {target.host}:{target.port}: {exc}"
        ) from None
    tcp.setblocking(False)
    udp.setblocking(False)
    return tcp, udp


OUTPUT = PoseOutput(
    DEFAULT_PORT,
    encode,
    serve=VrpnServer,
    params=("name", "velocity", "predict", "udp", "neck"),
)
