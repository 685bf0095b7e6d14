"""`make demo` runs `python -m riftd.cli.demo`: a short run must produce the report a newcomer reads."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image


@pytest.mark.realtime
def test_demo_writes_frames_ray_table_and_stats(tmp_path: Path) -> None:
    out = tmp_path / "report"
    res = subprocess.run(
        [sys.executable, "-m", "riftd.cli.demo", "--seconds", "2", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert f"report written to {out}" in res.stdout
    stats = json.loads((out / "stats.json").read_text())
    # The capture loops in real time from when the renderer is ready (a replay that renders starts its
    # clock then), none lost between reader and tracker; then three phases, one per sampling mode,
    # each with its governor.
    assert stats["status"]["samples"] >= 1900
    assert stats["continuity"]["lost_in_pipeline"] == 0
    assert [p["mode"] for p in stats["phases"]] == ["adaptive", "full", "conventional"]
    assert sum(p["frames"] for p in stats["phases"]) >= 1
    assert all(p["governor"] is None or p["governor"]["budget_ms"] == 80.0 for p in stats["phases"])
    assert stats["first_pose_s"] is not None and stats["first_frame_s"] >= stats["first_pose_s"]
    assert "Traceback" not in res.stderr
    assert stats["stats"]["frames"] >= 1 and stats["stats"]["rays_total"] > 0
    report = (out / "report.md").read_text()
    assert "## Ray table" in report and "samples lost in the pipeline | 0" in report
    assert "| renderer ready / first frame | ready " in report and "s after ready |" in report
    pngs = sorted((out / "frames").glob("*.png"))
    assert pngs, "no frame PNGs"
    img = Image.open(pngs[0])
    assert img.size == (1920, 1080)
    # Both eyes rendered: neither half of the frame is a flat fill.
    px = img.convert("L")
    left, right = px.crop((0, 0, 960, 1080)), px.crop((960, 0, 1920, 1080))
    assert left.getextrema()[0] != left.getextrema()[1] and right.getextrema()[0] != right.getextrema()[1]
