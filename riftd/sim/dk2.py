"""A fake hidapi for testing the live link without hardware.

``FakeHidDevice`` is a simulated DK2 behind a hidapi-style handle: it has the methods of hidapi's
``hid.device`` (open_path, read, get_feature_report, send_feature_report, set_nonblocking, close,
get_manufacturer_string, ...), serves IN reports from a capture or from synth, answers feature GETs,
records every feature write with the time it happened, and can be unplugged, replugged or made to
refuse opening for lack of permission. ``FakeHidModule`` stands in for the ``hid`` module
(``enumerate`` and ``device``) and owns the fake devices currently on the "bus".

Time: pass ``clock`` (e.g. a ``FakeClock``) and ``report_period_s``; each report served advances a
FakeClock by that period, so tests of keep-alive timing need no sleeps. The firmware's command
keep-alive is simulated: without a SET for the KeepAliveMux interval the stream stops.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from riftd.drivers.dk2 import codec

DK2_VID, DK2_PID = 0x2833, 0x0021


class FakeClock:
    """A monotonic clock that moves only when told (``advance``) or when a fake device serves a report."""

    def __init__(self, t: float = 1000.0):
        self.t = float(t)

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt

    def sleep(self, dt: float) -> None:  # drop-in for time.sleep
        self.t += max(dt, 0.0)


class FakeHidDevice:
    """One simulated DK2 (and the hidapi handle to it; ``FakeHidModule.device()`` makes handles)."""

    def __init__(
        self,
        reports: Iterable[bytes] = (),
        features: dict[int, bytes] | None = None,
        *,
        path: bytes = b"/dev/hidraw7",
        serial: str = "FAKE0DK2SERIAL000000",
        manufacturer: str = "Oculus VR, Inc.",
        product: str = "Rift DK2",
        vendor_id: int = DK2_VID,
        product_id: int = DK2_PID,
        interface: int = 0,
        clock: Callable[[], float] | None = None,
        report_period_s: float = 0.001,
        loop: bool = False,
        enforce_keepalive: bool = True,
    ):
        self.path = path
        self.serial, self.manufacturer, self.product = serial, manufacturer, product
        self.vendor_id, self.product_id, self.interface = vendor_id, product_id, interface
        self.features = dict(codec.default_feature_reports() if features is None else features)
        self._reports = list(reports)
        self._loop = loop
        self._it: Iterator[bytes] = iter(self._reports)
        self.clock = clock
        self.report_period_s = report_period_s
        self.enforce_keepalive = enforce_keepalive
        self.plugged = True
        self.permission_denied = False
        self.opened = False
        self.nonblocking = False
        self.writes: list[tuple[float | None, bytes]] = []  # (clock time, SET data), in order
        self.gets: list[int] = []
        self.reads = 0  # reports served
        self.open_count = 0
        self._last_set: float | None = None
        self._stream_id = 11

    # -- factories ------------------------------------------------------------------------------
    @classmethod
    def from_capture(cls, path: str | os.PathLike, **kw: Any) -> FakeHidDevice:
        """Serve a capture's IN reports and answer its feature GETs (defaults for the rest)."""
        from riftd.drivers.usbmon import read_capture

        cap = read_capture(path)
        feats = codec.default_feature_reports() | cap.feature_reports()
        return cls(cap.in_payloads(), feats, **kw)

    @classmethod
    def from_synth(
        cls, motion: str = "still", seconds: float = 1.0, seed: int = 0, **kw: Any
    ) -> FakeHidDevice:
        from riftd.sim.dk2_capture import synth_capture

        res = synth_capture(None, motion, seconds, seed=seed)
        if res.report_bytes is None:
            raise ValueError(f"the synthesiser made no reports for {motion!r} over {seconds:g} s")
        return cls([r.tobytes() for r in res.report_bytes], res.features, **kw)

    # -- simulation controls --------------------------------------------------------------------
    def unplug(self) -> None:
        self.plugged = False
        self.opened = False

    def replug(self) -> None:
        self.plugged = True

    def _now(self) -> float | None:
        return self.clock() if self.clock is not None else None

    def _alive(self) -> None:
        if not self.plugged:
            raise OSError("read error")  # what cython-hidapi raises when hid_read returns -1
        if not self.opened:
            raise ValueError("not open")

    def enumerate_entry(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "vendor_id": self.vendor_id,
            "product_id": self.product_id,
            "serial_number": self.serial,
            "release_number": 0x0212,
            "manufacturer_string": self.manufacturer,
            "product_string": self.product,
            "usage_page": 0xFF00,
            "usage": 1,
            "interface_number": self.interface,
        }

    # -- hid.device methods -----------------------------------------------------------------------
    def open_path(self, path: bytes) -> None:
        if not self.plugged or path != self.path:
            raise OSError("open failed")
        if self.permission_denied:
            raise PermissionError(errno.EACCES, "Permission denied", self.path.decode())
        self.opened = True
        self.open_count += 1
        self._last_set = self._now()  # power-on / open counts as fresh

    def open(self, vendor_id: int = 0, product_id: int = 0, serial_number: str | None = None) -> None:
        self.open_path(self.path)

    def set_nonblocking(self, v: int | bool) -> int:
        self._alive()
        self.nonblocking = bool(v)
        return 0

    def read(self, max_length: int, timeout_ms: int = 0) -> list[int]:
        self._alive()
        if self.enforce_keepalive and self._expired():
            return self._timed_out(timeout_ms)  # FW withholds IN reports after the keep-alive expired
        try:
            data = next(self._it)
        except StopIteration:
            if not (self._loop and self._reports):
                return self._timed_out(timeout_ms)
            self._it = iter(self._reports)
            data = next(self._it)
        self.reads += 1
        if self.clock is not None and hasattr(self.clock, "advance"):
            self.clock.advance(self.report_period_s)
        if self._stream_id == 1 and data[:1] == b"\x0b":  # switched to DK1 format by report 8
            data = bytes([1]) + data[1:62]
        return list(data[:max_length])

    def _timed_out(self, timeout_ms: int) -> list[int]:
        """Nothing to read: a blocking read waits its timeout (on a FakeClock, instantly)."""
        if timeout_ms > 0 and self.clock is not None and hasattr(self.clock, "advance"):
            self.clock.advance(timeout_ms / 1000)
        return []

    def _expired(self) -> bool:
        now = self._now()
        if now is None or self._last_set is None:
            return False
        ka = codec.decode_report(self.features.get(17, codec.encode_report(codec.KeepAliveMux())))
        return now - self._last_set > ka.interval_ms / 1000

    def get_feature_report(self, report_id: int, max_length: int) -> list[int]:
        self._alive()
        self.gets.append(report_id)
        data = self.features.get(report_id)
        if data is None:
            raise OSError("read error")  # the device stalls unknown reports
        return list(data[:max_length])

    def send_feature_report(self, data: bytes | list[int]) -> int:
        self._alive()
        b = bytes(data)
        self.writes.append((self._now(), b))
        self._last_set = self._now()
        rid = b[0]
        if rid == 8:
            self._stream_id = 1  # FW: report 8 switches the IN stream to the DK1 format
        elif rid == 17:
            self._stream_id = b[3] if len(b) > 3 else 11
        if rid in (2, 4, 13, 12, 17) and len(b) >= codec.FEATURE_SIZES[rid]:
            self.features[rid] = b[: codec.FEATURE_SIZES[rid]]
        return len(b)

    def get_manufacturer_string(self) -> str:
        self._alive()
        return self.manufacturer

    def get_product_string(self) -> str:
        self._alive()
        return self.product

    def get_serial_number_string(self) -> str:
        self._alive()
        return self.serial

    def write(self, data: bytes | list[int]) -> int:
        raise OSError("the DK2 has no OUT endpoint: use feature reports")

    def error(self) -> str:
        return "" if self.plugged else "device disconnected"

    def close(self) -> None:
        self.opened = False

    @property
    def sets(self) -> list[bytes]:
        return [b for _, b in self.writes]


