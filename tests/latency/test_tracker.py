"""The daemon-facing LatencyTracker: the stats object before and after data, and matches mapped again by
the settled clock fit (a reconnect keeps the old stream's figures)."""

from __future__ import annotations

import numpy as np

from riftd.latency import LatencyTracker, analyze
from riftd.sim.latency_headset import synthetic_run

from .helpers import num, obj


def test_tracker_stats_shape_before_and_after_data() -> None:
    t = LatencyTracker()
    s = t.stats()
    assert s["p50"] is None and s["matched"] == 0 and not obj(s["clock"])["ready"]
    run = synthetic_run(0.013, seconds=3.0)
    for f in run.frames[:50]:
        t.add_frame(f)
    t.feed_reports(run.reports[:800])
    s = t.stats()
    assert num(s["matched"]) > 0 and set(s) >= {"p50", "p95", "p99", "last", "stages", "counters", "clock"}
    idx = int(t.matches()["index"][0])
    assert num(obj(t.latency_of(idx))["imu_to_vsync_ms"]) > 0 and t.latency_of(10**6) is None


def test_matches_are_mapped_again_by_the_settled_clock_fit() -> None:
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
    assert live is not None and num(live["present_to_vsync_ms"]) > (delay + 1.5e-3) * 1e3
    # The stages that need no mapping are the same either way.
    raw = np.array(list(tracker._matches), dtype=m.dtype)
    np.testing.assert_array_equal(raw["imu_to_vsync_s"], m["imu_to_vsync_s"])
    # After a reconnect the old rows keep the settled figures whatever the new fit says.
    before = tracker.matches()["present_to_vsync_s"].copy()
    tracker.reset_stream()
    tracker.clock.update(np.array([100.0, 103.0]), np.array([50.0, 53.0]))
    np.testing.assert_array_equal(tracker.matches()["present_to_vsync_s"], before)
