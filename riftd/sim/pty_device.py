"""A serial device simulated behind a pseudo-terminal: clients open ``path`` like a USB serial port.

The simulator keeps its own copy of the slave side open so a client closing and reopening the port
(as pyserial does) does not give the master EIO; ``pull_cable()`` closes both ends, which is what a
client sees when a USB-serial adapter is unplugged: its reads fail.
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty
from typing import Self


class PtyDevice:
    """Subclasses implement ``on_bytes(data)`` and ``tick(now)``; ``send(bytes)`` writes to the client."""

    tick_s = 0.002

    def __init__(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no CR/LF translation: a plain byte pipe like a UART
        self.path = os.ttyname(self._slave)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.lock = threading.RLock()
        self.pulled = False
        self.muted = False  # stop answering (a hung board): reads are still drained

    def start(self) -> Self:
        self._thread = threading.Thread(target=self._loop, name=type(self).__name__, daemon=True)
        self._thread.start()
        return self

    def send(self, data: bytes) -> None:
        if self.pulled or self.muted:
            return
        try:
            os.write(self._master, data)
        except OSError:
            pass  # nobody listening: a UART talks into the void too

    def send_some(self, data: bytes) -> int:
        """Write what the pty takes now, without blocking (a flood must not block the device's thread
        once its client stops reading); returns how many bytes went."""
        if self.pulled or self.muted:
            return 0
        try:
            os.set_blocking(self._master, False)
            try:
                return os.write(self._master, data)
            finally:
                os.set_blocking(self._master, True)
        except OSError:  # BlockingIOError: full; other errors: nobody listening
            return 0

    def on_bytes(self, data: bytes) -> None:
        raise NotImplementedError

    def tick(self, now: float) -> None:
        pass

    def _loop(self) -> None:
        while not self._stop.is_set() and not self.pulled:
            try:
                ready, _, _ = select.select([self._master], [], [], self.tick_s)
            except (OSError, ValueError):
                return
            with self.lock:
                if ready:
                    try:
                        data = os.read(self._master, 4096)
                    except OSError:
                        data = b""
                    if data:
                        self.on_bytes(data)
                self.tick(time.monotonic())

    def pull_cable(self) -> None:
        """Both ends gone, like an unplugged adapter."""
        with self.lock:
            self.pulled = True
        for fd in (self._slave, self._master):
            try:
                os.close(fd)
            except OSError:
                pass

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        if not self.pulled:
            self.pull_cable()
