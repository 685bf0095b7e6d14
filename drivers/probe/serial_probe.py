"""The light probe over any pyserial URL: reads bytes, decodes frames, stamps each with its host arrival."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import serial
from riftd.drivers.probe import ProbeBlock
from riftd.drivers.probe.framing import FrameDecoder


class ProbeError(Exception):
    """The probe's port failed or could not be opened: one line for the user."""


class SerialProbe:
    def __init__(self, url: str, baudrate: int = 1_000_000, clock: Callable[[], float] = time.monotonic):
        self.url = url
        self.baudrate = baudrate
        self.clock = clock
        self.decoder = FrameDecoder()
        self._port: serial.Serial | None = None

    def open(self) -> None:
        try:
            self._port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=0.01)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise ProbeError(f"cannot open light probe {self.url}: {exc}") from None

    def read(self, timeout_s: float = 0.1) -> list[ProbeBlock]:
        if self._port is None:
            raise ProbeError("light probe read before open()")
        try:
            self._port.timeout = timeout_s
            data = self._port.read(max(1, self._port.in_waiting))
        except (serial.SerialException, OSError) as exc:
            raise ProbeError(f"light probe {self.url} lost: {exc}") from None
        t_host = self.clock()
        blocks = []
        for f in self.decoder.feed(data):
            t = f.t0_s + f.period_s * np.arange(f.levels.size)
            blocks.append(ProbeBlock(t, f.levels, t_host, f.seq))
        return blocks

    def close(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass
