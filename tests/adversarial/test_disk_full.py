"""A full disk, simulated without privileges: the child process runs under RLIMIT_FSIZE (a write past
it fails with EFBIG, as ENOSPC would). Each output says what failed, exits non-zero, and leaves no
partial file where one would mislead."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import HANG_GUARD_S, child_env, limit_child

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="RLIMIT_FSIZE semantics are Linux's here")


def _run(tmp_path: Path, args: list[str], fsize: int | None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "riftd", *args],
        capture_output=True,
        text=True,
        env=child_env(tmp_path),
        preexec_fn=limit_child(fsize=fsize),
        timeout=HANG_GUARD_S * 3,
    )


def test_trace_on_a_full_disk_fails_cleanly_and_leaves_no_half_file(tmp_path: Path) -> None:
    out = tmp_path / "trace.csv"
    r = _run(tmp_path, ["replay", "--speed", "0", "--trace", str(out)], fsize=64 * 1024)
    assert r.returncode != 0
    assert "--trace" in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert not out.exists()
    assert not list(tmp_path.glob(".trace.csv.*"))  # the temporary file is gone too
    assert "samples 10000" in r.stdout  # tracking went on to the end


def test_trace_still_written_when_there_is_room(tmp_path: Path) -> None:
    out = tmp_path / "trace.csv"
    r = _run(tmp_path, ["replay", "--speed", "0", "--trace", str(out)], fsize=None)
    assert r.returncode == 0, r.stderr[-2000:]
    assert len(out.read_text().splitlines()) == 10001


def test_snapshot_png_on_a_full_disk_is_an_error_and_no_truncated_file(tmp_path: Path) -> None:
    code = f"""
import numpy as np, sys
from pathlib import Path
from riftd.daemon.snapshots import write_png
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


def test_render_png_on_a_full_disk_exits_non_zero_and_leaves_no_file(tmp_path: Path) -> None:
    out = tmp_path / "frame.png"  # the spheres frame is ~240 kB as PNG, far past the limit
    r = _run(tmp_path, ["render", "--scene", "spheres", "--out", str(out)], fsize=16 * 1024)
    assert r.returncode != 0
    assert f"cannot write {out}" in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert not out.exists()
    assert not list(tmp_path.glob(".frame.png.*"))  # nor the temporary file


def test_render_png_on_a_full_disk_keeps_the_previous_image(tmp_path: Path) -> None:
    out = tmp_path / "frame.png"
    out.write_bytes(b"previous")
    r = _run(tmp_path, ["render", "--scene", "spheres", "--out", str(out)], fsize=16 * 1024)
    assert r.returncode != 0, r.stderr[-2000:]
    assert out.read_bytes() == b"previous"


def _publish(tmp_path: Path, fsize: int | None, md_size: int) -> subprocess.CompletedProcess[str]:
    """``bench serve``'s last step (riftd.cli.bench.serve.publish) in a child under the file-size limit; the
    load phase before it is what the benchmark measures and needs no disk."""
    code = f"""
import sys
from pathlib import Path
from riftd.cli.bench.serve import publish
report = {{"pose_ms": {{"p99": 0.5}}, "lost_samples": 0, "per_client": [[i, i * 0.001] for i in range(800)]}}
sys.exit(publish(report, "# bench serve\\n" + "x" * {md_size}, Path({str(tmp_path / "out")!r}), False))
"""
    return subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=child_env(tmp_path),
        preexec_fn=limit_child(fsize=fsize),
        timeout=HANG_GUARD_S,
    )


def test_bench_serve_results_on_a_full_disk_fail_clearly_and_keep_the_old_ones(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.json").write_text('{"old": true}')
    r = _publish(tmp_path, fsize=4 * 1024, md_size=100)  # results.json is ~20 kB
    assert r.returncode == 1
    assert f"cannot write {out / 'results.json'}" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert (out / "results.json").read_text() == '{"old": true}'
    assert not (out / "report.md").exists()
    assert sorted(p.name for p in out.iterdir()) == ["results.json"]  # no temporary file left


def test_bench_serve_report_md_on_a_full_disk_leaves_no_mismatched_pair(tmp_path: Path) -> None:
    r = _publish(tmp_path, fsize=64 * 1024, md_size=100_000)  # results.json fits, report.md does not
    out = tmp_path / "out"
    assert r.returncode == 1
    assert f"cannot write {out / 'report.md'}" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert list(out.iterdir()) == []


def test_bench_serve_results_written_when_there_is_room(tmp_path: Path) -> None:
    r = _publish(tmp_path, fsize=None, md_size=100)
    out = tmp_path / "out"
    assert r.returncode == 0, r.stderr
    assert '"p99": 0.5' in (out / "results.json").read_text()
    assert (out / "report.md").read_text().startswith("# bench serve")


def test_replay_out_on_a_full_disk_names_the_failure_and_leaves_no_partial_png(tmp_path: Path) -> None:
    """`replay --out` renders and writes PNGs on the writer thread: each failed write is logged and
    counted, no truncated or temporary file stays, tracking replays to the end, the exit says so."""
    out = tmp_path / "frames"
    r = _run(tmp_path, ["replay", "--speed", "0", "--frames", "2", "--out", str(out)], fsize=16 * 1024)
    assert r.returncode != 0, r.stderr[-2000:]
    assert "Traceback" not in r.stderr, r.stderr[-2000:]
    assert "riftd replay: --out:" in r.stderr and "png_write_errors" in r.stderr
    assert "samples 10000" in r.stdout and "lost in the pipeline 0" in r.stdout
    assert not list(out.iterdir())  # neither a truncated PNG nor a temporary file
