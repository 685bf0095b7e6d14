"""A line-oriented serial link shared by the rig dialects: pyserial underneath, a reader thread on top.

``serial.serial_for_url`` accepts device paths and pyserial's URLs (``socket://host:port``,
``rfc2217://host:port``, ``loop://``), so every dialect gets all of them for free. The reader thread splits
the byte stream into lines (CR, LF or CRLF), hands each to ``on_line`` and, when the port fails (a pulled
USB cable, a closed pty), calls ``on_failure`` once with a one-line reason. Writes are serialised by a lock.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

import serial
from riftd.drivers.rig import RigLinkError

log = logging.getLogger("riftd.drivers.rig")
MAX_LINE = 512  # a longer "line" is garbage (wrong baud rate): dropped and counted


class LineLink:
    def __init__(
        self,
        url: str,
        on_line: Callable[[str], None],
        on_failure: Callable[[str], None],
        baudrate: int = 115200,
    ):
        self.url = url
        self._on_line = on_line
        self._on_failure = on_failure
        self.baudrate = baudrate
        self._port: Any = None
        self._wlock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._closing = False
        self.garbage_lines = 0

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
        except (serial.SerialException, OSError) as exc:
            # A pulled cable shows first as a failed write or a failed read, whichever comes first:
            # both say the link is lost.
            raise RigLinkError(f"rig link {self.url} lost on write: {exc}") from None

    def _read_loop(self) -> None:
        buf = bytearray()
        port = self._port
        while not self._closing:
            try:
                chunk = port.read(port.in_waiting or 1)
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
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
                        self.garbage_lines += 1
                        buf.clear()
                    break
                line = bytes(buf[:cut])
                del buf[: cut + 1]
                if not line:
                    continue
                text = line.decode("ascii", errors="replace").strip()
                if text:
                    try:
                        self._on_line(text)
                    except Exception:  # a parser bug must not kill the reader: log and go on
                        log.exception("rig line handler failed on %r", text)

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
