"""Read a usbmon capture and pick out one DK2's traffic: IN reports and feature GET/SET transfers.

Works on riftd's recordings and on any Linux Wireshark/dumpcap capture (link type 220 or 189, pcap or
pcapng, gzip or not). Other devices on the bus, submit-only URBs and unrelated control requests are
counted and skipped. A truncated or corrupt file gives everything before the damage plus an error
that names the byte offset (``Capture.errors``); it never raises for the readable part.
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import NDArray
from riftd.drivers.usbmon import header as h
from riftd.drivers.usbmon.container import WINDOW_BYTES, CaptureStream, RawPackets, gather_rows

from riftd.core.sensor import SensorError

DK2_VID, DK2_PID = 0x2833, 0x0021
IN_ENDPOINT = 0x81
DK2_IN_ID, DK2_IN_LEN = 11, 64


#: Named columns of per-packet values, each (N,) (header fields, offsets, flags).
Columns = dict[str, NDArray[Any]]  # integer columns of several widths


class CaptureError(SensorError):
    """The capture can't be used (not a capture, no DK2 traffic); the message says why and where."""


@dataclass(slots=True)
class UsbPacket:
    """One DK2 exchange. ``kind``: "in" (interrupt IN report), "get" / "set" (feature transfers)."""

    t_host_s: float
    kind: str
    data: bytes
    report_id: int | None
    bus: int
    devnum: int
    endpoint: int
    status: int = 0  # URB status (0 ok, -32 stall ...); a SET's comes from its completion
    offset: int = 0  # byte offset of the packet's block in the (decompressed) file
    setup: bytes | None = None
    t_ns: int = 0


@dataclass
class CaptureCounts:
    """What the reader saw and skipped; nothing is dropped without a count."""

    urbs: int = 0
    foreign_urbs: int = 0  # other devices on the bus
    submit_only: int = 0  # interrupt submits (no data yet: usbmon logs each poll twice)
    in_errors: int = 0  # interrupt IN completions with a non-zero status
    other_control: int = 0  # descriptor requests, SET_IDLE, ...
    unmatched_completions: int = 0
    short_urbs: int = 0  # packets shorter than the usbmon header
    other_linktype: int = 0

    def as_dict(self) -> dict[str, int]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class Capture:
    """One DK2's traffic from a capture file.

    IN reports are kept in columns (``in_t_ns``, ``in_offset``, ``in_len``; ``in_block`` is the byte
    offset of each one's block in the decompressed file) over one compact buffer of their payloads
    (``in_offset`` indexes it; it holds no other traffic), so replay and benchmarks decode them in
    bulk (``in_data``); ``packets`` is the object view.
    """

    path: str
    container: str
    compressed: bool
    linktypes: list[int]
    device_address: tuple[int, int] | None
    devices: dict[tuple[int, int], int]
    in_t_ns: NDArray[np.int64]  # (N,) host time of each IN report, ns since the epoch
    in_offset: NDArray[np.int64]  # (N,) where each report's payload starts in the compact buffer
    in_len: NDArray[np.int64]  # (N,)
    in_block: NDArray[np.int64]  # (N,) byte offset of each report's block in the decompressed file
    features: list[UsbPacket]
    counts: CaptureCounts
    errors: list[str] = field(default_factory=list)
    error_offsets: list[int] = field(default_factory=list)
    device_addresses: list[tuple[int, int]] = field(default_factory=list)  # several if it re-enumerated
    notes: list[str] = field(default_factory=list)  # device choices worth telling the user
    in_bus: NDArray[np.int64] | None = None
    in_dev: NDArray[np.int64] | None = None
    comments: list[str] = field(default_factory=list)
    _buf: bytes = b""

    @property
    def error(self) -> str | None:
        return self.errors[0] if self.errors else None

    @property
    def in_t_host_s(self) -> NDArray[np.float64]:
        return self.in_t_ns.astype(np.float64) * 1e-9

    @property
    def n_in(self) -> int:
        return len(self.in_offset)

    @property
    def all_in_are_64(self) -> bool:
        return bool(np.all(self.in_len == DK2_IN_LEN))

    def in_data(self, start: int = 0, stop: int | None = None, width: int = DK2_IN_LEN) -> NDArray[np.uint8]:
        """IN reports [start:stop] as uint8 [N, width] (shorter reports zero-padded; see ``in_len``)."""
        lens, offsets = self.in_len[start:stop], self.in_offset[start:stop]
        o0 = int(offsets[0]) if len(offsets) else 0
        if (
            len(offsets)
            and np.all(lens == width)
            and o0 + len(offsets) * width <= len(self._buf)
            and np.all(np.diff(offsets) == width)
        ):  # the usual case: the reports lie back to back in the compact buffer
            return np.frombuffer(self._buf, np.uint8, len(offsets) * width, o0).reshape(-1, width).copy()
        rows = gather_rows(self._buf, offsets, width)
        short = np.flatnonzero(lens < width)
        if len(short):  # don't show the bytes of the next block as report data
            rows[short] = np.where(np.arange(width)[None, :] < lens[short, None], rows[short], 0)
        return rows

    def in_payload(self, i: int) -> bytes:
        o = int(self.in_offset[i])
        return self._buf[o : o + int(self.in_len[i])]

    def in_payloads(self, start: int = 0, stop: int | None = None) -> list[bytes]:
        return [self.in_payload(i) for i in range(*slice(start, stop).indices(self.n_in))]

    @cached_property
    def packets(self) -> list[UsbPacket]:
        """Every DK2 exchange in file order (IN reports and feature transfers)."""
        bus = self.in_bus if self.in_bus is not None else np.zeros(self.n_in, np.int64)
        dev = self.in_dev if self.in_dev is not None else np.zeros(self.n_in, np.int64)
        ins = [
            UsbPacket(
                int(t) * 1e-9,
                "in",
                self.in_payload(i),
                self._buf[int(o)] if n else None,
                int(bus[i]),
                int(dev[i]),
                IN_ENDPOINT,
                0,
                int(b),
                None,
                int(t),
            )
            for i, (t, o, n, b) in enumerate(
                zip(self.in_t_ns, self.in_offset, self.in_len, self.in_block, strict=True)
            )
        ]
        merged = ins + self.features
        merged.sort(key=lambda p: p.offset)
        return merged

    def feature_reports(self) -> dict[int, bytes]:
        """The latest successful GET answer per report id (what replay serves)."""
        out: dict[int, bytes] = {}
        for p in self.features:
            if p.kind == "get" and p.status == 0 and p.data:
                out[p.data[0]] = p.data
        return out

    @property
    def duration_s(self) -> float:
        if self.n_in < 2:
            return 0.0
        return float(self.in_t_ns[-1] - self.in_t_ns[0]) * 1e-9


