"""The VRPN server driven turn by turn (``poll``, an injected clock) by a client written from VRPN's
protocol: the handshake and descriptions, pong, the UDP channel the client offers, the lob
connect-back, bounded memory for a client that never reads, refusals. The frame conversion and the
velocity and prediction messages are checked against riftd's quaternion module."""

from __future__ import annotations

import math
import socket
import struct

import numpy as np
import pytest

from riftd.core import quat
from riftd.core.contracts import PoseSnapshot
from riftd.core.errors import UserError
from riftd.outputs import open_output, parse_output
from riftd.outputs import vrpn_wire as wire
from riftd.outputs.vrpn import REPORT_BACKLOG, VrpnServer


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _q(yaw: float, pitch: float, roll: float) -> tuple[float, float, float, float]:
    w, x, y, z = (float(v) for v in quat.from_euler_yxz(yaw, pitch, roll))
    return w, x, y, z


def _pose(i: int, q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)) -> PoseSnapshot:
    return PoseSnapshot(float(i), i * 1e-3, q, (0.0, 0.0, 0.0), i, "connected")


def _server(spec: str = "vrpn::0", clock: Clock | None = None) -> VrpnServer:
    return VrpnServer(parse_output(spec), clock=clock or Clock(), wallclock=lambda: 1.7e9 + 0.25, start=False)


def _tick(server: VrpnServer) -> None:
    """The next send turn: one period later on the server's injected clock."""
    clock = server._clock
    assert isinstance(clock, Clock)
    clock.t += 1.0
    server.poll(0.0)


class Client:
    """The client side as vrpn_Connection.C does it: cookie, sender and type descriptions by name."""

    def __init__(self, port: int, names: tuple[str, ...] = ("Tracker0",)) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        self.reader = wire.Reader()
        self.senders: dict[int, str] = {}
        self.types: dict[int, str] = {}
        self.names = names
        self.seq = 0

    def handshake(self, server: VrpnServer) -> bytes:
        self.sock.sendall(wire.cookie())
        for i, name in enumerate(("VRPN Control", *self.names)):
            self.send(wire.SENDER_DESCRIPTION, i, wire.name_payload(name))
        for i, name in enumerate((wire.PING, wire.PONG, wire.POS_QUAT)):
            self.send(wire.TYPE_DESCRIPTION, i, wire.name_payload(name))
        got = b""
        self.sock.settimeout(0.0)
        for _ in range(1000):
            server.poll(0.001)
            try:
                got += self.sock.recv(wire.COOKIE_SIZE - len(got))
            except BlockingIOError:
                continue
            if len(got) == wire.COOKIE_SIZE:
                return got
        pytest.fail(f"no cookie from the server: {got!r}")

    def send(self, msg_type: int, sender: int, payload: bytes) -> None:
        self.sock.sendall(wire.message(msg_type, sender, payload, 1.0, self.seq))
        self.seq += 1

    def read(self, server: VrpnServer, want: str, n: int = 1) -> list[wire.Message]:
        """Messages of type ``want`` (by the server's description), polling the server between reads."""
        out: list[wire.Message] = []
        self.sock.settimeout(0.0)
        for _ in range(1000):
            server.poll(0.0)
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                continue
            for m in self.reader.feed(data):
                if m.msg_type == wire.SENDER_DESCRIPTION:
                    self.senders[m.sender] = wire.parse_name(m.payload)
                elif m.msg_type == wire.TYPE_DESCRIPTION:
                    self.types[m.sender] = wire.parse_name(m.payload)
                elif self.types.get(m.msg_type) == want:
                    out.append(m)
            if len(out) >= n:
                return out
        pytest.fail(f"no {want} from the server: got {out}")


def test_cookie_is_vrpns_and_checks_the_major_version() -> None:
    c = wire.cookie()
    assert len(c) == 24 and c.startswith(b"vrpn: ver. 07.35  0\0")
    assert wire.check_cookie(b"vrpn: ver. 07.38  0".ljust(24, b"\0")) is None  # minor may differ
    assert "not a vrpn: ver. 07.xx" in str(wire.check_cookie(b"vrpn: ver. 08.00  0".ljust(24, b"\0")))
    assert "not a vrpn: ver. 07.xx" in str(wire.check_cookie(b"GET / HTTP/1.1\r\n\r\n".ljust(24, b"\0")))


def test_message_header_and_padding() -> None:
    m = wire.message(7, 3, b"abcde", 12.5, 9)
    assert len(m) == 24 + 8  # payload padded to 8
    assert struct.unpack(">IiiiiI", m[:24]) == (29, 12, 500000, 3, 7, 9)  # length excludes padding
    (back,) = wire.Reader().feed(m)
    assert (back.msg_type, back.sender, back.seq, back.payload) == (7, 3, 9, b"abcde")
    r = wire.Reader()
    assert r.feed(m[:10]) == [] and len(r.feed(m[10:])) == 1  # split across reads
    with pytest.raises(wire.WireError, match="length 4"):
        wire.Reader().feed(struct.pack(">IiiiiI", 4, 0, 0, 0, 0, 0))
    with pytest.raises(wire.WireError, match="length 1000000"):
        wire.Reader().feed(struct.pack(">IiiiiI", 1_000_000, 0, 0, 0, 0, 0))


def test_frame_conversion_worked_example() -> None:
    """docs/outputs.md: the head turned 90 deg to the left (yaw +90 about +Y) is VRPN (0, 0.7071, 0, 0.7071)."""
    q = _q(math.radians(90), 0.0, 0.0)
    assert wire.vrpn_quat(q) == pytest.approx((0.0, math.sqrt(0.5), 0.0, math.sqrt(0.5)))
    _, pos, xyzw = wire.unpack_pos_quat(wire.pos_quat(0, (0.0, 0.0, 0.0), (-2.0, 0.0, -2.0, 0.0)))
    assert pos == (0.0, 0.0, 0.0) and xyzw == pytest.approx((0.0, math.sqrt(0.5), 0.0, math.sqrt(0.5)))


def test_velocity_rotates_the_pose_over_dt_in_the_world_frame() -> None:
    q = _q(0.3, -0.2, 0.4)
    omega = (0.5, -1.0, 2.0)  # rad/s, head frame
    _, vel, vq, dt = wire.unpack_velocity(wire.velocity(0, q, omega, 0.01))
    assert vel == (0.0, 0.0, 0.0) and dt == 0.01
    dq = np.array([vq[3], vq[0], vq[1], vq[2]])  # back to (w, x, y, z)
    after = quat.mul(dq, q)  # q(t + dt) = vel_quat * q(t)
    expect = quat.mul(q, quat.exp_map(np.array(omega) * 0.01))  # head-frame rate on the right
    assert float(quat.angle_between(after, expect)) < 1e-9
    p = wire.predicted(q, omega, 0.02)
    assert float(quat.angle_between(p, quat.mul(q, quat.exp_map(np.array(omega) * 0.02)))) < 1e-9


def test_handshake_descriptions_pong_and_pose_over_tcp() -> None:
    server = _server("vrpn::0?udp=0")
    c = Client(server.port)
    assert wire.check_cookie(c.handshake(server)) is None
    c.send(0, 1, b"")  # ping (client type 0) from the client's Tracker0 (sender 1)
    (pong,) = c.read(server, wire.PONG)
    assert c.senders[pong.sender] == "Tracker0" and pong.payload == b""
    server.on_pose(_pose(1, (math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0)))
    _tick(server)
    (m,) = c.read(server, wire.POS_QUAT)
    sensor, pos, xyzw = wire.unpack_pos_quat(m.payload)
    assert c.senders[m.sender] == "Tracker0" and sensor == 0 and pos == (0.0, 0.0, 0.0)
    assert xyzw == pytest.approx((0.0, math.sqrt(0.5), 0.0, math.sqrt(0.5)))
    assert m.t_wall == pytest.approx(1.7e9 + 0.25)  # stamped with the wall clock the pose arrived at
    assert server.stats()["sent"] == 1
    server.close()


def test_reports_go_to_the_udp_port_the_client_offers() -> None:
    server = _server()
    c = Client(server.port)
    c.handshake(server)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    c.send(wire.UDP_DESCRIPTION, udp.getsockname()[1], b"10.9.9.9\0")  # address ignored: the TCP peer's
    c.read(server, wire.POS_QUAT, 0)
    server.on_pose(_pose(1))
    _tick(server)
    udp.settimeout(5)
    msgs = wire.split_datagram(udp.recv(2048))
    assert len(msgs) == 1 and c.types[msgs[0].msg_type] == wire.POS_QUAT
    assert wire.unpack_pos_quat(msgs[0].payload)[2] == (0.0, 0.0, 0.0, 1.0)
    server.close()


def test_lob_packet_is_answered_by_connecting_back() -> None:
    server = _server()
    listen = socket.socket()
    listen.bind(("127.0.0.1", 0))
    listen.listen()
    lob = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    msg = f"elsewhere.example {listen.getsockname()[1]}\0".encode()  # the host named is not used
    for _ in range(3):  # the client lobs each second until connected: one connection
        lob.sendto(msg, ("127.0.0.1", server.port))
    listen.settimeout(5)
    for _ in range(20):
        server.poll(0.01)
    conn, _ = listen.accept()
    conn.settimeout(5)
    server.poll(0.0)
    assert conn.recv(24) == wire.cookie()
    assert server.stats()["connections"] == 1
    lob.sendto(b"GET /\0", ("127.0.0.1", server.port))
    for _ in range(5):
        server.poll(0.01)
    assert server.stats()["refused"] == 1
    server.close()


