"""Hostile capture files: gzip bombs, files that are not files, odd pcapng timestamp resolutions.
Each gives a clear error naming the file (or a counted, named problem) with bounded memory."""

from __future__ import annotations

import gzip
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from riftd.drivers.usbmon import CaptureError, read_capture

from riftd.core import paths

from .conftest import HANG_GUARD_S, child_env, limit_child


def _bomb(path: Path, members: int, member_mb: int = 16) -> None:
    """A gzip bomb that is a valid capture: concatenated gzip members of one bulk transfer of zeros
    repeated, ``members * member_mb`` MB inflated from ~16 KB each. Zeros alone would stop at the
    first window (not a capture); these blocks stream through until the bound stops them."""
    from riftd.drivers.usbmon import CaptureWriter
    from riftd.drivers.usbmon import header as h

    one = path.with_name("one.pcapng")
    with CaptureWriter(one, descriptor=False) as w:
        w.write_urb(1, urb_type=h.URB_COMPLETE, xfer=h.XFER_BULK, ep=0x82, data=bytes(16320), bus=2, devnum=3)
    raw = one.read_bytes()
    one.unlink()
    block = raw[-int.from_bytes(raw[-4:], "little") :]  # the last block (its trailing length)
    assert block[:4] == (6).to_bytes(4, "little") and len(block) == 28 + 64 + 16320 + 4
    member = gzip.compress(block * ((member_mb << 20) // len(block)), compresslevel=9)
    with open(path, "wb") as f:
        f.write(gzip.compress(raw[: -len(block)]))
        for _ in range(members):
            f.write(member)


def test_gzip_bomb_stops_at_the_limit(tmp_path: Path) -> None:
    bomb = tmp_path / "bomb.pcapng.gz"
    _bomb(bomb, members=4)  # 64 MB inflated
    with pytest.raises(CaptureError, match="more than 16777216 bytes"):
        read_capture(bomb, max_bytes=16 << 20)


@pytest.mark.slow
def test_gzip_bomb_against_dump_under_a_memory_limit(tmp_path: Path) -> None:
    """A bomb of 1.1 GiB inflated (about 1 MB on disk) streams through `riftd dump` in a process
    limited to 1 GiB of address space: it holds a window, never the file. Under the default bound
    it is read to the end (no DK2 in it); under --max-capture-mb it stops at the bound."""
    bomb = tmp_path / "bomb.pcapng.gz"
    _bomb(bomb, members=72)

    def dump(*extra: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "riftd", "dump", str(bomb), "--summary", *extra],
            capture_output=True,
            text=True,
            env=child_env(tmp_path),
            preexec_fn=limit_child(as_bytes=1 << 30),
            timeout=HANG_GUARD_S * 3,
        )

    r = dump()
    assert r.returncode == 2, r.stderr[-2000:]
    assert "no DK2 (2833:0021) traffic found; devices seen: 2:3" in r.stderr
    assert "Traceback" not in r.stderr and "MemoryError" not in r.stderr
    r = dump("--max-capture-mb", "64")
    assert r.returncode == 2, r.stderr[-2000:]
    assert "bomb.pcapng.gz" in r.stderr and f"more than {64 << 20} bytes" in r.stderr
    assert "Traceback" not in r.stderr and "MemoryError" not in r.stderr


def test_device_and_fifo_are_refused_without_blocking(tmp_path: Path) -> None:
    with pytest.raises(CaptureError, match="character device"):
        read_capture("/dev/zero")
    fifo = tmp_path / "cap.fifo"
    os.mkfifo(fifo)
    with pytest.raises(CaptureError, match="FIFO"):
        read_capture(fifo)  # would block forever if it were opened


def test_stdin_is_read_when_asked_for_with_a_dash(tmp_path: Path) -> None:
    data = paths.bundled_capture().read_bytes()
    r = subprocess.run(
        [sys.executable, "-m", "riftd", "dump", "-", "--summary", "--json"],
        input=data,
        capture_output=True,
        env=child_env(tmp_path),
        timeout=HANG_GUARD_S * 2,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert b"10000" in r.stdout


def _with_tsresol(src: bytes, value: int) -> bytes:
    marker = b"\x09\x00\x01\x00\x09"  # option if_tsresol, length 1, value 9 (ns), as riftd writes it
    assert marker in src
    return src.replace(marker, b"\x09\x00\x01\x00" + bytes([value]), 1)


@pytest.mark.parametrize("value", [0x00, 0x13, 0x7F, 0x3F, 0xBF, 0xFF])
def test_odd_if_tsresol_is_named_not_a_traceback(tmp_path: Path, value: int) -> None:
    data = paths.bundled_capture().read_bytes()
    cap = tmp_path / f"tsresol_{value:02x}.pcapng"
    cap.write_bytes(_with_tsresol(data, value))
    c = read_capture(cap)  # must not raise
    assert c.n_in > 0
    if value in (0x7F, 0x3F, 0xBF, 0xFF):  # beyond 10^-18 / 2^-62
        assert any("if_tsresol" in e for e in c.errors)


def test_truncated_and_garbage_captures_still_hold(tmp_path: Path) -> None:
    """Attacks that already held: keep them holding."""
    data = paths.bundled_capture().read_bytes()
    cut = tmp_path / "cut.pcapng"
    cut.write_bytes(data[: len(data) // 2 + 13])
    c = read_capture(cut)
    assert c.n_in > 0 and c.errors
    junk = tmp_path / "junk.pcapng"
    junk.write_bytes(os.urandom(4096))
    with pytest.raises(CaptureError):
        read_capture(junk)
    gz = tmp_path / "cut.pcapng.gz"
    gz.write_bytes(gzip.compress(data)[:-100])
    c = read_capture(gz)
    assert c.n_in > 0 and any("gzip" in e for e in c.errors)


def test_capture_read_does_not_hang_on_a_fifo_in_a_thread(tmp_path: Path) -> None:
    fifo = tmp_path / "f"
    os.mkfifo(fifo)
    result: list[BaseException] = []
    t = threading.Thread(target=lambda: _catch(result, fifo), daemon=True)
    t.start()
    t.join(HANG_GUARD_S)
    assert not t.is_alive() and isinstance(result[0], CaptureError)


def _catch(out: list[BaseException], path: Path) -> None:
    try:
        read_capture(path)
    except BaseException as exc:
        out.append(exc)


def test_random_byte_mutations_of_the_bundled_capture_never_raise_anything_unexpected(tmp_path: Path) -> None:
    """The mutation attack, kept: bytes of the bundled capture changed at random; reading and
    replaying each either works (counting what it skipped) or ends in a CaptureError/SensorError."""
    import numpy as np
    from riftd.drivers.dk2.replay import ReplaySource

    from riftd.core.sensor import EndOfStream, SensorError

    data = paths.bundled_capture().read_bytes()
    rng = np.random.default_rng(15)
    path = tmp_path / "mutated.pcapng"
    for _ in range(40):
        m = bytearray(data)
        for _ in range(int(rng.integers(1, 8))):
            m[int(rng.integers(0, len(m)))] = int(rng.integers(0, 256))
        path.write_bytes(m)
        try:
            src = ReplaySource(path, speed=0)
            src.open()
            while True:
                src.read()
        except (EndOfStream, SensorError):
            pass  # CaptureError is a SensorError