def _decode_headers(raw: RawPackets, counts: CaptureCounts) -> Columns:
    """usbmon headers of every packet, vectorised per interface, in native-endian columns."""
    n = len(raw.offset)
    cols: Columns = {
        "urb_id": np.zeros(n, np.uint64),
        "urb_type": np.zeros(n, np.uint8),
        "xfer": np.zeros(n, np.uint8),
        "ep": np.zeros(n, np.uint8),
        "dev": np.zeros(n, np.uint8),
        "bus": np.zeros(n, np.uint16),
        "flag_setup": np.zeros(n, np.uint8),
        "status": np.zeros(n, np.int32),
        "setup": np.zeros((n, 8), np.uint8),
        "data_off": np.zeros(n, np.int64),
        "data_len": np.zeros(n, np.int64),
        "valid": np.zeros(n, bool),
    }
    for gi, ifc in enumerate(raw.interfaces):
        sel = raw.iface == gi
        if not sel.any():
            continue
        hl = h.HEADER_LEN.get(ifc.linktype)
        if hl is None:
            counts.other_linktype += int(sel.sum())
            continue
        short = sel & (raw.caplen < hl)
        counts.short_urbs += int(short.sum())
        sel &= ~short
        idx = np.nonzero(sel)[0]
        if not len(idx):
            continue
        hdr = (
            gather_rows(raw.buf, raw.offset[idx], hl)
            .view(h.header_dtype(ifc.byteorder, ifc.linktype))
            .reshape(-1)
        )
        for name in ("urb_id", "urb_type", "xfer", "ep", "dev", "bus", "flag_setup", "status", "setup"):
            cols[name][idx] = hdr[name]
        cols["data_off"][idx] = raw.offset[idx] + hl
        cols["data_len"][idx] = raw.caplen[idx] - hl
        cols["valid"][idx] = True
    return cols


def _device_keys(bus: NDArray[np.integer], dev: NDArray[np.integer]) -> NDArray[np.int64]:
    keys: NDArray[np.int64] = bus.astype(np.int64) << 8 | dev.astype(np.int64)
    return keys


