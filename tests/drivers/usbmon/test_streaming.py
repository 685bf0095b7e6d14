"""The reader streams: a capture read in small windows (blocks straddling every window boundary)
gives exactly what one window holding the whole file gives, and memory follows the DK2 reports
kept, not the size of the file."""

from __future__ import annotations

import gzip
import itertools
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from riftd.drivers.usbmon import Capture, CaptureError, CaptureWriter, read_capture
from riftd.drivers.usbmon import header as h

from .helpers import T0, write_mouse_poll
from .helpers import report as _report

WHOLE = 1 << 30  # one window: the file parsed as one buffer
DK2_SETUP_GET = h.setup_packet(h.REQTYPE_CLASS_IFACE_IN, h.HID_GET_REPORT, 0x0302, 0, 7)


def _busy_bus(path: Path, container: str = "pcapng") -> None:
    """A DK2 that re-enumerates (1:2, then 1:7, each answering GET_DESCRIPTOR), among a mouse (1:5),
    a storage device streaming bulk blocks of varying size (2:3), feature GET/SETs, a GET whose
    completion comes much later, other control requests, failed polls and a completion without
    its submit: runs of equal blocks (the strided walk) broken up by odd ones (the block walk)."""
    rng = np.random.default_rng(3)
    with CaptureWriter(path, container=container, descriptor=True) as w:
        t = T0
        w.write_get(t_ns=t, report_id=2, data=bytes([2, 0, 0, 0x2C, 0, 0xE8, 3]))
        late = w.write_urb(t + 10, urb_type=h.URB_SUBMIT, xfer=h.XFER_CONTROL, ep=0x80, setup=DK2_SETUP_GET)
        for i in range(300):
            t += 1_000_000
            w.write_in(t_ns=t, data=_report(i))
            if i % 37 == 0:
                w.write_set(t_ns=t + 5, data=bytes([17, 0, 0, 11, 0x10, 0x27]))
            if i % 11 == 0:
                n = int(rng.integers(1, 3000))
                w.write_urb(
                    t + 7, urb_type=h.URB_COMPLETE, xfer=h.XFER_BULK, ep=0x82, data=bytes(n), bus=2, devnum=3
                )
            if i % 5 == 0:
                write_mouse_poll(w, t, lead_ns=400)
            if i == 150:
                w.write_urb(t + 9, urb_type=h.URB_COMPLETE, xfer=h.XFER_INTERRUPT, ep=0x81, status=-2)
                w.write_urb(t + 9, urb_type=h.URB_COMPLETE, xfer=h.XFER_CONTROL, ep=0x80, urb_id=12345)
                idle = h.setup_packet(h.REQTYPE_CLASS_IFACE_OUT, 0x0A, 0, 0, 0)  # SET_IDLE
                uid = w.write_urb(t + 10, urb_type=h.URB_SUBMIT, xfer=h.XFER_CONTROL, ep=0x00, setup=idle)
                w.write_urb(t + 11, urb_type=h.URB_COMPLETE, xfer=h.XFER_CONTROL, ep=0x00, urb_id=uid)
        w.write_urb(
            t + 20,
            urb_type=h.URB_COMPLETE,
            xfer=h.XFER_CONTROL,
            ep=0x80,
            data=bytes([2]) + bytes(6),
            urb_id=late,
        )
        w.devnum = 7  # unplugged and back: a new device number, enumerated again
        w._descriptor_pending = True
        for i in range(300, 500):
            t += 1_000_000
            w.write_in(t_ns=t, data=_report(i))


def _digest(cap: Capture) -> dict[str, Any]:
    """Everything a read gives, as plain values: compared whole between window sizes."""
    return {
        "container": cap.container,
        "compressed": cap.compressed,
        "linktypes": cap.linktypes,
        "device_addresses": cap.device_addresses,
        "devices": cap.devices,
        "notes": cap.notes,
        "counts": cap.counts.as_dict(),
        "errors": cap.errors,
        "error_offsets": cap.error_offsets,
        "comments": cap.comments,
        "in_t_ns": cap.in_t_ns.tolist(),
        "in_len": cap.in_len.tolist(),
        "in_block": cap.in_block.tolist(),
        "in_bus": None if cap.in_bus is None else cap.in_bus.tolist(),
        "in_dev": None if cap.in_dev is None else cap.in_dev.tolist(),
        "in_payloads": cap.in_payloads(),
        "in_data": cap.in_data().tobytes(),
        "features": [(p.t_ns, p.kind, p.data, p.report_id, p.devnum, p.status, p.offset, p.setup) for p in cap.features],
        "packets": [(p.t_ns, p.kind, p.data, p.report_id, p.bus, p.devnum, p.offset) for p in cap.packets],
    }  # fmt: skip


