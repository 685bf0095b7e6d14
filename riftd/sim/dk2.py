"""The fake DK2 behind a fake hidapi: the one simulated headset device, for testing the live link without
hardware.

``FakeHidDevice`` is a simulated DK2 behind a hidapi-style handle, with the methods of cython-hidapi's
``hid.device`` (open_path, read, get_feature_report, send_feature_report, set_nonblocking, close,
get_manufacturer_string, ...). What it copies, and from where:

* feature reports (docs/dk2-protocol.md section 3): GETs answered from its table (an unknown id stalls);
  SETs of Config, Range, Display, Tracking and KeepAliveMux stored and every SET that went through
  recorded with the time it happened (``writes``); report 8 switches the IN stream to the DK1 format,
  laid out as the firmware's ``g_format_dk1`` (``riftd.sim.dk2_reports.dk1_format``), until a
  KeepAliveMux asks for report 11 again (section 3.17; firmware in_report.c ``in_report_update_id``);
* the command keep-alive (section 3.17): the firmware withholds IN reports once no SET came for the
  KeepAliveMux interval since power-on (construction, ``replug``) or the last SET
  (``enforce_keepalive``); opening the node does not restart it;
* hidraw's input queue (Linux drivers/hid/hidraw.c): it holds the newest 64 reports, older ones are
  dropped (``dropped``, counted from the first read on);
* the latency tester (section 3.13 and 2): with a panel (``riftd.sim.panel.SimPanel``) the firmware
  writes FrameCount, FrameTimestamp and FrameID of the latest vsync into every live IN report; FrameID
  reads 0 while ReadPixel is off in the Display report (13);
* cython-hidapi's conventions (``hid.pyx`` 0.14-0.16 over hidapi ``linux/hid.c``; each method names the
  one it copies, ``tests/sim/test_fake_hidapi_contract.py`` holds them): ``read`` returns [] on a timeout
  and raises OSError("read error") when hid_read fails (unplugged); ``get_feature_report`` raises
  OSError("read error") on a stall or an unplug and returns the report with its id byte, at most
  ``max_length`` bytes; ``send_feature_report`` returns the bytes sent (id byte included) or -1 on a
  stall or an unplug and never raises for a failed transfer; ``open_path`` raises OSError("open
  failed") without an errno, also for a permission problem (hid_open_path returns NULL either way);
  a second ``open_path`` on one handle raises RuntimeError("already open"); every call on a closed or
  unopened handle raises ValueError("not open") but ``error``, which then gives hidapi's global error
  (why the last open failed); ``close`` twice is harmless.
* failures to order: ``fail_set_ids`` (SETs of those reports stall: -1, as a firmware busy or an
  endpoint halted makes them), ``unplug``/``replug``, ``permission_denied``. Config is stored as SET;
  UseRaw's raw-count output is not modelled (the link reads Config back and refuses raw mode).

What the IN reports hold is pluggable (a ``ReportSource``): ``CaptureReports`` serves a capture's or the
synthesiser's reports as fast as they are read; ``riftd.sim.imu_reports.LiveReports`` makes them in
real time from an IMU model (a still headset, one following a rig, ``riftd.sim.headset``).

``FakeHidModule`` stands in for the ``hid`` module (``enumerate`` and ``device``) and owns the fake
devices currently on the "bus".

Time: pass ``clock`` (e.g. a ``FakeClock``). Serving a captured report advances a FakeClock by
``report_period_s`` and a blocking read that finds nothing moves it on by its timeout, so tests of
keep-alive timing need no sleeps; on a real clock a blocking read waits until the next live report.
"""

from __future__ import annotations

import collections
import os
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Protocol

from riftd.drivers.dk2 import codec
from riftd.sim.device_clock import DeviceClock
from riftd.sim.dk2_reports import dk1_format, stamp_frame
from riftd.sim.panel import SimPanel

DK2_VID, DK2_PID = 0x2833, 0x0021
#: Reports hidraw keeps for a reader that has not read them (HIDRAW_BUFFER_SIZE, drivers/hid/hidraw.c).
HIDRAW_QUEUE = 64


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


@dataclass(frozen=True)
class InReport:
    """One IN report as the device emitted it. ``t_host``/``t_device``: when its (newest) sample was taken
    on the host's and the device's clocks, for a live report whose frame fields the firmware fills at
    read time; None for a recorded report, served as it is."""

    data: bytes
    t_host: float | None = None
    t_device: float | None = None


class ReportSource(Protocol):
    """What a ``FakeHidDevice``'s IN reports hold and when they are emitted."""

    def emitted(self, now: float | None, keep: int) -> tuple[list[InReport], int]:
        """The reports emitted since the last call, up to host time ``now`` (None: the device has no
        clock), oldest first: at most the newest ``keep``, and how many older ones were skipped."""
        ...

    def wait_s(self, now: float | None) -> float | None:
        """How long from ``now`` until the next report is emitted; None: no more will come."""
        ...


class CaptureReports:
    """A ``ReportSource`` of recorded reports, served as fast as they are read (one per read), optionally
    looping; each served report moves a ``FakeClock`` on by ``period_s``."""

    def __init__(
        self, reports: Iterable[bytes], *, loop: bool = False, clock: object = None, period_s: float = 0.001
    ):
        self._reports = list(reports)
        self._loop = loop
        self._it: Iterator[bytes] = iter(self._reports)
        self._clock = clock if isinstance(clock, FakeClock) else None
        self.period_s = period_s

    def emitted(self, now: float | None, keep: int) -> tuple[list[InReport], int]:
        try:
            data = next(self._it)
        except StopIteration:
            if not (self._loop and self._reports):
                return [], 0
            self._it = iter(self._reports)
            data = next(self._it)
        if self._clock is not None:
            self._clock.advance(self.period_s)
        return [InReport(data)], 0

    def wait_s(self, now: float | None) -> float | None:
        return None  # whatever is left is served at once; after the end nothing more comes


