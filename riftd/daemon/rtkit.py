"""RealtimeKit over D-Bus: real-time or raised priority for a thread without root, as a desktop gives it.

RealtimeKit (``org.freedesktop.RealtimeKit1`` on the system bus, object ``/org/freedesktop/RealtimeKit1``;
rtkit's ``rtkit.c`` and its D-Bus introspection ``org.freedesktop.RealtimeKit1.xml``) grants, per
thread of the calling process: ``MakeThreadRealtime(t thread, u priority)`` (SCHED_RR with
SCHED_RESET_ON_FORK, priority at most its ``MaxRealtimePriority`` property, 20 by default) and
``MakeThreadHighPriority(t thread, i priority)`` (a nice level no lower than ``MinNiceLevel``, -15 by
default). It refuses a process whose RLIMIT_RTTIME hard limit is unset or above ``RTTimeUSecMax``
(200,000 us by default), so a real-time thread that never sleeps is killed by the kernel; PipeWire's
module-rt asks the same way.

The wire protocol is jeepney's (an optional dependency: ``pip install 'riftd[realtime]'``), reached only
through this module, which types what crosses: a refusal is :class:`RtkitRefused` (the D-Bus error
name and text), an absent library, bus or service :class:`RtkitUnavailable`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

BUS_NAME = "org.freedesktop.RealtimeKit1"
OBJECT_PATH = "/org/freedesktop/RealtimeKit1"
INTERFACE = "org.freedesktop.RealtimeKit1"
PROPERTIES = "org.freedesktop.DBus.Properties"
#: A reply later than this is treated as no RealtimeKit (a wedged bus must not hold up the start).
CALL_TIMEOUT_S = 2.0
#: D-Bus errors that mean the service is not there (the bus daemon's answers, not rtkit's).
ABSENT = frozenset(
    {
        "org.freedesktop.DBus.Error.ServiceUnknown",
        "org.freedesktop.DBus.Error.NameHasNoOwner",
        "org.freedesktop.DBus.Error.Spawn.ServiceNotFound",
    }
)


class RtkitUnavailable(Exception):
    """No jeepney, no system bus, or no RealtimeKit service on it."""


class RtkitRefused(Exception):
    """RealtimeKit answered with a D-Bus error (``name``: e.g. org.freedesktop.DBus.Error.AccessDenied)."""

    def __init__(self, name: str, text: str):
        super().__init__(f"{name}: {text}" if text else name)
        self.name = name


class BusCall(Protocol):
    """One method call to RealtimeKit's object: ``(interface, method, signature, args) -> reply body``.
    Raises RtkitRefused for an error reply, RtkitUnavailable when the service is not reachable."""

    def __call__(
        self, interface: str, method: str, signature: str, args: tuple[object, ...]
    ) -> tuple[object, ...]: ...


class RealtimeKit:
    """The four requests riftd makes of RealtimeKit, over one ``BusCall``."""

    def __init__(self, call: BusCall, close: Callable[[], None] | None = None):
        self._call, self._close = call, close

    def _property(self, name: str) -> int:
        body = self._call(PROPERTIES, "Get", "ss", (INTERFACE, name))
        # Properties.Get answers one variant, which jeepney gives as (signature, value)
        value = body[0] if body else None
        if isinstance(value, tuple) and len(value) == 2:
            value = value[1]
        if not isinstance(value, int) or isinstance(value, bool):
            raise RtkitRefused("riftd.BadReply", f"property {name} answered {body!r}, not an integer")
        return value

    def max_realtime_priority(self) -> int:
        return self._property("MaxRealtimePriority")

    def min_nice_level(self) -> int:
        return self._property("MinNiceLevel")

    def rttime_usec_max(self) -> int:
        return self._property("RTTimeUSecMax")

    def make_thread_realtime(self, tid: int, priority: int) -> None:
        self._call(INTERFACE, "MakeThreadRealtime", "tu", (int(tid), int(priority)))

    def make_thread_high_priority(self, tid: int, nice: int) -> None:
        self._call(INTERFACE, "MakeThreadHighPriority", "ti", (int(tid), int(nice)))

    def close(self) -> None:
        if self._close is not None:
            self._close()


def connect(timeout_s: float = CALL_TIMEOUT_S) -> RealtimeKit:
    """RealtimeKit on the system bus, through jeepney (raises RtkitUnavailable without either)."""
    try:
        from jeepney import DBusAddress, DBusErrorResponse, new_method_call
        from jeepney.io.blocking import open_dbus_connection
        from jeepney.wrappers import unwrap_msg
    except ImportError:
        raise RtkitUnavailable("jeepney is not installed (pip install 'riftd[realtime]')") from None
    try:
        conn = open_dbus_connection(bus="SYSTEM")
    except (OSError, ValueError, KeyError) as exc:  # no socket, refused, a bad bus address
        raise RtkitUnavailable(f"no system D-Bus ({exc})") from None

    def call(interface: str, method: str, signature: str, args: tuple[object, ...]) -> tuple[object, ...]:
        address = DBusAddress(OBJECT_PATH, bus_name=BUS_NAME, interface=interface)
        try:
            reply = conn.send_and_get_reply(
                new_method_call(address, method, signature, args), timeout=timeout_s
            )
            body = unwrap_msg(reply)
        except DBusErrorResponse as exc:
            name, data = str(exc.name), exc.data
            text = str(data[0]) if isinstance(data, tuple) and data else ""
            if name in ABSENT:
                raise RtkitUnavailable(f"no RealtimeKit on the system bus ({name})") from None
            raise RtkitRefused(name, text) from None
        except (TimeoutError, OSError) as exc:
            raise RtkitUnavailable(f"the system bus did not answer ({exc or type(exc).__name__})") from None
        return tuple(body) if isinstance(body, tuple) else (body,)

    return RealtimeKit(call, conn.close)
