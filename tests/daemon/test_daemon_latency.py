"""The whole daemon path, as `riftd run --display window --record FILE` wires it: Dk2Link on the fake
headset, the pipeline, the raycaster in its render process presenting into an Xvfb window, the FrameID
echo of the pixel that went out, latency in the frame records and in stats, ReadPixel restored at the
end, the frame log written, and `--latency-report` recomputing the same figures offline."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from riftd.cli.service import renderer_factory
from riftd.daemon.config import Config
from riftd.daemon.latency_stage import LatencyStage
from riftd.daemon.pipeline import Pipeline
from riftd.daemon.present import PresentStage
from riftd.sim.latency_headset import FakeHeadset

HANG_GUARD_S = 120.0


@pytest.mark.slow
@pytest.mark.gl
@pytest.mark.realtime
def test_daemon_measures_the_injected_delay(x_env: str, tmp_path: Path) -> None:
    from riftd.drivers.dk2.link import Dk2Link
    from riftd.drivers.usbmon import CaptureWriter

    from riftd.latency import frame_log_path, read_frame_log, report
    from riftd.sim.dk2 import FakeHidModule

    delay = 0.013
    headset = FakeHeadset(delay_s=delay)
    before = headset.features[13]
    link = Dk2Link(hid_module=FakeHidModule(headset))
    capture = tmp_path / "run.pcapng"
    offset = time.time() - time.monotonic()  # as `riftd run --record`: the capture shows wall-clock dates
    writer = CaptureWriter(capture, clock_offset_s=offset)
    link.record_to(writer)
    log_path = frame_log_path(capture)
    stage = PresentStage("window", link)
    latency = LatencyStage(
        link, display=stage.display, frame_log=log_path, frame_log_meta={"capture_clock_offset_s": offset}
    )
    stage.delivered_listeners.append(headset.delivered)  # the headset sees what the window showed
    assert latency.tracker is not None
    matches: list[int] = []
    six = threading.Event()

    def matched(row: NDArray[np.void]) -> None:  # after the stage's own listener set the record's latency
        matches.append(int(row["index"]))
        if len(matches) >= 6:
            six.set()

    latency.tracker.listeners.append(matched)
    config = Config.load(None, {"render.fps": 75})
    pipeline = Pipeline(
        link,
        config,
        renderer_factory=renderer_factory(True, stage.display),
        realtime=True,
        stages=(stage, latency),
    )
    pipeline.start()
    try:
        assert six.wait(HANG_GUARD_S), f"only {len(matches)} frames matched"
        stats: dict[str, Any] = pipeline.stats()
        records: list[dict[str, Any]] = pipeline.recent_frames(10_000)
    finally:
        pipeline.stop()
        pipeline.join(30)
        writer.close()
    assert pipeline.error is None, pipeline.error
    assert headset.features[13] == before  # ReadPixel restored before the link closed
    lat = stats["latency"]
    assert lat is not None and lat["matched"] >= 6, lat
    assert lat["stages"]["present_to_vsync_ms"]["p50"] == pytest.approx(delay * 1e3, abs=1.0)
    assert lat["p50"] > delay * 1e3 + 6.5  # + the render path + half the scan-out
    assert stats["display"]["presented"] >= 6
    shown = [r for r in records if r.get("presented")]
    assert shown and all(r["present_ms"] is not None and r["t_present"] > 0 for r in shown)
    assert all(r["first_pixel_green"] == r["index"] % 256 for r in shown)
    with_latency = [r for r in shown if r.get("latency")]
    assert with_latency, "no frame record got its latency"
    for r in with_latency:
        if r["latency"]["present_to_vsync_ms"] is not None and r["index"] > with_latency[0]["index"]:
            assert abs(r["latency"]["present_to_vsync_ms"] - delay * 1e3) < 1.0, r["latency"]
    frames, problems = read_frame_log(log_path)
    # every presented frame is in the log (the log may hold one more: presented after the snapshot above)
    assert {r["index"] for r in shown} <= {f.index for f in frames} and problems["bad_lines"] == 0
    # Offline, from the recording and its frame log: the same frames, the same figures.
    import json

    assert report(capture, tmp_path / "report") == 0
    offline = json.loads((tmp_path / "report" / "latency.json").read_text())
    live_idx = {r["index"] for r in with_latency}
    off_rows = {r["index"]: r for r in offline["frames"]}
    assert live_idx <= set(off_rows), (sorted(live_idx), sorted(off_rows))
    for r in with_latency:
        o = off_rows[r["index"]]
        assert o["imu_to_vsync_ms"] == pytest.approx(r["latency"]["imu_to_vsync_ms"], abs=1e-3)
        if r["latency"]["present_to_vsync_ms"] is not None:
            assert abs(o["present_to_vsync_ms"] - delay * 1e3) < 1.0


@pytest.mark.gl
def test_replay_with_a_window_presents_and_records_present_times(x_env: str) -> None:
    """`riftd replay CAPTURE --display window`: frames presented from the render process; replay never
    measures latency (its FrameIDs belong to the recorded run's frames)."""
    from riftd.drivers.dk2.replay import ReplaySource

    from riftd.core import paths

    source = ReplaySource(paths.bundled_capture(), speed=0.0)
    stage = PresentStage("window", source)
    pipeline = Pipeline(
        source,
        Config.load(None, {}),
        renderer_factory=renderer_factory(True, stage.display),
        realtime=False,
        max_frames=3,
        stages=(stage, LatencyStage(source, display=stage.display)),
    )
    pipeline.start()
    assert pipeline.wait(120)
    pipeline.stop()
    pipeline.join(30)
    assert pipeline.error is None, pipeline.error
    records: list[dict[str, Any]] = pipeline.recent_frames(10_000)
    assert len(records) == 3
    for r in records:
        assert r["presented"] is True and r["present_ms"] > 0 and r["t_present"] > 0
        assert isinstance(r["missed_vsync"], int) and r["latency"] is None
        assert r["first_pixel_green"] == r["index"] % 256 and r["dispatch_to_present_ms"] > 0
    stats: dict[str, Any] = pipeline.stats()
    assert stats["display"]["presented"] == 3 and stats["display"]["rotation"] == "none"
    assert stats["latency"] is None


def test_replay_latency_report_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`riftd replay run.pcapng --latency-report --out DIR`."""
    import json

    from riftd.cli.main import main
    from riftd.sim.latency_headset import synthetic_run, write_run_capture

    run = synthetic_run(0.030, seconds=4.0, seed=9)
    write_run_capture(run, tmp_path / "run.pcapng")
    assert (
        main(["replay", str(tmp_path / "run.pcapng"), "--latency-report", "--out", str(tmp_path / "rep")])
        == 0
    )
    assert "motion-to-photon" in capsys.readouterr().out
    data = json.loads((tmp_path / "rep" / "latency.json").read_text())
    assert data["stats"]["stages"]["present_to_vsync_ms"]["p50"] == pytest.approx(30.0, abs=1.0)
    assert (tmp_path / "rep" / "latency_hist.png").exists()
    assert main(["replay", str(tmp_path / "missing.pcapng"), "--latency-report"]) == 2


@pytest.mark.slow
@pytest.mark.gl
@pytest.mark.realtime
def test_bench_latency_measures_through_the_daemons_own_path(x_env: str) -> None:
    """`riftd bench latency` (window mode) runs the daemon's path per delay: its row holds the
    injected delay measured through the render process's window, and every report the headset dropped
    (a loaded machine can keep the reader off the CPU for longer than hidraw's 64 reports) is counted."""
    from riftd.cli.bench import latency as bench

    tracker, extra = bench._daemon_run(0.009, seconds=2.0, min_matched=3)
    row = bench._row(9.0, tracker, extra)
    assert row["mode"] == "daemon" and row["matched"] >= 3
    assert row["present_to_vsync_p50_ms"] == pytest.approx(9.0, abs=1.0)
    assert row["max_abs_error_ms"] is not None and row["max_abs_error_ms"] < 1.0
    assert extra["run_samples_lost"] == extra["run_reports_dropped"], extra
    assert row["samples_lost"] >= 0 and row["reports_dropped"] >= 0
    assert row["frames_presented"] >= row["matched"] and row["fps"] > 0