class FakeHidDevice:
    """One simulated DK2 (and the hidapi handle to it; ``FakeHidModule.device()`` makes handles).

    ``reports`` (with ``loop``, ``report_period_s``) builds a ``CaptureReports`` source; pass ``source``
    for another. ``panel`` with ``device_clock``: the panel the firmware's latency tester reads (live
    sources only). ``clock``: the host clock the device is read on (None: reads are not timed).
    """

    QUEUE = HIDRAW_QUEUE

    def __init__(
        self,
        reports: Iterable[bytes] = (),
        features: dict[int, bytes] | None = None,
        *,
        source: ReportSource | None = None,
        panel: SimPanel | None = None,
        device_clock: DeviceClock | None = None,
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
        if panel is not None and device_clock is None:
            raise ValueError("a FakeHidDevice with a panel needs its device_clock (FrameTimestamp is on it)")
        self.path = path
        self.serial, self.manufacturer, self.product = serial, manufacturer, product
        self.vendor_id, self.product_id, self.interface = vendor_id, product_id, interface
        self.features = dict(codec.default_feature_reports() if features is None else features)
        self.source: ReportSource = source or CaptureReports(
            reports, loop=loop, clock=clock, period_s=report_period_s
        )
        self.panel = panel
        self.device_clock = device_clock
        self.clock = clock
        self.enforce_keepalive = enforce_keepalive
        self.plugged = True
        self.permission_denied = False
        self.fail_set_ids: set[int] = set()  # SETs of these report ids stall (hidapi returns -1)
        self.failed_sets = 0
        self.opened = False
        self.nonblocking = False
        self.writes: list[tuple[float | None, bytes]] = []  # (clock time, SET data), in order
        self.gets: list[int] = []
        self.reads = 0  # reports served
        self.open_count = 0
        self.dropped = 0  # reports hidraw dropped for a reader that fell behind
        self.delivered_frames = 0
        #: frames told (``delivered``) after the host had already read reports from past their scan-out:
        #: those reports went out without the frame's ID, as they would have on a late present
        self.late_deliveries = 0
        self._queue: collections.deque[InReport] = collections.deque()
        self._last_read_t: float | None = None  # panel-clock time of the newest live report read
        self._reading = False
        self._display_seen: tuple[bytes, bool] | None = None
        self._last_set: float | None = None
        self._last_set = self._now()  # power-on: the keep-alive timer runs from here (FW main.c)
        self._stream_id = 11

    # -- factories ------------------------------------------------------------------------------
    @classmethod
    def from_capture(
        cls, path: str | os.PathLike[str], *, clock: Callable[[], float] | None = None, loop: bool = False
    ) -> FakeHidDevice:
        """Serve a capture's IN reports and answer its feature GETs (defaults for the rest)."""
        from riftd.drivers.usbmon import read_capture

        cap = read_capture(path)
        feats = codec.default_feature_reports() | cap.feature_reports()
        return cls(cap.in_payloads(), feats, clock=clock, loop=loop)

    @classmethod
    def from_synth(
        cls,
        motion: str = "still",
        seconds: float = 1.0,
        seed: int = 0,
        *,
        clock: Callable[[], float] | None = None,
        loop: bool = False,
    ) -> FakeHidDevice:
        """Serve ``riftd.sim.dk2_capture.synth_capture``'s reports of ``motion`` and its feature answers."""
        from riftd.sim.dk2_capture import synth_capture

        res = synth_capture(None, motion, seconds, seed=seed)
        if res.report_bytes is None:
            raise ValueError(f"the synthesiser made no reports for {motion!r} over {seconds:g} s")
        return cls([r.tobytes() for r in res.report_bytes], res.features, clock=clock, loop=loop)

    # -- simulation controls --------------------------------------------------------------------
    def unplug(self) -> None:
        self.plugged = False
        self.opened = False

    def replug(self) -> None:
        self.plugged = True
        self._last_set = self._now()  # power-on: the firmware's keep-alive timer starts afresh
        self._stream_id = 11  # and it streams the DK2 format (FW main.c init)

    def _now(self) -> float | None:
        return self.clock() if self.clock is not None else None

    def _alive(self, error: str = "read error") -> None:
        if not self.opened and self.plugged:
            raise ValueError("not open")  # hid.pyx: _c_hid is NULL
        if not self.plugged:
            raise OSError(error)  # hid.pyx raises IOError(...) when hidapi returns -1 (ENODEV)

    def enumerate_entry(self) -> dict[str, object]:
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

    # -- the presentation path's side: frames reaching the panel ---------------------------------------
    def delivered(self, green: int, t_present_host: float) -> None:
        """A frame whose top-left green is ``green`` was presented at host time ``t_present_host``; the
        panel schedules its scan-out (green is read back from the framebuffer, so the loop checks the
        pixel that really went out, not riftd's own counter)."""
        panel, dclock = self._panel()
        t = dclock.device(t_present_host) if panel.clock == "device" else t_present_host
        t_vsync = panel.present_id(int(green), t)
        if self._last_read_t is not None and t_vsync < self._last_read_t:
            self.late_deliveries += 1
        self.delivered_frames += 1

    def _panel(self) -> tuple[SimPanel, DeviceClock]:
        if self.panel is None or self.device_clock is None:
            raise RuntimeError("this fake DK2 has no panel: build it with panel= and device_clock=")
        return self.panel, self.device_clock

    @property
    def read_pixel(self) -> bool:
        """ReadPixel in the Display report (13): the firmware echoes FrameIDs only while it is on."""
        display = self.features.get(13)
        if display is None:
            return False
        if self._display_seen is None or self._display_seen[0] != display:  # decoded once per SET
            self._display_seen = (display, bool(codec.decode_as(codec.Display, display).read_pixel))
        return self._display_seen[1]

    @property
    def queued(self) -> int:
        """Reports waiting in the hidraw queue."""
        return len(self._queue)

    # -- hid.device methods -----------------------------------------------------------------------
    def open_path(self, path: bytes) -> None:
        """hid.pyx ``open_path``: hid_open_path returns NULL for a missing node and for EACCES alike, and
        hid.pyx raises IOError("open failed") without the errno. Opening does not restart the stream."""
        if not self.plugged or path != self.path or self.permission_denied:
            raise OSError("open failed")
        self.opened = True
        self.open_count += 1

    def open(self, vendor_id: int = 0, product_id: int = 0, serial_number: str | None = None) -> None:
        self.open_path(self.path)

    def set_nonblocking(self, v: int | bool) -> int:
        """hid_set_nonblocking on Linux only stores the flag: 0."""
        self._alive()
        self.nonblocking = bool(v)
        return 0

    def read(self, max_length: int = 64, timeout_ms: int = 0) -> list[int]:
        """hid.pyx ``read``: the oldest queued report (truncated to ``max_length``, as hidraw's read
        copies at most the buffer); with ``timeout_ms`` > 0 it waits up to that long for one (poll()),
        else it returns only what is already queued. Nothing: [] (hid_read returns 0, not an error)."""
        self._alive()
        if self.enforce_keepalive and self._expired():
            return self._timed_out(timeout_ms)  # FW withholds IN reports after the keep-alive expired
        start = self._now()
        while True:
            self._take_emitted()
            if self._queue:
                break
            now = self._now()
            wait = self.source.wait_s(now)
            if wait is None or timeout_ms <= 0 or now is None or start is None:
                return self._timed_out(timeout_ms)
            left = start + timeout_ms / 1000 - now
            if left <= 0:
                return []
            self._sleep(min(max(wait, 1e-5), left))
        self.reads += 1
        self._reading = True
        return list(self._firmware(self._queue.popleft())[:max_length])

    def _take_emitted(self) -> None:
        items, skipped = self.source.emitted(self._now(), self.QUEUE)
        self._queue.extend(items)
        over = max(0, len(self._queue) - self.QUEUE)
        for _ in range(over):  # hidraw keeps the newest: the oldest go
            self._queue.popleft()
        if self._reading:  # before the first read nobody was reading: nothing was lost
            self.dropped += skipped + over

    def _firmware(self, item: InReport) -> bytes:
        """What the firmware puts in the report as it leaves: the panel's latest vsync (live reports),
        the DK1 layout after report 8."""
        data = item.data
        if self.panel is not None and item.t_host is not None and item.t_device is not None:
            panel, dclock = self._panel()
            t = item.t_device if panel.clock == "device" else item.t_host
            count, t_vsync, frame_id = panel.state_at(t)
            t_vsync_dev = t_vsync if panel.clock == "device" or count == 0 else dclock.device(t_vsync)
            fid = frame_id if self.read_pixel else 0
            data = stamp_frame(data, count, round(t_vsync_dev * 1e6), fid)
            self._last_read_t = t
        if self._stream_id == 1:  # switched to DK1 format by report 8 (FW feature_report.c, in_report.c)
            data = dk1_format(data)
        return data

    def _sleep(self, dt: float) -> None:
        if isinstance(self.clock, FakeClock):
            self.clock.sleep(dt)
        else:
            time.sleep(dt)

    def _timed_out(self, timeout_ms: int) -> list[int]:
        """Nothing to read: a blocking read waits its timeout (on a FakeClock, instantly)."""
        if timeout_ms > 0 and isinstance(self.clock, FakeClock):
            self.clock.advance(timeout_ms / 1000)
        return []

    def _expired(self) -> bool:
        now = self._now()
        if now is None or self._last_set is None:
            return False
        ka = codec.decode_as(
            codec.KeepAliveMux, self.features.get(17, codec.encode_report(codec.KeepAliveMux()))
        )
        return bool(now - self._last_set > ka.interval_ms / 1000)

    def get_feature_report(self, report_id: int, max_length: int) -> list[int]:
        """hid.pyx ``get_feature_report``: the report from its id byte on (HIDIOCGFEATURE counts that
        byte), at most ``max_length`` bytes; IOError("read error") when hidapi returns -1 (the device
        stalls an unknown report: EPIPE; unplugged: ENODEV)."""
        self._alive()
        self.gets.append(report_id)
        data = self.features.get(report_id)
        if data is None:
            raise OSError("read error")
        return list(data[:max_length])

    def send_feature_report(self, data: bytes | list[int]) -> int:
        """hid.pyx ``send_feature_report``: returns hid_send_feature_report's count, the bytes sent with
        the id byte (HIDIOCSFEATURE), or -1 on a stall (an unknown report, ``fail_set_ids``) or an
        unplug; it raises only ValueError on a closed handle."""
        if not self.plugged:
            return -1
        self._alive()
        b = bytes(data)
        if not b or b[0] not in codec.FEATURE_SIZES or b[0] in self.fail_set_ids:
            self.failed_sets += 1
            return -1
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
        """hid.pyx: IOError("get manufacturer string error") when hidapi returns -1."""
        self._alive("get manufacturer string error")
        return self.manufacturer

    def get_product_string(self) -> str:
        self._alive("get product string error")
        return self.product

    def get_serial_number_string(self) -> str:
        self._alive("get serial number string error")
        return self.serial

    def write(self, data: bytes | list[int]) -> int:
        raise OSError("the DK2 has no OUT endpoint: use feature reports")

    def error(self) -> str:
        return "" if self.plugged else "device disconnected"

    def close(self) -> None:
        """hid.pyx ``close``: idempotent."""
        self.opened = False

    @property
    def sets(self) -> list[bytes]:
        return [b for _, b in self.writes]


class FakeHidHandle:
    """What ``FakeHidModule.device()`` returns: unbound until ``open_path`` finds a fake device."""

    def __init__(self, module: FakeHidModule):
        self._module = module
        self._dev: FakeHidDevice | None = None
        self._error = "Success"  # hidapi's global error string (hid_error(NULL)) until one is opened

    def open_path(self, path: bytes) -> None:
        if self._dev is not None:
            raise RuntimeError("already open")  # hid.pyx open_path on an open handle
        dev = self._module.devices.get(path)
        try:
            if dev is None:
                raise OSError("open failed")
            dev.open_path(path)
        except OSError:  # linux/hid.c hid_open_path: the global error names the path and errno
            why = (
                "Permission denied"
                if dev is not None and dev.permission_denied
                else "No such file or directory"
            )
            self._error = f"Failed to open a device with path '{path.decode(errors='replace')}': {why}"
            raise
        self._dev = dev

    def open(self, vendor_id: int = 0, product_id: int = 0, serial_number: str | None = None) -> None:
        for dev in self._module.devices.values():
            if dev.plugged and (dev.vendor_id, dev.product_id) == (vendor_id, product_id):
                return self.open_path(dev.path)
        raise OSError("open failed")

    def _open_dev(self) -> FakeHidDevice:
        if self._dev is None:
            raise ValueError("not open")  # cython-hidapi's check_open on an unopened device
        return self._dev

    def set_nonblocking(self, v: int) -> int:
        return self._open_dev().set_nonblocking(v)

    def get_manufacturer_string(self) -> str:
        return self._open_dev().get_manufacturer_string()

    def get_product_string(self) -> str:
        return self._open_dev().get_product_string()

    def get_serial_number_string(self) -> str:
        return self._open_dev().get_serial_number_string()

    def read(self, max_length: int, timeout_ms: int = 0) -> list[int]:
        return self._open_dev().read(max_length, timeout_ms)

    def get_feature_report(self, report_id: int, max_length: int) -> list[int]:
        return self._open_dev().get_feature_report(report_id, max_length)

    def send_feature_report(self, data: bytes) -> int:
        return self._open_dev().send_feature_report(data)

    def write(self, data: bytes) -> int:
        return self._open_dev().write(data)

    def error(self) -> str:
        """hid.pyx 0.15+ ``error``: the device's last error, or hidapi's global one (the reason the last
        open failed, "Success" before any) on an unopened or closed handle; never raises."""
        return self._error if self._dev is None else self._dev.error()

    def close(self) -> None:
        """hid.pyx ``close``: the handle is NULL afterwards, every call raises ValueError("not open")."""
        if self._dev is not None:
            self._dev.close()
            self._dev = None


class FakeHidModule:
    """Stands in for the ``hid`` module: ``enumerate(vid, pid)`` lists plugged fake devices."""

    def __init__(self, *devices: FakeHidDevice):
        self.devices = {d.path: d for d in devices}

    def enumerate(self, vendor_id: int = 0, product_id: int = 0) -> list[dict[str, object]]:
        return [
            d.enumerate_entry()
            for d in self.devices.values()
            if d.plugged and vendor_id in (0, d.vendor_id) and product_id in (0, d.product_id)
        ]

    def device(self) -> FakeHidHandle:
        return FakeHidHandle(self)
