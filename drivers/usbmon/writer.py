"""Write usbmon captures that Wireshark/tshark open: pcapng (native) or classic pcap (for tests).

The native format is pcapng, one interface with link type 220 (64-byte usbmon header) and
``if_tsresol`` = 9 (nanosecond timestamps), as dumpcap writes on Linux. Each DK2 exchange is stored
the way usbmon reports it, so a riftd recording and a dumpcap recording read the same way:

* interrupt IN report: one completion URB ('C', ep 0x81) carrying the 64 data bytes;
* feature GET: submit with the setup packet (GET_REPORT, wValue 0x03<id>), then completion with data;
* feature SET: submit with the setup packet and the data, then a completion without data.
"""

from __future__ import annotations

import errno
import gzip
import logging
import os
import queue
import struct
import threading
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import BinaryIO

from riftd.drivers.usbmon import header as h

from riftd.core.sensor import SensorError

log = logging.getLogger("riftd.drivers.usbmon")

PCAPNG_SHB = 0x0A0D0D0A
PCAPNG_IDB = 0x00000001
PCAPNG_EPB = 0x00000006
PCAPNG_BOM = 0x1A2B3C4D
PCAP_MAGIC_US = 0xA1B2C3D4
PCAP_MAGIC_NS = 0xA1B23C4D

DK2_VID, DK2_PID = 0x2833, 0x0021
IN_ENDPOINT = 0x81


class CaptureWriteError(SensorError):
    """The capture file could not be written (unwritable path, full disk): the message names the file."""


def _option(code: int, value: bytes, e: str) -> bytes:
    pad = (-len(value)) % 4
    return struct.pack(e + "HH", code, len(value)) + value + b"\0" * pad


def _block(btype: int, body: bytes, e: str) -> bytes:
    body += b"\0" * ((-len(body)) % 4)
    total = len(body) + 12
    return struct.pack(e + "II", btype, total) + body + struct.pack(e + "I", total)


def _riftd_version() -> str:
    try:
        return metadata.version("riftd")
    except metadata.PackageNotFoundError:  # running from a bare source tree
        return "dev"


def device_descriptor(vid: int = DK2_VID, pid: int = DK2_PID, bcd_device: int = 0x0212) -> bytes:
    """An 18-byte USB device descriptor as the DK2 returns it (FW usb_desc.c values)."""
    return struct.pack("<BBHBBBBHHHBBBB", 18, 1, 0x0200, 0, 0, 0, 64, vid, pid, bcd_device, 1, 2, 3, 1)


def configuration_descriptor() -> bytes:
    """The DK2's configuration: one HID interface (number 0) with interrupt IN endpoint 0x81, 64 bytes,
    bInterval 1 (docs/dk2-protocol.md section 1.2). Wireshark learns from it that ep 0x81 carries HID reports."""
    interface = struct.pack("<BBBBBBBBB", 9, 4, 0, 0, 1, 3, 0, 0, 0)
    hid = struct.pack("<BBHBBBH", 9, 0x21, 0x0111, 0, 1, 0x22, 771)
    endpoint = struct.pack("<BBBBHB", 7, 5, IN_ENDPOINT, 3, 64, 1)
    body = interface + hid + endpoint
    return struct.pack("<BBHBBBBB", 9, 2, 9 + len(body), 1, 1, 0, 0xA0, 50) + body


