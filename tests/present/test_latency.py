"""Latency estimator: clock mapping, FrameID matching, injected scan-out delays recovered within 1 ms."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from riftd.core.sensor import REPORT_DTYPE
from riftd.latency import (
    ClockEstimator,
    FrameLogWriter,
    FrameMatcher,
    LatencyTracker,
    PresentedFrame,
    ScanTiming,
    VsyncExtractor,
    analyze,
    frame_log_path,
    read_frame_log,
)
from riftd.sim.latency_headset import DeviceClock, TransportJitter, synthetic_run, truth_present_to_vsync


def _pairs(clock: DeviceClock, seconds: float, jitter: TransportJitter, seed: int = 1):
    rng = np.random.default_rng(seed)
    t_dev = np.arange(0.0, seconds, 1e-3)
    return t_dev, jitter.delays(np.asarray(clock.host(t_dev)), rng)


def test_clock_estimator_tracks_skew_and_offset_through_one_sided_jitter():
    clock = DeviceClock(host0=5000.0, skew=120e-6)
    jitter = TransportJitter(min_s=100e-6, mean_s=500e-6, spike_p=0.05, spike_s=8e-3)
    t_dev, t_host = _pairs(clock, 30.0, jitter)
    est = ClockEstimator(window_s=20.0)
    for sl in np.array_split(np.arange(t_dev.size), 60):  # fed in batches, as the reader thread does
        est.update(t_dev[sl], t_host[sl])
    probe = np.linspace(15.0, 30.0, 50)
    err = np.asarray(est.to_host(probe)) - np.asarray(clock.host(probe))
    # Error = the fixed minimum transport delay (100 us) + a little: far below 1 ms.
    assert np.all(err > 0) and np.all(err < 250e-6), err
    # The host clock runs 1/(1+skew) per device second.
    assert est.as_dict()["skew_ppm"] == pytest.approx(-120.0, abs=5.0)
    back = np.asarray(est.to_device(est.to_host(probe)))
    np.testing.assert_allclose(back, probe, atol=1e-9)
    # Plain least squares through every pair would be biased by the mean delay (~0.6 ms late).
    a, b = np.polyfit(t_dev, t_host, 1)
    ls_err = a * probe + b - np.asarray(clock.host(probe))
    assert np.median(ls_err) > 2 * np.median(err)


def test_clock_estimator_follows_drifting_skew_and_rejects_stalls():
    clock = DeviceClock(host0=0.0, skew=60e-6, drift_per_s=-2e-6)  # skew changes by 120 ppm over 60 s
    jitter = TransportJitter(stall_every_s=1.0, stall_s=0.3)  # 30 % of reports delayed by a stall
    t_dev, t_host = _pairs(clock, 60.0, jitter, seed=3)
    est = ClockEstimator(window_s=10.0)
    worst = 0.0
    for start in range(0, t_dev.size, 500):
        est.update(t_dev[start : start + 500], t_host[start : start + 500])
        now = t_dev[min(start + 499, t_dev.size - 1)]
        if now > 5.0:
            worst = max(worst, abs(float(est.to_host(now)) - float(clock.host(now))))
    assert worst < 0.5e-3


def test_clock_estimator_edges():
    est = ClockEstimator()
    assert not est.ready and math.isnan(est.to_host(1.0)) and math.isnan(est.to_device(1.0))
    est.update([np.nan, 1.0, np.inf], [2.0, 3.0, 4.0])
    assert est.rejected_pairs == 2 and est.ready
    assert est.to_host(1.0) == pytest.approx(3.0)  # one pair: offset only
    with pytest.raises(ValueError):
        est.update([1.0, 2.0], [1.0])
    with pytest.raises(ValueError):
        ClockEstimator(window_s=0.1, bin_s=1.0)


def _reports(rows):
    r = np.zeros(len(rows), REPORT_DTYPE)
    for i, (t_host, count, t_v, fid) in enumerate(rows):
        r[i]["t_host_s"] = t_host
        r[i]["t_device_s"] = t_host
        r[i]["frame_count"] = count
        r[i]["frame_t_device_s"] = t_v
        r[i]["frame_id"] = fid
    return r


def test_vsync_extractor_uses_the_settled_frame_id_and_counts_backwards():
    ex = VsyncExtractor()
    out = ex.feed(
        _reports([(0.0, 1, 0.0, 9), (0.001, 1, 0.0, 10), (0.002, 2, 0.013, 10), (0.003, 1, 0.0, 3)])
    )
    assert list(out["frame_count"]) == [1] and list(out["frame_id"]) == [10]
    assert ex.backwards == 1
    out = ex.feed(_reports([(0.02, 5, 0.05, 11)]))
    assert list(out["frame_count"]) == [2] and ex.skipped_counts == 2
    bad = _reports([(0.03, 6, 0.06, 12)])
    bad["frame_t_device_s"] = np.nan
    assert len(ex.feed(bad)) == 0 and ex.non_finite == 1
    last = ex.flush()
    assert list(last["frame_count"]) == [5] and list(last["unreported_before"]) == [2]


def test_a_frame_first_seen_after_unreported_vsyncs_is_counted_not_measured():
    m = FrameMatcher()
    dt = [("frame_count", "i8"), ("t_vsync_device_s", "f8"), ("frame_id", "u1"), ("unreported_before", "i8")]
    for k in range(3):
        m.add_frame(PresentedFrame(k, k / 75))
    # Frame 1 may have started at vsync 2, which no report carried: seen first at vsync 3.
    out = m.add_vsyncs(
        np.array([(1, 0.01, 0, 0), (3, 0.01 + 2 / 75, 1, 1), (4, 0.01 + 3 / 75, 2, 0)], dtype=dt)
    )
    assert [int(r["index"]) for r in out] == [0, 2]
    assert m.counters.ambiguous_matches == 1 and m.counters.matched == 2


def test_matcher_wraps_repeats_and_unknown_ids():
    timing = ScanTiming()
    m = FrameMatcher(timing)
    # 600 frames at 75 Hz: the 8-bit id wraps twice; each shown 10 ms after its IMU sample.
    for k in range(600):
        m.add_frame(PresentedFrame(k, k / 75.0))
    vs = np.zeros(600 + 2, dtype=[("frame_count", "i8"), ("t_vsync_device_s", "f8"), ("frame_id", "u1")])
    rows = []
    for k in range(600):
        rows.append((len(rows) + 1, k / 75.0 + 0.010, k % 256))
        if k == 300:  # frame 300 stays on for one more vsync
            rows.append((len(rows) + 1, k / 75.0 + 0.010 + 1 / 150, k % 256))
        if k == 400:  # an id nobody drew
            rows.append((len(rows) + 1, k / 75.0 + 0.010 + 1 / 150, (k + 128) % 256))
    vs = np.array(rows, dtype=vs.dtype)
    out = m.add_vsyncs(vs)
    idx = [int(r["index"]) for r in out]
    assert idx == list(range(600))
    assert m.counters.repeated_vsyncs == 1 and m.counters.unmatched_vsyncs == 1
    shown = {int(r["index"]): int(r["vsyncs_shown"]) for r in out}
    assert shown[300] == 2 and shown[299] == 1
    lat = np.array([r["imu_to_vsync_s"] for r in out])
    np.testing.assert_allclose(lat, 0.010, atol=1e-9)
    mid = np.array([r["imu_to_midscan_s"] for r in out])
    np.testing.assert_allclose(mid, 0.010 + 27.3e-6 + 6.55e-3, atol=1e-9)


def test_matcher_counts_frames_never_shown_and_waits_for_late_records():
    m = FrameMatcher()
    vs_dtype = [("frame_count", "i8"), ("t_vsync_device_s", "f8"), ("frame_id", "u1")]
    m.add_frame(PresentedFrame(0, 0.000))
    m.add_frame(PresentedFrame(1, 0.001))  # replaced frame 0 before the vsync
    # The vsync of frame 2 arrives before frame 2's record (reader thread ahead of the render thread).
    assert len(m.add_vsyncs(np.array([(1, 0.010, 1), (2, 0.030, 2)], dtype=vs_dtype))) == 1
    assert m.counters.frames_not_shown == 1
    out = m.add_frame(PresentedFrame(2, 0.020))
    assert [int(r["index"]) for r in out] == [2]


@pytest.mark.parametrize("delay_ms", [5.0, 13.0, 30.0])
def test_injected_scan_out_delay_is_recovered_within_1ms(delay_ms):
    """Drifting device clock, one-sided transport jitter with spikes and stalls, 8-bit wrap, repeats."""
    run = synthetic_run(delay_ms * 1e-3, seconds=12.0, seed=int(delay_ms))
    tracker = analyze(run.reports, run.frames)
    m = tracker.matches()
    truth = truth_present_to_vsync(run)
    # Every frame the panel showed is matched, and only those.
    assert sorted(int(i) for i in m["index"]) == sorted(truth)
    assert len(m) > 700  # > 256: the FrameID wrapped
    c = tracker.stats()["counters"]
    # Repeats and never-shown frames are counted exactly as the panel made them.
    assert c["repeated_vsyncs"] == run.panel._vsync_frame.count(-1) > 5
    assert c["frames_not_shown"] == len(run.frames) - len(truth) > 5
    assert c["unmatched_vsyncs"] <= 1  # the state reported before the first vsync of the run
    # present -> vsync goes through the clock estimate: the injected delay within 1 ms, every frame
    # after the estimator's first second.
    settled = m[m["t_vsync_device_s"] > 1.5]
    err = settled["present_to_vsync_s"] - delay_ms * 1e-3
    assert np.all(np.abs(err) < 1e-3), (err.min(), err.max())
    stats = tracker.stats()
    assert stats["stages"]["present_to_vsync_ms"]["p50"] == pytest.approx(delay_ms, abs=1.0)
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


def test_tracker_stats_shape_before_and_after_data():
    t = LatencyTracker()
    s = t.stats()
    assert s["p50"] is None and s["matched"] == 0 and not s["clock"]["ready"]
    run = synthetic_run(0.013, seconds=3.0)
    for f in run.frames[:50]:
        t.add_frame(f)
    t.feed_reports(run.reports[:800])
    s = t.stats()
    assert s["matched"] > 0 and set(s) >= {"p50", "p95", "p99", "last", "stages", "counters", "clock"}
    idx = int(t.matches()["index"][0])
    assert t.latency_of(idx)["imu_to_vsync_ms"] > 0 and t.latency_of(10**6) is None


def test_frame_log_round_trip_and_bad_lines(tmp_path):
    assert frame_log_path("/x/run.pcapng").name == "run.frames.jsonl"
    assert frame_log_path("/x/run.pcapng.gz").name == "run.frames.jsonl"
    path = tmp_path / "run.frames.jsonl"
    with FrameLogWriter(path, {"display": "test"}) as w:
        w.write(PresentedFrame(0, 0.5, 1.0, 1.1, 1.2))
        w.write(PresentedFrame(1, 0.6, math.nan, math.nan, math.nan, presented=False))
    with path.open("a") as f:
        f.write("{not json\n")
        f.write(json.dumps({"index": 1, "t_imu_device_s": 0.7}) + "\n")  # index not increasing
        f.write(json.dumps({"index": 2, "t_imu_device_s": 0.8}) + "\n")
    frames, problems = read_frame_log(path)
    assert [f.index for f in frames] == [0, 1, 2]
    assert (
        frames[0].t_present_host_s == 1.2 and math.isnan(frames[1].t_pose_host_s) and not frames[1].presented
    )
    assert problems["bad_lines"] == 2
    assert ":4:" in problems["bad_line_examples"][0] and ":5:" in problems["bad_line_examples"][1]
    from riftd.latency import FrameLogError

    (tmp_path / "bad.jsonl").write_text('{"something": 1}\n')
    with pytest.raises(FrameLogError, match=r"bad\.jsonl:1"):
        read_frame_log(tmp_path / "bad.jsonl")
    (tmp_path / "empty.jsonl").write_text("")
    with pytest.raises(FrameLogError, match="empty"):
        read_frame_log(tmp_path / "empty.jsonl")


def test_scan_timing_from_config(tmp_path):
    cfg = tmp_path / "dk2.toml"
    cfg.write_text("[panel]\nrefresh_hz = 90.0\nfirst_to_last_scanline_s = 0.012\n")
    t = ScanTiming.from_hmd_config(cfg)
    assert t.refresh_hz == 90.0 and t.scan_out_s == 0.012 and t.vsync_to_first_row_s == 27.3e-6
    assert ScanTiming.from_hmd_config() == ScanTiming()  # the bundled dk2.toml says what the doc says
    assert ScanTiming().column_time_s(1919) == pytest.approx(27.3e-6)
    assert ScanTiming().column_time_s(0) == pytest.approx(27.3e-6 + 13.1e-3)
    cfg.write_text("[panel]\nrefresh_hz = -1\n")
    with pytest.raises(ValueError, match=r"panel\.refresh_hz"):
        ScanTiming.from_hmd_config(cfg)
    cfg.write_text("[display\n")
    with pytest.raises(ValueError, match=r"dk2\.toml"):
        ScanTiming.from_hmd_config(cfg)


def test_latency_report_from_a_recorded_run(tmp_path, capsys):
    """`riftd replay CAPTURE --latency-report`: the capture's FrameID stream + the frame log beside it."""
    from riftd.latency import report
    from riftd.sim.latency_headset import write_run_capture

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


def test_latency_report_errors_name_the_file(tmp_path):
    from riftd.core.errors import UserError
    from riftd.latency import report

    cap = tmp_path / "run.pcapng"
    cap.write_bytes(b"")
    with pytest.raises(UserError, match=r"run\.frames\.jsonl"):
        report(cap)
    frame_log_path(cap).write_text('{"riftd_frame_log": 1}\n')
    with pytest.raises(UserError, match=r"run\.pcapng"):
        report(cap)


def test_readpixel_off_gives_no_false_matches_and_bounded_memory():
    """FrameID stuck at 0 (ReadPixel off, or another program drawing): at most the first frame with id 0
    matches; every later vsync is a repeat and the unmatched frames are pruned, not kept."""
    m = FrameMatcher(max_pending_frames=100_000)
    dt = [("frame_count", "i8"), ("t_vsync_device_s", "f8"), ("frame_id", "u1")]
    out = []
    for k in range(3000):  # 40 s at 75 Hz: frame ids wrap through 0 eleven times
        out += m.add_frame(PresentedFrame(k, k / 75))
        out += m.add_vsyncs(np.array([(k + 1, k / 75 + 0.02, 0)], dtype=dt))
    assert len(out) <= 1
    assert m.counters.repeated_vsyncs >= 2990
    assert len(m._frames) <= 80  # about max_age_s worth of frames, not 3000