def _add_counts(into: dict[int, int], keys: NDArray[np.int64]) -> None:
    if not len(keys):
        return
    k0 = int(keys[0])
    if np.all(keys == k0):  # the usual window: one device (no sort)
        into[k0] = into.get(k0, 0) + len(keys)
        return
    uniq, n = np.unique(keys, return_counts=True)
    for k, c in zip(uniq.tolist(), n.tolist(), strict=True):
        into[k] = into.get(k, 0) + c


def _addr(key: int) -> tuple[int, int]:
    return key >> 8, key & 0xFF


@dataclass
class _DeviceControl:
    """One device's control transfers, paired as they stream by (a device's pairing never depends on
    another's, so it can be decided before the DK2 is picked)."""

    features: list[tuple[int, UsbPacket]] = field(default_factory=list)  # (stream position, packet)
    other: int = 0  # control requests that are not feature GET/SET
    unmatched: int = 0  # completions without their submit


class _Selection:
    """What ``read_capture`` keeps from each window: every successful interrupt-IN completion (its
    payload copied into one compact buffer), control transfers paired per device, GET_DESCRIPTOR
    answers naming a DK2, and per-device counters. Bulk and isochronous traffic only counts."""

    def __init__(self) -> None:
        self.urbs = self.short_urbs = self.other_linktype = 0
        self.valid: dict[int, int] = {}  # device key -> usbmon packets with a readable header
        self.in_errors: dict[int, int] = {}  # interrupt completions with a non-zero status
        self.interrupt_not_in: dict[int, int] = {}  # interrupt packets that are not IN reports
        self.control: dict[int, _DeviceControl] = {}
        self.pending: dict[tuple[int, int, int], tuple[int, UsbPacket | None, NDArray[np.uint8]]] = {}
        self.candidates: set[tuple[int, int]] = set()  # named 2833:0021 by their device descriptor
        self._in_cols: list[tuple[NDArray[Any], ...]] = []
        self._payloads: list[bytes] = []
        self._payload_bytes = 0

    def add(self, raw: RawPackets) -> None:
        counts = CaptureCounts()
        c = _decode_headers(raw, counts)
        self.urbs += len(raw.offset)
        self.short_urbs += counts.short_urbs
        self.other_linktype += counts.other_linktype
        valid = c["valid"]
        keys = _device_keys(c["bus"], c["dev"])
        _add_counts(self.valid, keys[valid])
        interrupt = valid & (c["xfer"] == h.XFER_INTERRUPT)
        # Successful interrupt IN completions, empty ones included (the stream counts those as
        # malformed); failed ones (unlinked at close, unplug) carry no report and are counted as in_errors.
        complete = c["urb_type"] == h.URB_COMPLETE
        is_in = interrupt & complete & (c["ep"] == IN_ENDPOINT) & (c["status"] == 0)
        _add_counts(self.in_errors, keys[interrupt & complete & (c["status"] != 0)])
        _add_counts(self.interrupt_not_in, keys[interrupt & ~is_in])
        self._keep_in(raw, c, np.flatnonzero(is_in), keys)
        self._pair_control(raw, c, np.flatnonzero(valid & (c["xfer"] == h.XFER_CONTROL)))

    def _keep_in(self, raw: RawPackets, c: Columns, idx: NDArray[np.intp], keys: NDArray[np.int64]) -> None:
        if not len(idx):
            return
        off, lens = c["data_off"][idx], c["data_len"][idx]
        total = int(lens.sum())
        if total and np.all(lens == lens[0]):  # the usual case: every report 64 bytes
            data = gather_rows(raw.buf, off, int(lens[0])).tobytes()
        elif total:
            starts = np.cumsum(lens) - lens
            at = np.repeat(off - starts, lens) + np.arange(total, dtype=np.int64)
            data = np.frombuffer(raw.buf, np.uint8)[at].tobytes()
        else:
            data = b""
        first = np.zeros(len(idx), np.uint8)
        has = lens > 0
        first[has] = np.frombuffer(raw.buf, np.uint8)[off[has]]
        where = self._payload_bytes + np.cumsum(lens) - lens
        self._payloads.append(data)
        self._payload_bytes += total
        self._in_cols.append(
            (
                raw.t_ns[idx],
                where,
                lens,
                raw.block_offset[idx],
                c["bus"][idx],
                c["dev"][idx],
                first,
                keys[idx],
            )
        )

    def _pair_control(self, raw: RawPackets, c: Columns, idx: NDArray[np.intp]) -> None:
        """Pair submits (setup, OUT data) with completions (status, IN data), in stream order."""
        pending = self.pending
        buf = raw.buf
        for i in idx.tolist():
            bus, dev = int(c["bus"][i]), int(c["dev"][i])
            uid = (bus, dev, int(c["urb_id"][i]))
            ctl = self.control.get(bus << 8 | dev)
            if ctl is None:
                ctl = self.control[bus << 8 | dev] = _DeviceControl()
            t_ns, at = int(raw.t_ns[i]), int(raw.block_offset[i])
            o, n = int(c["data_off"][i]), int(c["data_len"][i])
            if c["urb_type"][i] == h.URB_SUBMIT and c["flag_setup"][i] == h.SETUP_PRESENT:
                s = c["setup"][i]
                w_value = int(s[2]) | int(s[3]) << 8
                if (
                    s[1] in (h.HID_GET_REPORT, h.HID_SET_REPORT)
                    and (w_value >> 8) == h.REPORT_TYPE_FEATURE
                    and s[0] & 0x60 == 0x20
                ):
                    pkt = None
                    if s[1] == h.HID_SET_REPORT:
                        pkt = UsbPacket(
                            t_ns * 1e-9, "set", buf[o : o + n], w_value & 0xFF, bus, dev,
                            int(c["ep"][i]), 0, at, bytes(s), t_ns,
                        )  # fmt: skip
                        ctl.features.append((at, pkt))
                    pending[uid] = (w_value & 0xFF, pkt, s)
                else:
                    ctl.other += 1
                    pending[uid] = (-1, None, s)
            elif c["urb_type"][i] == h.URB_COMPLETE:
                if uid not in pending:
                    ctl.unmatched += 1
                    continue
                rid, pkt, s = pending.pop(uid)
                status = int(c["status"][i])
                if (
                    s[0] == h.REQTYPE_STD_DEVICE_IN
                    and s[1] == h.GET_DESCRIPTOR
                    and s[3] == h.DESCRIPTOR_DEVICE
                    and n >= 12
                ):
                    vid = int.from_bytes(buf[o + 8 : o + 10], "little")
                    pid = int.from_bytes(buf[o + 10 : o + 12], "little")
                    if (vid, pid) == (DK2_VID, DK2_PID):
                        self.candidates.add((bus, dev))
                if pkt is not None:  # SET completion: only its status matters
                    pkt.status = status
                elif rid >= 0:
                    get = UsbPacket(
                        t_ns * 1e-9, "get", buf[o : o + n], rid, bus, dev, int(c["ep"][i]), status, at,
                        bytes(s), t_ns,
                    )  # fmt: skip
                    ctl.features.append((at, get))

    def in_columns(self) -> Columns:
        names = ("t_ns", "offset", "len", "block", "bus", "dev", "first", "key")
        if not self._in_cols:
            dtypes = (np.int64, np.int64, np.int64, np.int64, np.uint16, np.uint8, np.uint8, np.int64)
            return {k: np.zeros(0, dt) for k, dt in zip(names, dtypes, strict=True)}
        cols = {}
        for j, k in enumerate(names):  # column by column, each window's pieces dropped once copied
            cols[k] = np.concatenate([p[j] for p in self._in_cols])
            self._in_cols = [(*p[:j], _DROPPED, *p[j + 1 :]) for p in self._in_cols]
        self._in_cols = []
        return cols

    def payload_buffer(self) -> bytes:
        buf = b"".join(self._payloads)
        self._payloads = []
        return buf


