"""The light probe over any pyserial URL: reads bytes, decodes frames, stamps each with its host arrival.

A probe that cannot be a working one stops the run with a ``ProbeError`` naming what it sent: framing
the decoder gives up on (``FramingError``), more samples per host second than ``MAX_RATE_HZ`` (a flood:
the recorder would grow without bound), or a clock that runs ahead of the host's by more than
``MAX_CLOCK_RATIO`` (its timestamps cannot be mapped to the host's)."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import serial
from riftd.drivers.probe import ProbeBlock
from riftd.drivers.probe.framing import FrameDecoder, FramingError

MAX_RATE_HZ = 20_000.0  # ten times the protocol's 2 kHz
MAX_CLOCK_RATIO = 1.5  # the probe's clock may run this much faster than the host's (plus 1 s of slack)
CHECK_AFTER_S = 1.0  # the rate checks start once this much host time has passed


class ProbeError(Exception):
    """The probe's port failed or could not be opened: one line for the user."""


class SerialProbe:
    def __init__(self, url: str, baudrate: int = 1_000_000, clock: Callable[[], float] = time.monotonic):
        self.url = url
        self.baudrate = baudrate
        self.clock = clock
        self.decoder = FrameDecoder()
        self._port: serial.Serial | None = None
        self._first: tuple[float, float] | None = None  # (host time, probe time) of the first frame
        self.samples = 0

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
        try:
            frames = self.decoder.feed(data)
        except FramingError as exc:
            raise ProbeError(f"light probe {self.url}: {exc}") from None
        blocks = []
        for f in frames:
            t = f.t0_s + f.period_s * np.arange(f.levels.size)
            blocks.append(ProbeBlock(t, f.levels, t_host, f.seq))
            self.samples += f.levels.size
        if blocks:
            self._check_rate(t_host, float(blocks[-1].t_probe_s[-1]))
        return blocks

    def _check_rate(self, t_host: float, t_probe: float) -> None:
        if self._first is None:
            self._first = (t_host, t_probe)
            return
        host_s = t_host - self._first[0]
        if host_s < CHECK_AFTER_S:
            return
        if self.samples / host_s > MAX_RATE_HZ:
            raise ProbeError(
                f"light probe {self.url} floods: {self.samples} samples in {host_s:.1f} s "
                f"(over {MAX_RATE_HZ / 1000:g} kHz; the protocol's rate is 2 kHz)"
            )
        probe_s = t_probe - self._first[1]
        if probe_s > MAX_CLOCK_RATIO * host_s + 1.0:
            raise ProbeError(
                f"light probe {self.url}: its clock advanced {probe_s:.1f} s in {host_s:.1f} s of host time: "
                "its timestamps cannot be mapped to the host's"
            )

    def close(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass
