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

import numpy as np
from riftd.drivers.base import SensorError
from riftd.drivers.usbmon import header as h
from riftd.drivers.usbmon.container import RawPackets, gather_rows, read_packets

DK2_VID, DK2_PID = 0x2833, 0x0021
IN_ENDPOINT = 0x81
DK2_IN_ID, DK2_IN_LEN = 11, 64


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

    IN reports are kept in columns (``in_t_ns``, ``in_offset``, ``in_len``) over the file bytes so
    replay and benchmarks can decode them in bulk (``in_data``); ``packets`` is the object view.
    """

    path: str
    container: str
    compressed: bool
    linktypes: list[int]
    device_address: tuple[int, int] | None
    devices: dict[tuple[int, int], int]
    in_t_ns: np.ndarray
    in_offset: np.ndarray
    in_len: np.ndarray
    in_block: np.ndarray
    features: list[UsbPacket]
    counts: CaptureCounts
    errors: list[str] = field(default_factory=list)
    error_offsets: list[int] = field(default_factory=list)
    device_addresses: list[tuple[int, int]] = field(default_factory=list)  # several if it re-enumerated
    notes: list[str] = field(default_factory=list)  # device choices worth telling the user
    in_bus: np.ndarray | None = None
    in_dev: np.ndarray | None = None
    comments: list[str] = field(default_factory=list)
    _buf: bytes = b""

    @property
    def error(self) -> str | None:
        return self.errors[0] if self.errors else None

    @property
    def in_t_host_s(self) -> np.ndarray:
        return self.in_t_ns.astype(np.float64) * 1e-9

    @property
    def n_in(self) -> int:
        return len(self.in_offset)

    @property
    def all_in_are_64(self) -> bool:
        return bool(np.all(self.in_len == DK2_IN_LEN))

    def in_data(self, start: int = 0, stop: int | None = None, width: int = DK2_IN_LEN) -> np.ndarray:
        """IN reports [start:stop] as uint8 [N, width] (shorter reports zero-padded; see ``in_len``)."""
        lens = self.in_len[start:stop]
        rows = gather_rows(self._buf, self.in_offset[start:stop], width)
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


def _decode_headers(raw: RawPackets, counts: CaptureCounts) -> dict[str, np.ndarray]:
    """usbmon headers of every packet, vectorised per interface, in native-endian columns."""
    n = len(raw.offset)
    cols: dict[str, np.ndarray] = {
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


def _count_devices(bus: np.ndarray, dev: np.ndarray) -> dict[tuple[int, int], int]:
    keys, n = np.unique(bus.astype(np.int64) << 8 | dev.astype(np.int64), return_counts=True)
    return {(int(k >> 8), int(k & 0xFF)): int(c) for k, c in zip(keys, n, strict=True)}


def _pick_devices(raw: RawPackets, c: dict[str, np.ndarray], is_in: np.ndarray, first_byte: np.ndarray):
    """The DK2's (bus, devnum) addresses and a note: devices named by a GET_DESCRIPTOR(device) answer
    with 2833:0021, else those sending 64-byte report-11 IN transfers on ep 0x81. Several that
    streamed one after the other are one headset re-enumerated; at the same time, the busiest wins."""
    candidates: set[tuple[int, int]] = set()
    ctrl = np.nonzero(c["valid"] & (c["xfer"] == h.XFER_CONTROL))[0]
    pending: dict[tuple[int, int, int], np.ndarray] = {}
    for i in ctrl:
        key = (int(c["bus"][i]), int(c["dev"][i]), int(c["urb_id"][i]))
        if c["urb_type"][i] == h.URB_SUBMIT and c["flag_setup"][i] == h.SETUP_PRESENT:
            pending[key] = c["setup"][i]
        elif c["urb_type"][i] == h.URB_COMPLETE and key in pending:
            s = pending.pop(key)
            if (
                s[0] == h.REQTYPE_STD_DEVICE_IN
                and s[1] == h.GET_DESCRIPTOR
                and s[3] == h.DESCRIPTOR_DEVICE
                and c["data_len"][i] >= 12
            ):
                o = int(c["data_off"][i])
                vid = int.from_bytes(raw.buf[o + 8 : o + 10], "little")
                pid = int.from_bytes(raw.buf[o + 10 : o + 12], "little")
                if (vid, pid) == (DK2_VID, DK2_PID):
                    candidates.add(key[:2])
    dk2_in = is_in & (c["data_len"] == DK2_IN_LEN) & (first_byte == DK2_IN_ID)
    score: dict[tuple[int, int], int] = {}
    if dk2_in.any():
        score = _count_devices(c["bus"][dk2_in], c["dev"][dk2_in])
    pool = candidates or set(score)
    if not pool:
        return [], None
    spans = {}
    for k in pool:
        m = dk2_in & (c["bus"] == k[0]) & (c["dev"] == k[1])
        if m.any():
            spans[k] = (int(raw.t_ns[m].min()), int(raw.t_ns[m].max()))
    if not spans:
        return [min(pool)], None
    order = sorted(spans, key=lambda k: spans[k][0])
    if all(spans[a][1] < spans[b][0] for a, b in itertools.pairwise(order)):
        # One headset that re-enumerated (unplug/replug gives it a new device number): keep all of it.
        note = f"the DK2 re-enumerated during the capture ({', '.join(f'{b}:{d}' for b, d in order)}); all used in time order"
        return order, note if len(order) > 1 else None
    best = max(spans, key=lambda k: score.get(k, 0))
    others = ", ".join(f"{b}:{d}" for b, d in order if (b, d) != best)
    return (
        [best],
        f"several DK2s streamed at the same time; using {best[0]}:{best[1]} (also {others}; --device picks one)",
    )


def read_capture(
    path: str | os.PathLike, device: tuple[int, int] | None = None, max_bytes: int | None = None
) -> Capture:
    """Read a capture and select the DK2's traffic (or ``device=(bus, devnum)``). ``path`` ``-`` reads
    stdin; ``max_bytes`` bounds the decompressed size (container.DEFAULT_MAX_CAPTURE_BYTES).

    Raises CaptureError when the file is not a capture or holds no DK2 traffic; damage after readable
    packets is reported in ``Capture.errors`` instead.
    """
    path = os.fspath(path)
    try:
        raw = read_packets(path, max_bytes)
    except ValueError as exc:
        raise CaptureError(str(exc)) from exc
    counts = CaptureCounts(urbs=len(raw.offset))
    c = _decode_headers(raw, counts)
    has_data = c["valid"] & (c["data_len"] > 0)
    # Successful interrupt IN completions, empty ones included (the stream counts those as malformed);
    # failed ones (unlinked at close, unplug) carry no report and are counted as in_errors.
    is_in = (
        c["valid"]
        & (c["urb_type"] == h.URB_COMPLETE)
        & (c["xfer"] == h.XFER_INTERRUPT)
        & (c["ep"] == IN_ENDPOINT)
        & (c["status"] == 0)
    )
    first_byte = np.zeros(len(raw.offset), np.uint8)
    if has_data.any():
        first_byte[has_data] = np.frombuffer(raw.buf, np.uint8)[c["data_off"][has_data]]
    errors = [msg for _, msg in raw.errors]
    offsets = [o for o, _ in raw.errors]
    devices: dict[tuple[int, int], int] = {}
    if c["valid"].any():
        devices = _count_devices(c["bus"][c["valid"]], c["dev"][c["valid"]])
    note = None
    if device is None:
        picked, note = _pick_devices(raw, c, is_in, first_byte)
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
    mine = np.zeros(len(raw.offset), bool)
    for b, d in picked:
        mine |= c["valid"] & (c["bus"] == b) & (c["dev"] == d)
    counts.foreign_urbs = int((c["valid"] & ~mine).sum())
    sel_in = mine & is_in
    ins = np.nonzero(sel_in)[0]
    counts.in_errors = int(
        (
            mine & (c["xfer"] == h.XFER_INTERRUPT) & (c["urb_type"] == h.URB_COMPLETE) & (c["status"] != 0)
        ).sum()
    )
    # Control transfers: pair submits (setup, OUT data) with completions (status, IN data).
    features: list[UsbPacket] = []
    pending: dict[tuple[int, int, int], tuple[int, UsbPacket | None, np.ndarray]] = {}
    other = 0
    for i in np.nonzero(mine & (c["xfer"] == h.XFER_CONTROL))[0]:
        bus, dev = int(c["bus"][i]), int(c["dev"][i])
        uid = (bus, dev, int(c["urb_id"][i]))
        t_ns = int(raw.t_ns[i])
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
                        t_ns * 1e-9,
                        "set",
                        raw.buf[o : o + n],
                        w_value & 0xFF,
                        bus,
                        dev,
                        int(c["ep"][i]),
                        0,
                        int(raw.block_offset[i]),
                        bytes(s),
                        t_ns,
                    )
                    features.append(pkt)
                pending[uid] = (w_value & 0xFF, pkt, s)
            else:
                other += 1
                pending[uid] = (-1, None, s)
        elif c["urb_type"][i] == h.URB_COMPLETE:
            if uid not in pending:
                counts.unmatched_completions += 1
                continue
            rid, pkt, s = pending.pop(uid)
            status = int(c["status"][i])
            if pkt is not None:  # SET completion: only its status matters
                pkt.status = status
            elif rid >= 0:
                features.append(
                    UsbPacket(
                        t_ns * 1e-9,
                        "get",
                        raw.buf[o : o + n],
                        rid,
                        bus,
                        dev,
                        int(c["ep"][i]),
                        status,
                        int(raw.block_offset[i]),
                        bytes(s),
                        t_ns,
                    )
                )
    counts.other_control = other
    counts.submit_only = int((mine & ~sel_in & (c["xfer"] == h.XFER_INTERRUPT)).sum()) - counts.in_errors
    return Capture(
        path=path,
        container=raw.container,
        compressed=raw.compressed,
        linktypes=sorted({i.linktype for i in raw.interfaces}),
        device_address=picked[0],
        device_addresses=picked,
        notes=[note] if note else [],
        in_bus=c["bus"][ins],
        in_dev=c["dev"][ins],
        devices=devices,
        in_t_ns=raw.t_ns[ins],
        in_offset=c["data_off"][ins],
        in_len=c["data_len"][ins],
        in_block=raw.block_offset[ins],
        features=features,
        counts=counts,
        errors=errors,
        error_offsets=offsets,
        comments=raw.comments,
        _buf=raw.buf,
    )