class CaptureWriter:
    """Appends usbmon URBs to a capture file; ``counts`` says how many of each exchange were written.

    ``t`` arguments are host seconds (float) or, with ``t_ns``, exact integer nanoseconds.
    ``clock_offset_s`` is added to every float time (a live link passes monotonic time plus the
    offset to wall time, so Wireshark shows real dates). A path ending in ``.gz`` is gzip-compressed.
    ``container="pcap"``, ``byteorder``, ``ts_resolution`` and ``linktype`` exist so tests can make
    every variant the reader must accept.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        bus: int = 1,
        devnum: int = 2,
        clock_offset_s: float = 0.0,
        comment: str | None = None,
        descriptor: bool = True,
        container: str = "pcapng",
        byteorder: str = "<",
        ts_resolution: str = "ns",
        linktype: int = h.LINKTYPE_USB_LINUX_MMAPPED,
    ):
        if container not in ("pcapng", "pcap") or byteorder not in "<>" or ts_resolution not in ("ns", "us"):
            raise ValueError("container must be pcapng|pcap, byteorder < or >, ts_resolution ns|us")
        if linktype not in h.HEADER_LEN:
            raise ValueError(f"unsupported link type {linktype}")
        self.path = Path(path)
        self.bus, self.devnum = bus, devnum
        self.clock_offset_s = clock_offset_s
        self.container, self.e, self.linktype = container, byteorder, linktype
        self.ts_div = 1 if ts_resolution == "ns" else 1000
        self.counts = {"in": 0, "get": 0, "set": 0, "urbs": 0}
        self._urb_id = 0xFFFF8880_12340000
        self._closed = False
        try:
            # Unbuffered when uncompressed: each packet reaches the file or fails in its own write, so
            # ``counts`` never include packets still sitting in a buffer when the disk fills.
            gz = self.path.suffix == ".gz"
            raw: BinaryIO = open(self.path, "wb") if gz else open(self.path, "wb", buffering=0)
            self._fh: BinaryIO | gzip.GzipFile = gzip.GzipFile(fileobj=raw, mode="wb", mtime=0) if gz else raw
            self._raw = raw
            self._head = bytearray()  # the file header goes out with the first packet (or at close)
            self._write_file_header(comment)
        except OSError as exc:
            raise CaptureWriteError(f"cannot write capture {self.path}: {exc.strerror or exc}") from exc
        self._descriptor_pending = descriptor

    # -- file structure -------------------------------------------------------------------------
    def _write_file_header(self, comment: str | None) -> None:
        e = self.e
        if self.container == "pcap":
            magic = PCAP_MAGIC_NS if self.ts_div == 1 else PCAP_MAGIC_US
            self._head.extend(struct.pack(e + "IHHiIII", magic, 2, 4, 0, 0, 262144, self.linktype))
            return
        opts = _option(4, f"riftd {_riftd_version()}".encode(), e)  # shb_userappl
        if comment:
            opts += _option(1, comment.encode(), e)  # opt_comment
        opts += _option(0, b"", e)
        shb = struct.pack(e + "IHHq", PCAPNG_BOM, 1, 0, -1) + opts
        self._head.extend(_block(PCAPNG_SHB, shb, e))
        idb_opts = _option(2, f"usbmon{self.bus}".encode(), e)  # if_name
        idb_opts += _option(9, bytes([9 if self.ts_div == 1 else 6]), e)  # if_tsresol: 10^-9 or 10^-6
        idb_opts += _option(0, b"", e)
        idb = struct.pack(e + "HHI", self.linktype, 0, 262144) + idb_opts
        self._head.extend(_block(PCAPNG_IDB, idb, e))

    def _write_packet(self, t_ns: int, packet: bytes) -> None:
        e = self.e
        ts = int(t_ns) // self.ts_div
        try:
            if self.container == "pcap":
                sec, frac = divmod(ts, 1_000_000_000 // self.ts_div)
                self._put(struct.pack(e + "IIII", sec, frac, len(packet), len(packet)) + packet)
            else:
                body = (
                    struct.pack(e + "IIIII", 0, ts >> 32, ts & 0xFFFFFFFF, len(packet), len(packet)) + packet
                )
                self._put(_block(PCAPNG_EPB, body, e))
        except OSError as exc:
            raise CaptureWriteError(f"writing capture {self.path} failed: {exc.strerror or exc}") from exc
        self.counts["urbs"] += 1

    def _put(self, data: bytes) -> None:
        """Write all of ``data`` (an unbuffered write may be short: the rest is retried, and a full
        disk then raises OSError)."""
        if self._head:
            data, self._head = bytes(self._head) + data, bytearray()
        view = memoryview(data)
        while view:
            n = self._fh.write(view)
            if not n:
                raise OSError(errno.ENOSPC, "no space left on device")
            view = view[n:]

    def _ns(self, t: float | None, t_ns: int | None) -> int:
        if t_ns is not None:
            return int(t_ns)
        if t is None:
            raise ValueError("give t (seconds) or t_ns")
        return round((t + self.clock_offset_s) * 1e9)

    # -- URBs -------------------------------------------------------------------------------------
    def write_urb(
        self,
        t_ns: int,
        *,
        urb_type: int,
        xfer: int,
        ep: int,
        data: bytes = b"",
        setup: bytes | None = None,
        length: int | None = None,
        status: int = 0,
        flag_data: int | None = None,
        urb_id: int | None = None,
        bus: int | None = None,
        devnum: int | None = None,
        interval: int = 0,
    ) -> int:
        """One raw usbmon event; returns its URB id (submit and completion share one)."""
        if urb_id is None:
            self._urb_id += 0x40
            urb_id = self._urb_id
        if flag_data is None:
            flag_data = (
                h.DATA_PRESENT
                if data
                else (h.DATA_IN_PENDING if (ep & 0x80 and urb_type == h.URB_SUBMIT) else h.DATA_OUT_DONE)
            )
        hdr = h.pack_header(
            urb_id=urb_id,
            urb_type=urb_type,
            xfer=xfer,
            ep=ep,
            dev=self.devnum if devnum is None else devnum,
            bus=self.bus if bus is None else bus,
            t_ns=t_ns,
            status=status,
            length=len(data) if length is None else length,
            len_cap=len(data),
            setup=setup,
            flag_data=flag_data,
            interval=interval,
            linktype=self.linktype,
            byteorder=self.e,
        )
        self._write_packet(t_ns, hdr + bytes(data))
        return urb_id

    def _maybe_descriptor(self, t_ns: int) -> None:
        """Once, before the first exchange: GET_DESCRIPTOR device (2833:0021) and configuration, as at
        enumeration, so readers can tell which device is the DK2 and Wireshark dissects HID."""
        if not self._descriptor_pending:
            return
        self._descriptor_pending = False
        t0 = max(0, t_ns - 4000)
        for kind, desc in ((h.DESCRIPTOR_DEVICE, device_descriptor()), (2, configuration_descriptor())):
            setup = h.setup_packet(h.REQTYPE_STD_DEVICE_IN, h.GET_DESCRIPTOR, kind << 8, 0, len(desc))
            uid = self.write_urb(
                t0, urb_type=h.URB_SUBMIT, xfer=h.XFER_CONTROL, ep=0x80, setup=setup, length=len(desc)
            )
            self.write_urb(
                t0 + 1000, urb_type=h.URB_COMPLETE, xfer=h.XFER_CONTROL, ep=0x80, data=desc, urb_id=uid
            )
            t0 += 2000

    def write_in(self, t: float | None = None, data: bytes = b"", *, t_ns: int | None = None) -> None:
        """An interrupt IN report (the completion URB on ep 0x81 with its data)."""
        ns = self._ns(t, t_ns)
        self._maybe_descriptor(ns)
        self.write_urb(
            ns, urb_type=h.URB_COMPLETE, xfer=h.XFER_INTERRUPT, ep=IN_ENDPOINT, data=data, interval=1
        )
        self.counts["in"] += 1

    def write_in_error(self, t: float | None = None, status: int = -19, *, t_ns: int | None = None) -> None:
        """A failed interrupt IN completion (no data), as usbmon logs an unplug: -19 ENODEV, -71 EPROTO,
        -108 ESHUTDOWN. Readers count these (``CaptureCounts.in_errors``); they mark where the link broke."""
        ns = self._ns(t, t_ns)
        self.write_urb(
            ns, urb_type=h.URB_COMPLETE, xfer=h.XFER_INTERRUPT, ep=IN_ENDPOINT, status=status, interval=1
        )
        self.counts["in_errors"] = self.counts.get("in_errors", 0) + 1

    def write_get(
        self,
        t: float | None = None,
        report_id: int = 0,
        data: bytes = b"",
        *,
        t_ns: int | None = None,
        status: int = 0,
    ) -> None:
        """A feature GET: submit (setup) and completion (data) 100 us apart, completion at ``t``."""
        ns = self._ns(t, t_ns)
        self._maybe_descriptor(ns - 100_000)
        setup = h.setup_packet(
            h.REQTYPE_CLASS_IFACE_IN,
            h.HID_GET_REPORT,
            (h.REPORT_TYPE_FEATURE << 8) | report_id,
            0,
            max(len(data), 1),
        )
        uid = self.write_urb(
            ns - 100_000,
            urb_type=h.URB_SUBMIT,
            xfer=h.XFER_CONTROL,
            ep=0x80,
            setup=setup,
            length=max(len(data), 1),
        )
        self.write_urb(
            ns, urb_type=h.URB_COMPLETE, xfer=h.XFER_CONTROL, ep=0x80, data=data, urb_id=uid, status=status
        )
        self.counts["get"] += 1

    def write_set(
        self, t: float | None = None, data: bytes = b"", *, t_ns: int | None = None, status: int = 0
    ) -> None:
        """A feature SET: submit with setup + data at ``t``, completion (no data) 100 us later."""
        if not data:
            raise ValueError("a SET needs data (data[0] is the report id)")
        ns = self._ns(t, t_ns)
        self._maybe_descriptor(ns)
        setup = h.setup_packet(
            h.REQTYPE_CLASS_IFACE_OUT, h.HID_SET_REPORT, (h.REPORT_TYPE_FEATURE << 8) | data[0], 0, len(data)
        )
        uid = self.write_urb(ns, urb_type=h.URB_SUBMIT, xfer=h.XFER_CONTROL, ep=0x00, setup=setup, data=data)
        self.write_urb(
            ns + 100_000,
            urb_type=h.URB_COMPLETE,
            xfer=h.XFER_CONTROL,
            ep=0x00,
            length=len(data),
            urb_id=uid,
            status=status,
        )
        self.counts["set"] += 1

    def flush(self) -> None:
        try:
            self._fh.flush()
        except OSError as exc:
            raise CaptureWriteError(f"writing capture {self.path} failed: {exc.strerror or exc}") from exc

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if self._head:
                self._put(b"")
            self._fh.close()
            if self._raw is not self._fh:
                self._raw.close()
        except OSError as exc:
            raise CaptureWriteError(f"writing capture {self.path} failed: {exc.strerror or exc}") from exc

    def __enter__(self) -> CaptureWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class BackgroundCaptureWriter:
    """A CaptureWriter on its own thread behind a bounded queue, for recording a live link.

    The sensor path must never wait on the disk: each ``write_*`` only queues (O(1), never blocks).
    If the queue is full (the disk stalls) the exchange is dropped and counted in ``dropped``. On a
    write error (a full disk) recording stops: ``error`` says why, one line is logged, later
    exchanges are counted in ``dropped``, and nothing raises into the caller. ``counts`` are those of
    the file: what was really written. ``close`` drains what it can within a deadline and never raises.
    """

    def __init__(self, writer: CaptureWriter, max_queued: int = 1 << 16):
        self.writer = writer
        self.path = writer.path
        self.error: str | None = None
        self.dropped = 0
        self._q: queue.Queue[Callable[[CaptureWriter], None] | None] = queue.Queue(max_queued)
        self._thread = threading.Thread(target=self._drain, name="riftd-recorder", daemon=True)
        self._thread.start()

    @property
    def counts(self) -> dict[str, int]:
        return self.writer.counts

    def _put(self, op: Callable[[CaptureWriter], None]) -> None:
        if self.error is not None:
            self.dropped += 1
            return
        try:
            self._q.put_nowait(op)
        except queue.Full:
            self.dropped += 1

    # The CaptureWriter's own signatures, queued as calls on it.
    def write_in(self, t: float | None = None, data: bytes = b"", *, t_ns: int | None = None) -> None:
        self._put(lambda w: w.write_in(t, data, t_ns=t_ns))

    def write_in_error(self, t: float | None = None, status: int = -19, *, t_ns: int | None = None) -> None:
        self._put(lambda w: w.write_in_error(t, status, t_ns=t_ns))

    def write_get(
        self,
        t: float | None = None,
        report_id: int = 0,
        data: bytes = b"",
        *,
        t_ns: int | None = None,
        status: int = 0,
    ) -> None:
        self._put(lambda w: w.write_get(t, report_id, data, t_ns=t_ns, status=status))

    def write_set(
        self, t: float | None = None, data: bytes = b"", *, t_ns: int | None = None, status: int = 0
    ) -> None:
        self._put(lambda w: w.write_set(t, data, t_ns=t_ns, status=status))

    def flush(self) -> None:
        self._put(lambda w: w.flush())

    def _drain(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            if self.error is not None:
                self.dropped += 1
                continue
            try:
                item(self.writer)
            except (CaptureWriteError, OSError) as exc:
                self.error = str(exc)
                log.error("recording stopped: %s (tracking goes on)", exc)

    def status(self) -> dict[str, object]:
        """For the socket API's ``status.recording``."""
        return {
            "path": str(self.path),
            "error": self.error,
            "written": dict(self.writer.counts),
            "dropped": self.dropped,
            "queued": self._q.qsize(),
        }

    def close(self, deadline_s: float = 10.0) -> str | None:
        """Write what is queued (within ``deadline_s``), close the file; returns the error, if any."""
        try:
            self._q.put(None, timeout=deadline_s)
        except queue.Full:
            pass
        self._thread.join(deadline_s)
        if self._thread.is_alive() and self.error is None:
            self.error = f"writing capture {self.path} did not finish within {deadline_s:g} s"
        if not self._thread.is_alive():
            try:
                self.writer.close()
            except CaptureWriteError as exc:
                if self.error is None:
                    self.error = str(exc)
        return self.error
