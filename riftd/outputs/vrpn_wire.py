"""VRPN's wire format, as its own client and server speak it (github vrpn/vrpn, ``vrpn_Connection.C``,
``vrpn_Tracker.C``, ``vrpn_BaseClass.C``; ``Format_Of_Protocol.txt``): the cookie, message framing,
the system messages and the ``vrpn_Tracker`` reports riftd sends.

* **Cookie** (``write_vrpn_cookie``): ``"vrpn: ver. 07.35"`` then two spaces and the remote log mode as a
  digit, NUL-padded to ``vrpn_cookie_size()`` = 16 + 8 = 24 bytes. Both ends send one at once after the
  TCP connection opens and check the other's (``check_vrpn_cookie``): the text up to the last ``.``
  must match (the major version); a different minor version is only noted.
* **Message** (``vrpn_Endpoint::marshall_message``): a 24-byte header of big-endian 32-bit fields,
  length (header 24 + payload, *without* padding), time (seconds, microseconds), sender, type,
  sequence number (the 5 * 4 = 20 bytes are padded to ``vrpn_ALIGN`` = 8), then the payload padded to a
  multiple of 8. The receiver rounds the length up to 8 to find the next header.
* **System messages** use negative types: -1 sender description, -2 type description (the sender field
  holds the id being described; payload: a big-endian i32 length of the NUL-terminated name, then the
  name), -3 UDP description (sender field = the UDP port, payload = the address as text), -4 log
  description, -5 disconnect. Each end numbers its own senders and types and learns the other's names
  from these; only names cross the wire, so ids are per connection.
* **UDP lob** (``vrpn_udp_request_lob_packet``): a client that has no TCP connection sends the server's
  port a UDP datagram ``"HOST PORT\\0"`` naming a TCP port it listens on; the server connects to it.
* **Tracker reports** (``vrpn_Tracker::encode_to``, ``encode_vel_to``): sensor as i32 twice (the second
  only aligns), then big-endian doubles: pos[3], quat[4] as (x, y, z, w) (``Pos_Quat``, 64 bytes);
  vel[3], vel_quat[4], vel_quat_dt (``Velocity``, 72 bytes).
* **Ping** (``vrpn_BaseClassUnique::client_mainloop``): a remote sends ``vrpn_Base ping_message`` from the
  device's sender each second while unanswered; the server answers ``vrpn_Base pong_message`` from the
  same sender. Without pongs the client prints "No response from server" after 3 s.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from riftd.core import quat

MAGIC = b"vrpn: ver. 07.35"  # the version this server speaks; VRPN 07.xx clients accept any minor
COOKIE_SIZE = 24  # vrpn_cookie_size(): vrpn_MAGICLEN (16) + vrpn_ALIGN (8)
ALIGN = 8  # vrpn_ALIGN
HEADER = struct.Struct(">IiiiiI")  # length, tv_sec, tv_usec, sender, type, sequence
HEADER_SIZE = 24  # 20 rounded up to ALIGN
MAX_MESSAGE = 64000  # vrpn_CONNECTION_TCP_BUFLEN: no message is longer
DEFAULT_PORT = 3883  # vrpn_DEFAULT_LISTEN_PORT_NO

SENDER_DESCRIPTION = -1
TYPE_DESCRIPTION = -2
UDP_DESCRIPTION = -3
LOG_DESCRIPTION = -4
DISCONNECT_MESSAGE = -5

POS_QUAT = "vrpn_Tracker Pos_Quat"
VELOCITY = "vrpn_Tracker Velocity"
PING = "vrpn_Base ping_message"
PONG = "vrpn_Base pong_message"

_POS_QUAT = struct.Struct(">ii3d4d")
_VELOCITY = struct.Struct(">ii3d4dd")


class WireError(ValueError):
    """Bytes that are not VRPN: a bad cookie, an impossible length, a truncated description."""


def cookie(log_mode: int = 0) -> bytes:
    return (MAGIC + b"  " + str(log_mode).encode()).ljust(COOKIE_SIZE, b"\0")


def check_cookie(data: bytes) -> str | None:
    """None if ``data`` (24 bytes) is a VRPN cookie of the same major version; else why not.
    Compared up to the template's last ``.`` as ``check_vrpn_cookie`` does."""
    major = MAGIC[: MAGIC.rindex(b".") + 1]
    if not data.startswith(major):
        shown = data.split(b"\0", 1)[0][:32].decode("ascii", "replace")
        return f"not a {major.decode()}xx cookie: {shown!r}"
    return None


def _pad(n: int) -> int:
    return (n + ALIGN - 1) // ALIGN * ALIGN


def message(msg_type: int, sender: int, payload: bytes, t_wall: float, seq: int) -> bytes:
    """One framed message: header, payload, padding to 8 bytes."""
    sec = math.floor(t_wall)
    usec = min(999_999, max(0, round((t_wall - sec) * 1e6)))
    head = HEADER.pack(HEADER_SIZE + len(payload), sec, usec, sender, msg_type, seq & 0xFFFFFFFF)
    return head + payload + b"\0" * (_pad(len(payload)) - len(payload))


def name_payload(name: str) -> bytes:
    raw = name.encode() + b"\0"
    return struct.pack(">i", len(raw)) + raw