_DROPPED = np.zeros(0)


def _pick_devices(candidates: set[tuple[int, int]], ins: Columns) -> tuple[list[tuple[int, int]], str | None]:
    """The DK2's (bus, devnum) addresses and a note: devices named by a GET_DESCRIPTOR(device) answer
    with 2833:0021, else those sending 64-byte report-11 IN transfers on ep 0x81. Several that
    streamed one after the other are one headset re-enumerated; at the same time, the busiest wins."""
    dk2_in = (ins["len"] == DK2_IN_LEN) & (ins["first"] == DK2_IN_ID)
    keys, t_ns = ins["key"][dk2_in], ins["t_ns"][dk2_in]
    counted: dict[int, int] = {}
    _add_counts(counted, keys)
    score: dict[tuple[int, int], int] = {}
    spans: dict[tuple[int, int], tuple[int, int]] = {}
    for k, c in sorted(counted.items()):  # a handful of devices: one pass over the rows each
        t = t_ns if c == len(keys) else t_ns[keys == k]
        score[_addr(k)] = c
        spans[_addr(k)] = (int(t.min()), int(t.max()))
    pool = candidates or set(score)
    if not pool:
        return [], None
    spans = {k: v for k, v in spans.items() if k in pool}
    if not spans:
        return [min(pool)], None
    order_ = sorted(spans, key=lambda k: spans[k][0])
    if all(spans[a][1] < spans[b][0] for a, b in itertools.pairwise(order_)):
        # One headset that re-enumerated (unplug/replug gives it a new device number): keep all of it.
        note = f"the DK2 re-enumerated during the capture ({', '.join(f'{b}:{d}' for b, d in order_)}); all used in time order"
        return order_, note if len(order_) > 1 else None
    best = max(spans, key=lambda k: score.get(k, 0))
    others = ", ".join(f"{b}:{d}" for b, d in order_ if (b, d) != best)
    return (
        [best],
        f"several DK2s streamed at the same time; using {best[0]}:{best[1]} (also {others}; --device picks one)",
    )