def test_latency_report_says_when_the_log_does_not_fit_the_capture(tmp_path, capsys):
    from riftd.latency import report
    from riftd.sim.latency_headset import write_run_capture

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


def test_bench_latency_synthetic_writes_its_report(tmp_path, capsys):
    import argparse

    from riftd.cli.bench import latency as bench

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


def test_clock_estimator_restarts_after_a_device_clock_jump_but_not_for_a_stall():
    clock = DeviceClock(host0=0.0, skew=50e-6)
    t_dev, t_host = _pairs(clock, 10.0, TransportJitter(stall_every_s=0))
    est = ClockEstimator()
    est.update(t_dev[:5000], t_host[:5000])
    # A 0.6 s stall: every report of 2 bins arrives late, then the reader catches up. Not a jump.
    late = t_host[5000:5600].copy()
    late[:] = np.maximum(late, t_host[5600])
    est.update(t_dev[5000:5600], late)
    est.update(t_dev[5600:7000], t_host[5600:7000])
    assert est.jumps == 0
    assert abs(est.to_host(6.9) - clock.host(6.9)) < 0.5e-3
    # The device clock restarts at 0 (firmware reset) while the host goes on.
    est.update(t_dev[:3000], t_host[7000:10000])
    assert est.jumps == 1
    assert abs(est.to_host(t_dev[2900]) - t_host[7000 + 2900]) < 1e-3