def parse_name(payload: bytes) -> str:
    """The name in a sender or type description (``vrpn_Endpoint::handle_sender_message``)."""
    if len(payload) < 4:
        raise WireError(f"description of {len(payload)} bytes, shorter than its length field")
    (n,) = struct.unpack_from(">i", payload)
    if not 0 < n <= len(payload) - 4:
        raise WireError(f"description names {n} bytes but carries {len(payload) - 4}")
    return payload[4 : 4 + n].split(b"\0", 1)[0].decode("utf-8", "replace")


@dataclass(frozen=True)
class Message:
    msg_type: int
    sender: int
    t_wall: float
    seq: int
    payload: bytes


class Reader:
    """Splits a TCP byte stream into messages. It holds at most one message (``MAX_MESSAGE``) plus what
    one ``recv`` returned, so a peer cannot grow it without bound; a length outside [24, MAX_MESSAGE]
    raises ``WireError`` (the stream cannot be resynchronised)."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[Message]:
        self._buf += data
        out: list[Message] = []
        while len(self._buf) >= HEADER_SIZE:
            length, sec, usec, sender, msg_type, seq = HEADER.unpack_from(self._buf)
            if not HEADER_SIZE <= length <= MAX_MESSAGE:
                raise WireError(f"message length {length} outside [{HEADER_SIZE}, {MAX_MESSAGE}]")
            total = _pad(length)
            if len(self._buf) < total:
                break
            payload = bytes(self._buf[HEADER_SIZE:length])
            del self._buf[:total]
            out.append(Message(msg_type, sender, sec + usec * 1e-6, seq, payload))
        return out


def split_datagram(data: bytes) -> list[Message]:
    """The messages of one UDP datagram (VRPN packs several into one)."""
    r = Reader()
    msgs = r.feed(data)
    if r._buf:
        raise WireError(f"{len(r._buf)} bytes after the last whole message")
    return msgs


def parse_lob(data: bytes) -> tuple[str, int]:
    """``"HOST PORT\\0"`` of a UDP lob packet -> (host, port)."""
    text = data.split(b"\0", 1)[0].decode("ascii", "replace").split()
    if len(text) != 2 or not text[1].isdigit() or not 0 < int(text[1]) < 65536:
        raise WireError(f"not a VRPN connection request: {data[:40]!r}")
    return text[0], int(text[1])


# -- tracker reports -------------------------------------------------------------------------------


def vrpn_quat(q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """riftd's (w, x, y, z) head -> world quaternion as VRPN's (x, y, z, w), renormalised. The frame is
    riftd's world frame unchanged (right-handed, +X right, +Y up, -Z forward), which VRPN reports as the
    tracker's own frame; ``vrpn_Tracker`` defines no other."""
    w, x, y, z = (float(v) for v in quat.normalize(q))
    if w < 0.0:  # one hemisphere, so that printed values do not flip sign between reports
        w, x, y, z = -w, -x, -y, -z
    return x, y, z, w


def pos_quat(sensor: int, pos: tuple[float, float, float], q: tuple[float, float, float, float]) -> bytes:
    return _POS_QUAT.pack(sensor, sensor, *pos, *vrpn_quat(q))


def velocity(
    sensor: int, q: tuple[float, float, float, float], omega_head: tuple[float, float, float], dt: float
) -> bytes:
    """``vel`` zero (position is not tracked); ``vel_quat`` the rotation over ``vel_quat_dt`` = ``dt``
    seconds, in the tracker (world) frame, so that q(t + dt) = vel_quat * q(t):
    vel_quat = q exp(omega_head dt) q^-1."""
    qn = quat.normalize(q)
    step = quat.exp1(*(float(v) * dt for v in omega_head))
    dq = quat.mul1(quat.mul1(qn.tolist(), step.tolist()).tolist(), quat.conj(qn).tolist())
    x, y, z, w = vrpn_quat((float(dq[0]), float(dq[1]), float(dq[2]), float(dq[3])))
    return _VELOCITY.pack(sensor, sensor, 0.0, 0.0, 0.0, x, y, z, w, dt)


def predicted(
    q: tuple[float, float, float, float], omega_head: tuple[float, float, float], horizon_s: float
) -> tuple[float, float, float, float]:
    """q extrapolated ``horizon_s`` ahead at constant head-frame angular velocity: q exp(omega h)."""
    step = quat.exp1(*(float(v) * horizon_s for v in omega_head))
    p = quat.normalize(quat.mul1(list(q), step.tolist()))
    return float(p[0]), float(p[1]), float(p[2]), float(p[3])


def unpack_pos_quat(payload: bytes) -> tuple[int, tuple[float, ...], tuple[float, ...]]:
    """(sensor, pos, quat x y z w) of a ``Pos_Quat`` payload (what ``vrpn_Tracker_Remote`` decodes)."""
    if len(payload) != _POS_QUAT.size:
        raise WireError(f"Pos_Quat of {len(payload)} bytes, expected {_POS_QUAT.size}")
    v = _POS_QUAT.unpack(payload)
    return v[0], tuple(v[2:5]), tuple(v[5:9])


def unpack_velocity(payload: bytes) -> tuple[int, tuple[float, ...], tuple[float, ...], float]:
    if len(payload) != _VELOCITY.size:
        raise WireError(f"Velocity of {len(payload)} bytes, expected {_VELOCITY.size}")
    v = _VELOCITY.unpack(payload)
    return v[0], tuple(v[2:5]), tuple(v[5:9]), v[9]