class _Handle:
    """What ``FakeHidModule.device()`` returns: unbound until ``open_path`` finds a fake device."""

    def __init__(self, module: FakeHidModule):
        self._module = module
        self._dev: FakeHidDevice | None = None

    def open_path(self, path: bytes) -> None:
        dev = self._module.devices.get(path)
        if dev is None:
            raise OSError("open failed")
        dev.open_path(path)
        self._dev = dev

    def open(self, vendor_id: int = 0, product_id: int = 0, serial_number: str | None = None) -> None:
        for dev in self._module.devices.values():
            if dev.plugged and (dev.vendor_id, dev.product_id) == (vendor_id, product_id):
                return self.open_path(dev.path)
        raise OSError("open failed")

    def __getattr__(self, name: str) -> Any:
        if self._dev is None:
            raise ValueError("not open")
        return getattr(self._dev, name)


class FakeHidModule:
    """Stands in for the ``hid`` module: ``enumerate(vid, pid)`` lists plugged fake devices."""

    def __init__(self, *devices: FakeHidDevice):
        self.devices = {d.path: d for d in devices}

    def enumerate(self, vendor_id: int = 0, product_id: int = 0) -> list[dict[str, Any]]:
        return [
            d.enumerate_entry()
            for d in self.devices.values()
            if d.plugged and vendor_id in (0, d.vendor_id) and product_id in (0, d.product_id)
        ]

    def device(self) -> _Handle:
        return _Handle(self)