def read_capture(
    path: str | os.PathLike[str],
    device: tuple[int, int] | None = None,
    max_bytes: int | None = None,
    *,
    window_bytes: int = WINDOW_BYTES,
) -> Capture:
    """Read a capture and select the DK2's traffic (or ``device=(bus, devnum)``). ``path`` ``-`` reads
    stdin; ``max_bytes`` bounds the decompressed size (container.DEFAULT_MAX_CAPTURE_BYTES). The file
    streams through in windows of ``window_bytes``: memory follows the reports kept, not the file.

    Raises CaptureError when the file is not a capture, holds no DK2 traffic or passes ``max_bytes``;
    damage after readable packets is reported in ``Capture.errors`` instead.
    """
    path = os.fspath(path)
    sel = _Selection()
    try:
        with CaptureStream(path, max_bytes, window_bytes) as stream:
            for raw in stream.windows():
                sel.add(raw)
                del raw  # the window's bytes go before the next window is read
    except ValueError as exc:
        raise CaptureError(str(exc)) from exc
    errors = [msg for _, msg in stream.errors]
    offsets = [o for o, _ in stream.errors]
    devices = {_addr(k): n for k, n in sorted(sel.valid.items())}
    ins = sel.in_columns()
    note = None
    if device is None:
        picked, note = _pick_devices(sel.candidates, ins)
        if not picked:
            seen = ", ".join(f"{b}:{d} ({k} URBs)" for (b, d), k in sorted(devices.items())) or "none"
            why = f"; the file is damaged: {errors[0]}" if errors else ""
            raise CaptureError(
                f"{path}: no DK2 (2833:0021) traffic found; devices seen: {seen}{why}. "
                "Pass the headset's address with --device BUS:DEV if it is one of them."
            )
    else:
        device = (int(device[0]), int(device[1]))
        if device not in devices:
            seen = ", ".join(f"{b}:{d}" for b, d in sorted(devices)) or "none"
            raise CaptureError(f"{path}: no traffic for device {device[0]}:{device[1]}; devices seen: {seen}")
        picked = [device]
    mine_keys = [b << 8 | d for b, d in picked]
    counts = CaptureCounts(urbs=sel.urbs, short_urbs=sel.short_urbs, other_linktype=sel.other_linktype)
    counts.foreign_urbs = sum(n for k, n in sel.valid.items() if k not in mine_keys)
    counts.in_errors = sum(sel.in_errors.get(k, 0) for k in mine_keys)
    counts.submit_only = sum(sel.interrupt_not_in.get(k, 0) for k in mine_keys) - counts.in_errors
    controls = [sel.control[k] for k in mine_keys if k in sel.control]
    counts.other_control = sum(ctl.other for ctl in controls)
    counts.unmatched_completions = sum(ctl.unmatched for ctl in controls)
    features = [p for _, p in sorted((f for ctl in controls for f in ctl.features), key=lambda f: f[0])]
    is_mine = np.isin(ins["key"], mine_keys)
    mine: slice | NDArray[np.bool_] = slice(None) if is_mine.all() else is_mine  # the usual case: no copy
    return Capture(
        path=path,
        container=stream.container,
        compressed=stream.compressed,
        linktypes=sorted({i.linktype for i in stream.interfaces}),
        device_address=picked[0],
        device_addresses=picked,
        notes=[note] if note else [],
        in_bus=ins["bus"][mine],
        in_dev=ins["dev"][mine],
        devices=devices,
        in_t_ns=ins["t_ns"][mine],
        in_offset=ins["offset"][mine],
        in_len=ins["len"][mine],
        in_block=ins["block"][mine],
        features=features,
        counts=counts,
        errors=errors,
        error_offsets=offsets,
        comments=stream.comments,
        _buf=sel.payload_buffer(),
    )