def _damaged(raw: bytes, how: str) -> bytes:
    if how == "intact":
        return raw
    if how == "truncated":  # inside a block of the re-enumerated device's stream
        return raw[: len(raw) - 1001]
    b = bytearray(raw)  # a block length that is no length, near the end
    at = len(raw) - 3000
    while b[at : at + 4] != (6).to_bytes(4, "little"):  # the next EPB
        at += 4
    b[at + 4 : at + 8] = (7).to_bytes(4, "little")
    return bytes(b)


@pytest.mark.parametrize("how", ["intact", "truncated", "corrupt"])
@pytest.mark.parametrize("kind", ["pcapng", "pcapng.gz", "members.pcapng.gz", "pcap"])
def test_small_windows_read_exactly_what_one_whole_buffer_reads(tmp_path: Path, kind: str, how: str) -> None:
    src = tmp_path / "src.cap"
    _busy_bus(src, container="pcap" if kind == "pcap" else "pcapng")
    if kind == "pcap" and how == "corrupt":
        pytest.skip("a pcap record has no trailing length to corrupt")
    data = _damaged(src.read_bytes(), how)
    path = tmp_path / f"bus.{kind}"
    if kind.startswith("members"):  # concatenated gzip members, cut anywhere (gzip allows it)
        cuts = [0, len(data) // 7, len(data) // 2, len(data)]
        path.write_bytes(b"".join(gzip.compress(data[a:b]) for a, b in itertools.pairwise(cuts)))
    else:
        path.write_bytes(gzip.compress(data) if kind.endswith(".gz") else data)
    whole = _digest(read_capture(path, window_bytes=WHOLE))
    assert whole["device_addresses"] == [(1, 2), (1, 7)] and "re-enumerated" in whole["notes"][0]
    assert whole["counts"]["foreign_urbs"] > 0 and whole["counts"]["submit_only"] == 0
    assert (2, 3) in whole["devices"] and (1, 5) in whole["devices"]
    assert [f[1] for f in whole["features"][:2]] == ["get", "set"]
    if how == "intact":
        assert not whole["errors"] and len(whole["in_t_ns"]) == 500
        assert whole["counts"]["in_errors"] == 1 and whole["counts"]["unmatched_completions"] == 1
        assert whole["counts"]["other_control"] == 5  # 2 x 2 GET_DESCRIPTOR, SET_IDLE
        assert ("get", 2) in [(f[1], f[3]) for f in whole["features"][1:]]  # the late completion
    else:
        assert whole["errors"] and 0 < len(whole["in_t_ns"]) < 500
        assert f"byte offset {whole['error_offsets'][-1]}" in whole["errors"][-1]
    for window in (64, 100, 333, 4096):
        assert _digest(read_capture(path, window_bytes=window)) == whole, f"window {window}"


def test_a_block_longer_than_any_real_one_is_corruption_named_at_its_offset(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from riftd.drivers.usbmon import walkers

    monkeypatch.setattr(walkers.PcapngWalker, "max_block", 64 << 10)  # MAX_BLOCK_BYTES, scaled down
    path = tmp_path / "c.pcapng"
    _busy_bus(path)
    raw = bytearray(path.read_bytes())
    at = raw.index((6).to_bytes(4, "little"), len(raw) // 2)
    while int.from_bytes(raw[at + 4 : at + 8], "little") % 4:
        at = raw.index((6).to_bytes(4, "little"), at + 1)
    raw[at + 4 : at + 8] = (1 << 20).to_bytes(4, "little")  # 1 MiB, past the bound and the file's end
    path.write_bytes(bytes(raw))
    whole = read_capture(path, window_bytes=WHOLE)
    cap = read_capture(path, window_bytes=4096)
    assert cap.error_offsets == [at] and cap.errors == whole.errors and cap.n_in == whole.n_in > 0
    assert "truncated" in cap.errors[0] and f"{len(raw) - at} left" in cap.errors[0]
    raw += bytes(1 << 20)  # now the file is long enough to hold it: corrupt, not held in memory
    path.write_bytes(bytes(raw))
    cap = read_capture(path, window_bytes=4096)
    assert (
        cap.error_offsets == [at] and f"length {1 << 20} is more than the {64 << 10} bytes" in cap.errors[0]
    )
    assert cap.n_in == whole.n_in


FOREIGN_MB = 50


def _big_foreign_capture(path: Path, n_dk2: int = 2000) -> None:
    """50 MB of a bulk device (16 KiB transfers) with DK2 reports interleaved."""
    chunk = bytes(range(256)) * 64
    with CaptureWriter(path) as w:
        t = T0
        for i in range(FOREIGN_MB * 64):
            t += 100_000
            w.write_urb(t, urb_type=h.URB_COMPLETE, xfer=h.XFER_BULK, ep=0x82, data=chunk, bus=2, devnum=3)
            if i < n_dk2:
                w.write_in(t_ns=t + 1, data=_report(i))


def test_memory_follows_the_reports_kept_not_the_file(tmp_path: Path) -> None:
    path = tmp_path / "big.pcapng"
    _big_foreign_capture(path)
    size = path.stat().st_size
    assert size > FOREIGN_MB << 20
    code = f"""
import tracemalloc
from riftd.drivers.usbmon import read_capture
tracemalloc.start()
cap = read_capture({str(path)!r})
print(cap.n_in, cap.counts.foreign_urbs, tracemalloc.get_traced_memory()[1])
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    n_in, foreign, peak = (int(x) for x in r.stdout.split())
    assert n_in == 2000 and foreign == FOREIGN_MB * 64
    # About two 4 MiB windows (the one walked, the next one read) and their header rows: a fraction of
    # the 50 MB file, and the same for any file size.
    assert peak < 16 << 20, f"peak {peak / 2**20:.1f} MiB for a {size / 2**20:.0f} MiB file"


def test_the_decompressed_bound_is_kept_and_configurable(tmp_path: Path) -> None:
    path = tmp_path / "big.pcapng.gz"
    _big_foreign_capture(tmp_path / "big.pcapng", n_dk2=50)
    path.write_bytes(gzip.compress((tmp_path / "big.pcapng").read_bytes(), compresslevel=1))
    with pytest.raises(CaptureError, match=f"more than {16 << 20} bytes"):
        read_capture(path, max_bytes=16 << 20)
    assert read_capture(path, max_bytes=64 << 20).n_in == 50


@pytest.mark.parametrize("tsresol", [0x00, 0x13, 0x80 | 40, 0x80 | 10])
def test_a_timestamp_is_the_same_whether_its_block_is_walked_in_a_run_or_alone(
    tmp_path: Path, tsresol: int
) -> None:
    """Coarse units overflow int64 (clamped), fine binary ones need exact integer work: the strided
    walk (runs of blocks inside one window) and the block walk (tiny windows) agree to the ns."""
    path = tmp_path / "c.pcapng"
    _busy_bus(path)
    raw = path.read_bytes()
    marker = b"\x09\x00\x01\x00\x09"  # if_tsresol = 9, as CaptureWriter writes it
    path.write_bytes(raw.replace(marker, b"\x09\x00\x01\x00" + bytes([tsresol]), 1))
    whole, small = read_capture(path, window_bytes=WHOLE), read_capture(path, window_bytes=64)
    np.testing.assert_array_equal(whole.in_t_ns, small.in_t_ns)
    num, den = {0x00: (10**9, 1), 0x13: (1000, 1), 0x80 | 40: (10**9, 1 << 40), 0x80 | 10: (10**9, 1024)}[
        tsresol
    ]
    first = T0 + 1_000_000  # the first IN report's raw count (written in ns; 0x13 is read as us)
    assert int(whole.in_t_ns[0]) == min(first * num // den, (1 << 63) - 1)
