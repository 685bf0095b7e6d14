"""Hostile capture files: gzip bombs, files that are not files, odd pcapng timestamp resolutions.
Each gives a clear error naming the file (or a counted, named problem) with bounded memory."""

from __future__ import annotations

import gzip
import os
import subprocess
import sys
import threading

import pytest
from riftd.drivers.usbmon import CaptureError, read_capture
from riftd.drivers.usbmon.container import read_packets

from riftd import paths

from .conftest import HANG_GUARD_S, child_env, limit_child


def _bomb(path, members: int, member_mb: int = 16) -> None:
    """Concatenated gzip members of zeros: ``members * member_mb`` MB inflated from ~16 KB each."""
    one = gzip.compress(b"\0" * (member_mb << 20), compresslevel=9)
    with open(path, "wb") as f:
        for _ in range(members):
            f.write(one)


def test_gzip_bomb_stops_at_the_limit(tmp_path):
    bomb = tmp_path / "bomb.pcapng.gz"
    _bomb(bomb, members=8)  # 128 MB inflated
    with pytest.raises(ValueError, match="more than 16777216 bytes"):
        read_packets(bomb, max_bytes=16 << 20)


@pytest.mark.slow
def test_gzip_bomb_against_dump_under_a_memory_limit(tmp_path):
    """The default limit (1 GiB) holds with the process limited to 2 GiB of address space, for a
    bomb of 1.1 GiB inflated (1.2 MB on disk) that would need both."""
    bomb = tmp_path / "bomb.pcapng.gz"
    _bomb(bomb, members=72)
    r = subprocess.run(
        [sys.executable, "-m", "riftd", "dump", str(bomb), "--summary"],
        capture_output=True,
        text=True,
        env=child_env(tmp_path),
        preexec_fn=limit_child(as_bytes=2 << 30),
        timeout=HANG_GUARD_S * 3,
    )
    assert r.returncode == 2, r.stderr[-2000:]
    assert "bomb.pcapng.gz" in r.stderr and "more than" in r.stderr
    assert "Traceback" not in r.stderr and "MemoryError" not in r.stderr


def test_device_and_fifo_are_refused_without_blocking(tmp_path):
    with pytest.raises(CaptureError, match="character device"):
        read_capture("/dev/zero")
    fifo = tmp_path / "cap.fifo"
    os.mkfifo(fifo)
    with pytest.raises(CaptureError, match="FIFO"):
        read_capture(fifo)  # would block forever if it were opened


def test_stdin_is_read_when_asked_for_with_a_dash(tmp_path):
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
def test_odd_if_tsresol_is_named_not_a_traceback(tmp_path, value):
    data = paths.bundled_capture().read_bytes()
    cap = tmp_path / f"tsresol_{value:02x}.pcapng"
    cap.write_bytes(_with_tsresol(data, value))
    c = read_capture(cap)  # must not raise
    assert c.n_in > 0
    if value in (0x7F, 0x3F, 0xBF, 0xFF):  # beyond 10^-18 / 2^-62
        assert any("if_tsresol" in e for e in c.errors)


def test_truncated_and_garbage_captures_still_hold(tmp_path):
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


def test_capture_read_does_not_hang_on_a_fifo_in_a_thread(tmp_path):
    fifo = tmp_path / "f"
    os.mkfifo(fifo)
    result: list[BaseException] = []
    t = threading.Thread(target=lambda: _catch(result, fifo), daemon=True)
    t.start()
    t.join(HANG_GUARD_S)
    assert not t.is_alive() and isinstance(result[0], CaptureError)


def _catch(out: list[BaseException], path) -> None:
    try:
        read_capture(path)
    except BaseException as exc:
        out.append(exc)


def test_random_byte_mutations_of_the_bundled_capture_never_raise_anything_unexpected(tmp_path):
    """The mutation attack, kept: bytes of the bundled capture changed at random; reading and
    replaying each either works (counting what it skipped) or ends in a CaptureError/SensorError."""
    import numpy as np
    from riftd.drivers.base import EndOfStream, SensorError
    from riftd.drivers.dk2.replay import ReplaySource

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
