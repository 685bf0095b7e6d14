"""Offline analysis (``analyze``, ``riftd replay --latency-report``) and the latency benchmark: injected
scan-out delays recovered within 1 ms, reports from a recorded run, errors that name the file."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from riftd.cli.bench import latency as bench
from riftd.core.errors import UserError
from riftd.latency import FrameLogWriter, ScanTiming, analyze, frame_log_path, report
from riftd.sim.latency_headset import synthetic_run, truth_present_to_vsync, write_run_capture

from .helpers import num, obj


@pytest.mark.parametrize("delay_ms", [5.0, 13.0, 30.0])
def test_injected_scan_out_delay_is_recovered_within_1ms(delay_ms: float) -> None:
    """Drifting device clock, one-sided transport jitter with spikes and stalls, 8-bit wrap, repeats."""
    run = synthetic_run(delay_ms * 1e-3, seconds=12.0, seed=int(delay_ms))
    tracker = analyze(run.reports, run.frames)
    m = tracker.matches()
    truth = truth_present_to_vsync(run)
    # Every frame the panel showed is matched, and only those.
    assert sorted(int(i) for i in m["index"]) == sorted(truth)
    assert len(m) > 700  # > 256: the FrameID wrapped
    c = obj(tracker.stats()["counters"])
    # Repeats and never-shown frames are counted exactly as the panel made them.
    assert c["repeated_vsyncs"] == run.panel._vsync_frame.count(-1) > 5
    assert c["frames_not_shown"] == len(run.frames) - len(truth) > 5
    assert num(c["unmatched_vsyncs"]) <= 1  # the state reported before the first vsync of the run
    # present -> vsync goes through the clock estimate: the injected delay within 1 ms, every frame
    # after the estimator's first second.
    settled = m[m["t_vsync_device_s"] > 1.5]
    err = settled["present_to_vsync_s"] - delay_ms * 1e-3
    assert np.all(np.abs(err) < 1e-3), (err.min(), err.max())
    stats = tracker.stats()
    assert obj(obj(stats["stages"])["present_to_vsync_ms"])["p50"] == pytest.approx(delay_ms, abs=1.0)
    # IMU -> vsync needs no clock mapping: exact to the microsecond against the simulation's truth.
    by_index = {f.index: f for f in run.frames}
    exact = np.array([run.panel.shown[int(i)] - by_index[int(i)].t_imu_device_s for i in m["index"]])
    np.testing.assert_allclose(m["imu_to_vsync_s"], exact, atol=1e-9)
    assert stats["p50"] == pytest.approx(float(np.median(exact + ScanTiming().mid_scan_s)) * 1e3, abs=1e-6)
    # Pose read -> mid scan-out: the horizon the prediction needs; the simulation reads the pose 0.4-0.7 ms
    # after the sample arrives and presents 4-5 ms after the sample.
    pose_dev = {f.index: run.clock.device(f.t_pose_host_s) for f in run.frames}
    want = np.median(
        [run.panel.shown[int(i)] + ScanTiming().mid_scan_s - pose_dev[int(i)] for i in m["index"]]
    )
    assert stats["display_delay_hint_s"] == pytest.approx(float(want), abs=1e-3)


def test_latency_report_from_a_recorded_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`riftd replay CAPTURE --latency-report`: the capture's FrameID stream + the frame log beside it."""
    run = synthetic_run(0.013, seconds=6.0, seed=4)
    cap = tmp_path / "run.pcapng"
    write_run_capture(run, cap)  # the device clock wraps 2^32 us during the run
    assert frame_log_path(cap).exists()
    rc = report(cap, tmp_path / "out")
    assert rc == 0
    out = capsys.readouterr().out
    assert "motion-to-photon" in out and "present_to_vsync_ms" in out
    data = json.loads((tmp_path / "out" / "latency.json").read_text())
    truth = truth_present_to_vsync(run)
    assert data["stats"]["matched"] == len(truth)
    assert data["stats"]["stages"]["present_to_vsync_ms"]["p50"] == pytest.approx(13.0, abs=1.0)
    assert len(data["frames"]) == len(truth)
    png = tmp_path / "out" / "latency_hist.png"
    assert png.stat().st_size > 5000 and png.read_bytes()[:4] == b"\x89PNG"


def test_latency_report_errors_name_the_file(tmp_path: Path) -> None:
    cap = tmp_path / "run.pcapng"
    cap.write_bytes(b"")
    with pytest.raises(UserError, match=r"run\.frames\.jsonl"):
        report(cap)
    frame_log_path(cap).write_text('{"riftd_frame_log": 1}\n')
    with pytest.raises(UserError, match=r"run\.pcapng"):
        report(cap)


def test_latency_report_says_when_the_log_does_not_fit_the_capture(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = synthetic_run(0.013, seconds=3.0, seed=5)
    write_run_capture(run, tmp_path / "a.pcapng")
    other = synthetic_run(0.013, seconds=3.0, seed=6)
    for f in other.frames:  # a frame log of another run: its device times are 100 s off
        f.t_imu_device_s += 100.0
    with FrameLogWriter(frame_log_path(tmp_path / "a.pcapng")) as w:
        for f in other.frames:
            w.write(f)
    assert report(tmp_path / "a.pcapng") == 1
    assert "may not be from the same run" in capsys.readouterr().out


def test_bench_latency_synthetic_writes_its_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = argparse.ArgumentParser()
    bench.add_parser(p.add_subparsers())
    args = p.parse_args(
        ["latency", "--synthetic", "--seconds", "3", "--delays", "5,30", "--out", str(tmp_path)]
    )
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "target: every frame within 1 ms of the injected delay: met" in out
    rows = json.loads((tmp_path / "latency_bench.json").read_text())["rows"]
    assert [r["injected_ms"] for r in rows] == [5.0, 30.0]
    assert all(r["max_abs_error_ms"] < 1.0 for r in rows)
    assert (tmp_path / "latency_hist_30ms.png").exists()
