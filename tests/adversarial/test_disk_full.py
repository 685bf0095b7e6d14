"""A full disk, simulated without privileges: the child process runs under RLIMIT_FSIZE (a write past
it fails with EFBIG, as ENOSPC would). Each output says what failed, exits non-zero, and leaves no
partial file where one would mislead."""

from __future__ import annotations

import subprocess
import sys

import pytest

from .conftest import HANG_GUARD_S, child_env, limit_child

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="RLIMIT_FSIZE semantics are Linux's here")


def _run(tmp_path, args, fsize):
    return subprocess.run(
        [sys.executable, "-m", "riftd", *args],
        capture_output=True,
        text=True,
        env=child_env(tmp_path),
        preexec_fn=limit_child(fsize=fsize),
        timeout=HANG_GUARD_S * 3,
    )


def test_trace_on_a_full_disk_fails_cleanly_and_leaves_no_half_file(tmp_path):
    out = tmp_path / "trace.csv"
    r = _run(tmp_path, ["replay", "--speed", "0", "--trace", str(out)], fsize=64 * 1024)
    assert r.returncode != 0
    assert "--trace" in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert not out.exists()
    assert not list(tmp_path.glob(".trace.csv.*"))  # the temporary file is gone too
    assert "samples 10000" in r.stdout  # tracking went on to the end


def test_trace_still_written_when_there_is_room(tmp_path):
    out = tmp_path / "trace.csv"
    r = _run(tmp_path, ["replay", "--speed", "0", "--trace", str(out)], fsize=None)
    assert r.returncode == 0, r.stderr[-2000:]
    assert len(out.read_text().splitlines()) == 10001


def test_snapshot_png_on_a_full_disk_is_an_error_and_no_truncated_file(tmp_path):
    code = f"""
import numpy as np, sys
from pathlib import Path
from riftd.snapshots import write_png
img = np.random.default_rng(0).integers(0, 255, (400, 400, 3), dtype=np.uint8)
err = write_png(img, Path({str(tmp_path / "snap.png")!r}), None)
print("ERR", err)
sys.exit(0 if err else 3)
"""
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=child_env(tmp_path),
        preexec_fn=limit_child(fsize=16 * 1024),
        timeout=HANG_GUARD_S,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "snap.png" in r.stdout
    assert not (tmp_path / "snap.png").exists()