def test_a_client_that_never_reads_costs_bounded_memory_and_other_clients_nothing() -> None:
    server = _server("vrpn::0?udp=0&velocity=1")
    stuck = Client(server.port)
    stuck.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stuck.handshake(server)
    good = Client(server.port)
    good.handshake(server)
    for i in range(5000):
        server.on_pose(_pose(i))
        _tick(server)
        if i % 50 == 0:
            good.read(server, wire.POS_QUAT, 0)
    peers = list(server._peers.values())
    assert len(peers) == 2
    assert max(len(p.out) for p in peers) <= REPORT_BACKLOG + 256
    assert server.stats()["dropped"] > 0
    (last,) = good.read(server, wire.POS_QUAT, 1)[-1:]
    assert server.stats()["sent"] >= 5000  # the reading client got every pose
    server.close()
    assert last.payload == wire.pos_quat(0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))


def test_bad_streams_are_dropped_with_a_reason(caplog: pytest.LogCaptureFixture) -> None:
    clock = Clock()
    server = _server(clock=clock)
    http = socket.create_connection(("127.0.0.1", server.port))
    http.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
    garbage = Client(server.port)
    garbage.handshake(server)
    garbage.sock.sendall(struct.pack(">IiiiiI", 3, 0, 0, 0, 0, 0))
    silent = socket.create_connection(("127.0.0.1", server.port))
    for _ in range(20):
        server.poll(0.01)
    clock.t += 11.0
    server.poll(0.0)
    assert server.stats()["clients"] == 0 and server.stats()["refused"] == 3
    text = caplog.text
    assert "not a vrpn: ver. 07.xx cookie: 'GET / HTTP/1.1" in text
    assert "message length 3 outside" in text and "no VRPN cookie within 10 s" in text
    http.close()
    silent.close()
    server.close()


def test_specs_and_refusals() -> None:
    t = parse_output("vrpn")
    assert (t.host, t.port) == ("127.0.0.1", 3883)
    assert parse_output("vrpn:4000").port == 4000
    assert parse_output("vrpn:0.0.0.0:4000?name=Head&velocity=1&predict=20").params["name"] == "Head"
    with pytest.raises(
        UserError, match=r"unknown parameter hz .*it takes: rate, name, velocity, predict, udp"
    ):
        parse_output("vrpn::4000?hz=3")
    with pytest.raises(UserError, match="predict must be in"):
        open_output("vrpn::0?predict=5000")
    with pytest.raises(UserError, match="velocity must be 0 or 1"):
        open_output("vrpn::0?velocity=maybe")
    first = open_output("vrpn::0")
    assert isinstance(first, VrpnServer)
    with pytest.raises(UserError, match=r"cannot listen on 127\.0\.0\.1:.*in use"):
        open_output(f"vrpn::{first.port}")
    first.close()


def test_neck_position_is_reported_when_asked() -> None:
    """``neck=1``: the position the composition root's neck model gives for the pose sent."""
    seen: list[tuple[float, float, float, float]] = []

    def neck(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
        seen.append(q)
        return (0.01, -0.02, 0.03)

    server = VrpnServer(parse_output("vrpn::0?udp=0&neck=1"), neck, clock=Clock(), start=False)
    c = Client(server.port)
    c.handshake(server)
    q = _q(0.5, 0.0, 0.0)
    server.on_pose(_pose(1, q))
    _tick(server)
    (m,) = c.read(server, wire.POS_QUAT)
    assert wire.unpack_pos_quat(m.payload)[1] == (0.01, -0.02, 0.03) and seen == [q]
    server.close()
    with pytest.raises(UserError, match="neck=1 needs the neck model"):
        open_output("vrpn::0?neck=1")


def test_the_neck_model_position_of_the_cli() -> None:
    """riftd run/replay pass the tracker's neck model: zero looking ahead, the eyes swing on the pivot."""
    from riftd.cli.service import neck_position

    assert neck_position((1.0, 0.0, 0.0, 0.0)) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    x, y, z = neck_position(_q(0.0, math.radians(-90), 0.0))  # looking straight down
    assert (x, y, z) == pytest.approx((0.0, -0.0805 - 0.075, 0.0805 - 0.075), abs=1e-9)