def test_matches_are_mapped_again_by_the_settled_clock_fit():
    """The first 1.5 s of reports all waited 2 ms (a loaded reader): frames matched then were mapped by
    a fit 2 ms late. matches() measures them again by the fit the later, prompt reports gave; the
    live per-frame figure (latency_of) keeps what was known when the frame was matched; a reconnect
    keeps the old stream's best mapping, and the new stream's fit does not touch those frames."""
    delay = 0.013
    run = synthetic_run(delay, seconds=6.0, seed=3)
    reports = run.reports.copy()
    early = reports["t_host_s"] < reports["t_host_s"][0] + 1.5
    reports["t_host_s"][early] += 2e-3
    tracker = analyze(reports, run.frames)
    m = tracker.matches()
    first = m[m["t_vsync_device_s"] < m["t_vsync_device_s"][0] + 0.8]
    assert len(first) > 20
    err = first["present_to_vsync_s"] - delay
    assert np.all(np.abs(err) < 1e-3), (err.min(), err.max())
    live = tracker.latency_of(int(first["index"][0]))
    assert live is not None and live["present_to_vsync_ms"] > (delay + 1.5e-3) * 1e3
    # The stages that need no mapping are the same either way.
    raw = np.array(list(tracker._matches), dtype=m.dtype)
    np.testing.assert_array_equal(raw["imu_to_vsync_s"], m["imu_to_vsync_s"])
    # After a reconnect the old rows keep the settled figures whatever the new fit says.
    before = tracker.matches()["present_to_vsync_s"].copy()
    tracker.reset_stream()
    tracker.clock.update(np.array([100.0, 103.0]), np.array([50.0, 53.0]))
    np.testing.assert_array_equal(tracker.matches()["present_to_vsync_s"], before)
