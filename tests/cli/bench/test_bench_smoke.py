"""`riftd bench shm` and `riftd bench serve --json` run end to end (small, rendering off) and report
what they promise; the figures themselves are for the benches, not for asserts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.realtime]


def _bench(tmp_path: Path, *args: str) -> dict[str, Any]:
    res = subprocess.run(
        [sys.executable, "-m", "riftd", "bench", *args, "--no-render", "--json"],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    report: dict[str, Any] = json.loads(res.stdout.strip().splitlines()[-1])  # the bench's JSON, read as is
    return report


def test_bench_shm_json(tmp_path: Path) -> None:
    r = _bench(tmp_path, "shm", "--readers", "2", "--seconds", "0.5")
    assert r["reads"] > 0 and r["torn_reads"] == 0 and r["readers"] == 2
    assert set(r["read_us"]) == {"p50", "p99"} and r["read_us"]["p50"] <= r["read_us"]["p99"]
    assert r["rendering"] is False and r["lost_samples"] == 0


def test_bench_serve_json(tmp_path: Path) -> None:
    r = _bench(tmp_path, "serve", "--clients", "2", "--subscribers", "1", "--seconds", "1", "--out", "rep")
    assert r["pose_requests"] > 0 and r["pose_errors"] == 0 and r["lost_samples"] == 0
    assert set(r["pose_ms"]) >= {"p50", "p99"} and set(r["server_ms"]) == {"p50", "p99"}
    assert r["rendering"] is False and len(r["subscriptions"]) == 1
    sub = r["subscriptions"][0]
    assert sub["requested_hz"] == 1000 and sub["shortfall_hz"] >= 0 and sub["delivered_hz"] > 0
    assert sub["out_of_order"] == 0 and sub["error"] is None
    assert r["load_process_cpu_s"] > 0 and (tmp_path / "rep" / "results.json").exists()
    # both timers ran for the whole window (500 Hz and 1 kHz for 1 s): the round trip's two waits
    for late in (r["server_loop_late_ms"], r["load_loop_late_ms"]):
        assert 0 <= late["p50"] <= late["p99"] < 1000
    assert r["load_priority"] == "default priority"


def test_bench_serve_background_runs_beside_cpu_bound_processes(tmp_path: Path) -> None:
    r = _bench(
        tmp_path,
        "serve",
        "--clients",
        "2",
        "--subscribers",
        "1",
        "--seconds",
        "1",
        "--background",
        "1",
        "--load-priority",
        "daemon",
    )
    bg = r["background"]
    assert bg["processes"] == 1 and len(bg["cpu_s"]) == 1 and bg["cpu_s"][0] > 0  # it really ran
    assert r["pose_requests"] > 0 and r["lost_samples"] == 0
    prio = r["priority"]
    assert isinstance(prio["reader"], str) and prio["reader"] and isinstance(prio["server"], str)
    assert "not requested" not in prio["server"]  # the bench asks as `riftd run` does
    # the load asked the way the server thread asked, with the same calls: the same answer
    assert r["load_priority"] == prio["server"]
