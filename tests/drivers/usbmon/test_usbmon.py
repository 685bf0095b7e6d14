"""usbmon capture I/O: every container variant, damage, other devices, and Wireshark's view."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from riftd.drivers.usbmon import Capture, CaptureError, CaptureWriter, read_capture
from riftd.drivers.usbmon import header as h

from .helpers import T0, write_mouse_poll
from .helpers import report as _report

CONFIG = bytes([2, 0, 0, 0x2C, 0, 0xE8, 3])
KEEPALIVE = bytes([17, 0, 0, 11, 0x10, 0x27])


def _write(
    path: Path,
    n: int = 50,
    *,
    container: str = "pcapng",
    byteorder: str = "<",
    ts_resolution: str = "ns",
    linktype: int = h.LINKTYPE_USB_LINUX_MMAPPED,
) -> list[tuple[int, bytes]]:
    ins = [(T0 + 5_000_000 + i * 1_000_000 + 123, _report(i)) for i in range(n)]
    with CaptureWriter(
        path, container=container, byteorder=byteorder, ts_resolution=ts_resolution, linktype=linktype
    ) as w:
        w.write_get(t_ns=T0, report_id=2, data=CONFIG)
        w.write_set(t_ns=T0 + 1_000_000, data=KEEPALIVE)
        for t, d in ins:
            w.write_in(t_ns=t, data=d)
    return ins


def _write_small(path: Path) -> tuple[list[tuple[int, bytes]], bytearray]:
    """30 IN reports only, at small raw timestamps (no overflow in any unit); returns them and the bytes."""
    ins = [(5_000 + 37 * i, _report(i)) for i in range(30)]
    with CaptureWriter(path, descriptor=False) as w:
        for t, d in ins:
            w.write_in(t_ns=t, data=d)
    return ins, bytearray(path.read_bytes())


def _check(cap: Capture, ins: list[tuple[int, bytes]], ts_div: int = 1) -> None:
    assert cap.device_address == (1, 2)
    assert cap.n_in == len(ins)
    assert [cap.in_payload(i) for i in range(cap.n_in)] == [d for _, d in ins]
    np.testing.assert_array_equal(cap.in_t_ns, [t // ts_div * ts_div for t, _ in ins])
    np.testing.assert_array_equal(
        cap.in_data(), np.frombuffer(b"".join(d for _, d in ins), np.uint8).reshape(-1, 64)
    )
    kinds = [(p.kind, p.report_id, p.data) for p in cap.features]
    assert kinds == [("get", 2, CONFIG), ("set", 17, KEEPALIVE)]
    assert cap.feature_reports() == {2: CONFIG}
    assert not cap.errors


@pytest.mark.parametrize("container", ["pcapng", "pcap"])
@pytest.mark.parametrize("byteorder", ["<", ">"])
@pytest.mark.parametrize("ts_resolution", ["ns", "us"])
@pytest.mark.parametrize("linktype", [220, 189])
def test_every_container_variant_reads_back(
    tmp_path: Path, container: str, byteorder: str, ts_resolution: str, linktype: int
) -> None:
    path = tmp_path / "c.pcap"
    ins = _write(
        path, container=container, byteorder=byteorder, ts_resolution=ts_resolution, linktype=linktype
    )
    cap = read_capture(path)
    _check(cap, ins, 1 if ts_resolution == "ns" else 1000)
    assert cap.container == container and cap.linktypes == [linktype]


def test_gzip_by_suffix_and_by_magic(tmp_path: Path) -> None:
    ins = _write(tmp_path / "c.pcapng.gz")
    cap = read_capture(tmp_path / "c.pcapng.gz")
    assert cap.compressed
    _check(cap, ins)
    # A gzip file without the .gz name is recognised by its magic.
    (tmp_path / "renamed.pcapng").write_bytes((tmp_path / "c.pcapng.gz").read_bytes())
    _check(read_capture(tmp_path / "renamed.pcapng"), ins)


def test_packets_view_is_in_file_order(tmp_path: Path) -> None:
    ins = _write(tmp_path / "c.pcapng", n=5)
    pk = read_capture(tmp_path / "c.pcapng").packets
    assert [p.kind for p in pk] == ["get", "set"] + ["in"] * 5
    assert pk[2].data == ins[0][1] and pk[2].report_id == 11 and pk[2].t_ns == ins[0][0]
    assert pk[0].setup is not None and pk[1].setup is not None
    assert pk[0].setup[:2] == bytes([0xA1, 0x01]) and pk[1].setup[:2] == bytes([0x21, 0x09])


@pytest.mark.parametrize("suffix", [".pcapng", ".pcapng.gz", ".pcap"])
def test_truncated_file_yields_readable_part_and_names_offset(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"c{suffix}"
    ins = _write(path, n=40, container="pcap" if suffix == ".pcap" else "pcapng")
    raw = path.read_bytes()
    if suffix.endswith(".gz"):
        path.write_bytes(raw[:-30])  # lose the gzip tail: the last deflate block and the trailer
        cap = read_capture(path)
        assert cap.errors and "gzip" in cap.errors[0] and "offset" in cap.errors[0]
        assert 0 < cap.n_in < len(ins)
        assert [cap.in_payload(i) for i in range(cap.n_in)] == [d for _, d in ins[: cap.n_in]]
        return
    cut = len(raw) - 100  # inside the second-to-last IN record
    path.write_bytes(raw[:cut])
    cap = read_capture(path)
    assert cap.n_in == len(ins) - 1
    assert [cap.in_payload(i) for i in range(cap.n_in)] == [d for _, d in ins[:-1]]
    assert "truncated" in cap.errors[0] and f"byte offset {cap.error_offsets[0]}" in cap.errors[0]
    assert cap.error_offsets[0] <= cut


def test_corrupt_block_length_stops_with_offset(tmp_path: Path) -> None:
    path = tmp_path / "c.pcapng"
    ins, raw = _write_small(path)
    blk = 160  # every IN block is 28 + 64 + 64 + 4 bytes
    bad = len(raw) - 10 * blk
    raw[bad + 4 : bad + 8] = (7).to_bytes(4, "little")
    path.write_bytes(bytes(raw))
    cap = read_capture(path)
    assert cap.n_in == len(ins) - 10
    assert cap.error_offsets == [bad] and f"byte offset {bad}" in cap.errors[0]


def test_random_damage_never_raises_or_hangs(tmp_path: Path) -> None:
    path = tmp_path / "c.pcapng"
    _write(path, n=20)
    raw = path.read_bytes()
    rng = np.random.default_rng(0)
    for _ in range(60):
        b = bytearray(raw[: rng.integers(30, len(raw))])
        for _ in range(rng.integers(0, 4)):
            b[rng.integers(0, len(b))] = rng.integers(0, 256)
        path.write_bytes(bytes(b))
        try:
            cap = read_capture(path)
        except CaptureError as exc:  # header destroyed or no DK2 packet left: a clear error
            assert str(exc)
            continue
        assert cap.n_in <= 20


def test_not_a_capture(tmp_path: Path) -> None:
    (tmp_path / "x.pcapng").write_text("hello, this is text")
    with pytest.raises(CaptureError, match="not a pcap or pcapng"):
        read_capture(tmp_path / "x.pcapng")


def _dumpcap_like(path: Path, *, descriptor: bool) -> list[bytes]:
    """A bus with a mouse (1:5, 8-byte reports on ep 0x81), a storage device (2:3) and the DK2 (1:2),
    logged as usbmon does: every interrupt poll as a submit and a completion."""
    dk2 = []
    with CaptureWriter(path, descriptor=descriptor) as w:
        t = T0
        for i in range(30):
            t += 1_000_000
            w.write_urb(
                t - 900_000, urb_type=h.URB_SUBMIT, xfer=h.XFER_INTERRUPT, ep=0x81, length=64, interval=1
            )
            w.write_in(t_ns=t, data=_report(i))
            dk2.append(_report(i))
            write_mouse_poll(w, t, lead_ns=500)
            w.write_urb(
                t + 10,
                urb_type=h.URB_COMPLETE,
                xfer=h.XFER_BULK,
                ep=0x82,
                data=bytes([11]) + bytes(63),
                bus=2,
                devnum=3,
            )
        # The hidraw close unlinks the pending poll: a completion with -ENOENT and no data.
        w.write_urb(t + 2000, urb_type=h.URB_COMPLETE, xfer=h.XFER_INTERRUPT, ep=0x81, status=-2)
    return dk2


@pytest.mark.parametrize("descriptor", [True, False])
def test_foreign_devices_and_submit_only_urbs_are_ignored(tmp_path: Path, descriptor: bool) -> None:
    dk2 = _dumpcap_like(tmp_path / "bus.pcapng", descriptor=descriptor)
    cap = read_capture(tmp_path / "bus.pcapng")
    assert cap.device_address == (1, 2)
    assert cap.in_payloads() == dk2
    assert cap.counts.foreign_urbs == 30 * 3
    assert cap.counts.submit_only == 30 and cap.counts.in_errors == 1
    mouse = read_capture(tmp_path / "bus.pcapng", device=(1, 5))
    assert mouse.n_in == 30 and set(mouse.in_len.tolist()) == {8}
    with pytest.raises(CaptureError, match="devices seen"):
        read_capture(tmp_path / "bus.pcapng", device=(4, 4))


def test_no_dk2_names_the_devices_seen(tmp_path: Path) -> None:
    with CaptureWriter(tmp_path / "m.pcapng", descriptor=False) as w:
        w.write_urb(T0, urb_type=h.URB_COMPLETE, xfer=h.XFER_INTERRUPT, ep=0x81, data=bytes(8), devnum=5)
    with pytest.raises(CaptureError, match=r"no DK2.*1:5 \(1 URBs\).*--device"):
        read_capture(tmp_path / "m.pcapng")


def _wireshark_tool(name: str) -> str:
    """The path of a Wireshark tool. Without it the test skips; with the environment variable CI set
    it fails instead, since the CI setup (.ci/run) installs Wireshark and a missing tool there is a
    setup fault, not a pass."""
    exe = shutil.which(name)
    if exe is None:
        msg = f"{name} (Wireshark) not installed (Debian: apt-get install -y tshark)"
        if os.environ.get("CI"):
            pytest.fail(f"{msg}, and CI is set: the CI setup must provide it")
        pytest.skip(msg)
    return exe


@pytest.mark.parametrize("fmt", ["pcap", "nsecpcap", "pcapng"])
def test_files_rewritten_by_wiretap_read_the_same(tmp_path: Path, fmt: str) -> None:
    """editcap (Wireshark's own writer) re-encodes our capture; the reader must not care."""
    editcap = _wireshark_tool("editcap")
    src = tmp_path / "c.pcapng"
    ins = _write(src)
    mid = tmp_path / "c.pcap"
    subprocess.run([editcap, "-F", "pcap", str(src), str(mid)], check=True, capture_output=True)
    out = tmp_path / f"out.{fmt}"
    subprocess.run(
        [editcap, "-F", fmt, str(src if fmt != "pcapng" else mid), str(out)],
        check=True,
        capture_output=True,
    )
    _check(read_capture(out), ins, 1 if fmt == "nsecpcap" else 1000)


def test_tshark_shows_the_hid_data(tmp_path: Path) -> None:
    tshark = _wireshark_tool("tshark")
    path = tmp_path / "c.pcapng"
    ins = _write(path, n=10)
    res = subprocess.run(
        [
            tshark,
            "-r",
            str(path),
            "-T",
            "fields",
            "-e",
            "usb.device_address",
            "-e",
            "usbhid.data",
            "-e",
            "usb.capdata",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    hexes = [f.replace(":", "") for line in res.stdout.splitlines() for f in line.split("\t")[1:] if f]
    assert hexes == [d.hex() for _, d in ins]
    info = subprocess.run([tshark, "-r", str(path)], capture_output=True, text=True, check=True).stdout
    assert "GET_REPORT" in info and "SET_REPORT" in info and "GET DESCRIPTOR Response DEVICE" in info


def test_concatenated_sections_with_different_resolutions(tmp_path: Path) -> None:
    """pcapng allows several sections; each has its own interfaces and timestamp resolution."""
    a = _write(tmp_path / "a.pcapng", n=5)
    with CaptureWriter(tmp_path / "b.pcapng", ts_resolution="us", byteorder=">", descriptor=False) as w:
        b = [(T0 + 90_000_000 + i * 1_000_000, _report(100 + i)) for i in range(5)]
        for t, d in b:
            w.write_in(t_ns=t, data=d)
    both = tmp_path / "both.pcapng"
    both.write_bytes((tmp_path / "a.pcapng").read_bytes() + (tmp_path / "b.pcapng").read_bytes())
    cap = read_capture(both)
    assert cap.in_payloads() == [d for _, d in a + b]
    np.testing.assert_array_equal(cap.in_t_ns, [t for t, _ in a] + [t // 1000 * 1000 for t, _ in b])


def test_reenumerated_headset_is_followed_and_simultaneous_ones_are_told_apart(tmp_path: Path) -> None:
    """Unplug/replug during a dumpcap capture gives the DK2 a new device number: both halves belong
    to it. Two DK2s streaming at once are two headsets: the busier one is used and a note says so."""
    first = [(T0 + i * 1_000_000, _report(i)) for i in range(20)]
    second = [(T0 + 500_000_000 + i * 1_000_000, _report(50 + i)) for i in range(30)]
    with CaptureWriter(tmp_path / "re.pcapng", devnum=2) as w:
        for t, d in first:
            w.write_in(t_ns=t, data=d)
    with CaptureWriter(tmp_path / "re2.pcapng", devnum=9) as w:
        for t, d in second:
            w.write_in(t_ns=t, data=d)
    re = tmp_path / "both.pcapng"
    re.write_bytes((tmp_path / "re.pcapng").read_bytes() + (tmp_path / "re2.pcapng").read_bytes())
    cap = read_capture(re)
    assert cap.device_addresses == [(1, 2), (1, 9)] and "re-enumerated" in cap.notes[0]
    assert cap.in_payloads() == [d for _, d in first + second]
    assert [p.devnum for p in cap.packets if p.kind == "in"] == [2] * 20 + [9] * 30
    with CaptureWriter(tmp_path / "two.pcapng", descriptor=False) as w:
        for i, (t, d) in enumerate(second):
            w.write_in(t_ns=t, data=d)
            if i % 2:
                w.write_urb(t + 10, urb_type=h.URB_COMPLETE, xfer=h.XFER_INTERRUPT, ep=0x81, data=d, devnum=4)
    cap = read_capture(tmp_path / "two.pcapng")
    assert cap.device_addresses == [(1, 2)] and "several DK2s" in cap.notes[0] and cap.n_in == 30
    assert read_capture(tmp_path / "two.pcapng", device=(1, 4)).n_in == 15


@pytest.mark.parametrize(("code", "unit_ns"), [(0x80 | 10, 1e9 / 1024), (6, 1000.0), (3, 1e6)])
def test_any_timestamp_resolution(tmp_path: Path, code: int, unit_ns: float) -> None:
    """if_tsresol: 10^-v or 2^-v seconds per unit (pcapng spec); re-label the units of a written file."""
    path = tmp_path / "c.pcapng"
    ins, raw = _write_small(path)
    opt = raw.index(bytes([9, 0, 1, 0, 9]))  # if_tsresol option: code 9, length 1, value 9
    raw[opt + 4] = code
    path.write_bytes(bytes(raw))
    cap = read_capture(path)
    expect = [int(t * unit_ns) for t, _ in ins]  # the same raw counts, now in the new unit
    assert np.max(np.abs(cap.in_t_ns - np.array(expect, dtype=np.float64))) <= 1
