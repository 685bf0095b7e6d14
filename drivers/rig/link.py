"""A line-oriented serial link shared by the rig dialects: pyserial underneath, a reader thread on top,
and :class:`LinkedRig`, what every dialect over such a link holds in common.

``serial.serial_for_url`` accepts device paths and pyserial's URLs (``socket://host:port``,
``rfc2217://host:port``, ``loop://``), so every dialect gets all of them for free. The reader thread splits
the byte stream into lines (CR, LF or CRLF), hands each to ``on_line`` and, when the port fails (a pulled
USB cable, a closed pty), calls ``on_failure`` once with a one-line reason. Writes are serialised by a lock.
"""

from __future__ import annotations

import logging
import termios
import threading
import time
from collections.abc import Callable

import serial
from riftd.drivers.rig import (
    STALL_S,
    AxisMap,
    RigCounters,
    RigError,
    RigLinkError,
    RigStatus,
    RigTimeout,
    check_position,
    fmt_pos,
)

log = logging.getLogger("riftd.drivers.rig")
MAX_LINE = 512  # a longer "line" is garbage (wrong baud rate): dropped and counted
#: this many bytes discarded in over-long lines stop the run: the port is not speaking the dialect (wrong
#: baud rate, another device, a flood); good lines between them may still get through, so it is a total
MAX_GARBAGE_BYTES = 64 * 1024


class LineLink:
    def __init__(
        self,
        url: str,
        on_line: Callable[[str], None],
        on_failure: Callable[[str], None],
        baudrate: int = 115200,
        counters: RigCounters | None = None,
    ):
        self.url = url
        self.counters = counters or RigCounters()  # discarded lines are counted here
        self._on_line = on_line
        self._on_failure = on_failure
        self.baudrate = baudrate
        self._port: serial.Serial | None = None
        self._wlock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._closing = False
        self._garbage_reported = False

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def open(self) -> None:
        try:
            self._port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=0.02)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise RigLinkError(f"cannot open rig port {self.url}: {exc}") from None
        self._thread = threading.Thread(target=self._read_loop, name="rig-reader", daemon=True)
        self._thread.start()

    def write(self, data: bytes) -> None:
        port = self._port
        if port is None:
            raise RigLinkError(f"rig port {self.url} is not open")
        try:
            with self._wlock:
                port.write(data)
                port.flush()
        except (serial.SerialException, OSError, termios.error) as exc:
            # termios.error (not an OSError): pyserial's flush() is tcdrain() on a POSIX port, and a
            # port closed under it (a pulled adapter, a pty whose other end went away) fails there
            # A pulled cable shows first as a failed write or a failed read, whichever comes first:
            # both say the link is lost.
            raise RigLinkError(f"rig link {self.url} lost on write: {exc}") from None

    def _read_loop(self) -> None:
        buf = bytearray()
        port = self._port
        if port is None:
            return
        while not self._closing:
            try:
                chunk = port.read(port.in_waiting or 1)
            except (serial.SerialException, OSError, termios.error, TypeError, AttributeError) as exc:
                if not self._closing:
                    self._on_failure(f"rig link {self.url} lost: {exc}")
                return
            if not chunk:
                continue
            buf += chunk
            while True:
                cut = min((i for i in (buf.find(b"\r"), buf.find(b"\n")) if i >= 0), default=-1)
                if cut < 0:
                    if len(buf) > MAX_LINE:
                        self._discard(len(buf))
                        buf.clear()
                    break
                line = bytes(buf[:cut])
                del buf[: cut + 1]
                if not line:
                    continue
                if len(line) > MAX_LINE:
                    self._discard(len(line))
                    continue
                text = line.decode("ascii", errors="replace").strip()
                if text:
                    try:
                        self._on_line(text)
                    except Exception:  # a parser bug must not kill the reader: log and go on
                        log.exception("rig line handler failed on %r", text)

    def _discard(self, n: int) -> None:
        self.counters.discarded_lines += 1
        self.counters.discarded_bytes += n
        if (
            self.counters.discarded_bytes >= MAX_GARBAGE_BYTES
            and not self._garbage_reported
            and not self._closing
        ):
            self._garbage_reported = True
            self._on_failure(
                f"rig on {self.url} sent {self.counters.discarded_bytes} bytes in lines over {MAX_LINE} bytes: "
                "wrong baud rate, or not a rig of this dialect"
            )

    def close(self) -> None:
        self._closing = True
        port, self._port = self._port, None
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass


class LinkedRig:
    """The part of a rig dialect that is not its protocol: the link and its first failure (which
    ``check`` raises from then on, on every thread), the newest status and who listens for it, and the
    polling thread's start and stop. A dialect supplies ``_on_line`` (the link's reader thread) and
    ``_poll_loop`` (the polling thread)."""

    dialect = ""
    _failure: RigError | None
    _status: RigStatus | None

    def __init__(
        self,
        url: str,
        axis_map: AxisMap | None,
        poll_hz: float,
        command_timeout_s: float,
        status_timeout_s: float,
        boot_s: float,
        baudrate: int,
        stall_s: float = STALL_S,
        soft_limits_deg: tuple[tuple[float, float], ...] | None = None,
    ):
        self.url = url
        self.stall_s = float(stall_s)
        self.soft_limits_deg = soft_limits_deg
        self.axis_map = axis_map or AxisMap()
        self.poll_hz = float(poll_hz)
        self.command_timeout_s = float(command_timeout_s)
        self.status_timeout_s = float(status_timeout_s)
        self.boot_s = float(boot_s)
        self.counters = RigCounters()
        self._link = LineLink(url, self._on_line, self._on_failure, baudrate=baudrate, counters=self.counters)
        self._cv = threading.Condition()
        self._failure = None
        self._status = None
        self._listeners: list[Callable[[RigStatus], None]] = []
        self._poller: threading.Thread | None = None
        self._closing = False
        self._progress_t = time.monotonic()
        self._range_armed = False  # positions are held to the soft limits once the first move is sent

    def _on_line(self, line: str) -> None:
        raise NotImplementedError

    def _poll_loop(self) -> None:
        raise NotImplementedError

    def _on_failure(self, why: str) -> None:
        self._fail(RigLinkError(why))

    def _fail(self, exc: RigError) -> None:
        """The first failure is the one reported; waiters wake to see it."""
        with self._cv:
            if self._failure is None:
                self._failure = exc
            self._cv.notify_all()

    def check(self) -> None:
        if self._failure is not None:
            raise self._failure

    def progress(self) -> tuple[float, str]:
        st = self._status
        seen = "no status report yet" if st is None else f"{st.state} at {fmt_pos(st.pos)}"
        return self._progress_t, seen + self._pending_note()

    def _pending_note(self) -> str:
        """What the dialect still waits on, for a stall's message (e.g. '; 3 lines unanswered')."""
        return ""

    def _progressed(self) -> None:
        self._progress_t = time.monotonic()

    def _moved(self, old: RigStatus | None, new: RigStatus) -> bool:
        """A status report that shows progress: a changed position or state."""
        return (
            old is None
            or old.state != new.state
            or any(abs(a - b) > 1e-6 for a, b in zip(old.pos, new.pos, strict=True))
        )

    def _stall(self, doing: str, since: float) -> RigTimeout | None:
        """The stall rule: a RigTimeout when nothing has moved for ``stall_s`` since the later of the
        last progress and ``since`` (when the wait began), else None."""
        idle = time.monotonic() - max(self._progress_t, since)
        if idle <= self.stall_s:
            return None
        _t, seen = self.progress()
        return RigTimeout(
            f"rig made no progress for {idle:.1f} s while {doing} ([rig] stall_s = {self.stall_s:g}); "
            f"last seen: {seen}"
        )

    def _check_report(self, pos: tuple[float, float, float], raw: str) -> bool:
        """Hold a reported position to what the rig can have done; a bad one fails the run at once."""
        bad = check_position(pos, self.soft_limits_deg if self._range_armed else None, raw)
        if bad is not None:
            self._fail(bad)
            return False
        return True

    def _notify(self, status: RigStatus) -> None:
        for fn in list(self._listeners):
            fn(status)

    def _start_polling(self) -> None:
        self._poller = threading.Thread(target=self._poll_loop, name="rig-poll", daemon=True)
        self._poller.start()

    def status(self) -> RigStatus | None:
        return self._status

    def add_listener(self, fn: Callable[[RigStatus], None]) -> None:
        self._listeners.append(fn)

    def close(self) -> None:
        self._closing = True
        if self._poller is not None and self._poller is not threading.current_thread():
            self._poller.join(timeout=1.0)
        self._link.close()
