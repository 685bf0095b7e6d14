"""FrameID matching: the 8-bit id wraps, repeats, unknown ids, frames never shown, late frame records,
frames first seen after unreported vsyncs, and a FrameID stuck at one value."""

from __future__ import annotations

import numpy as np

from riftd.latency import FrameMatcher, PresentedFrame, ScanTiming


def test_a_frame_first_seen_after_unreported_vsyncs_is_counted_not_measured() -> None:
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


def test_matcher_wraps_repeats_and_unknown_ids() -> None:
    timing = ScanTiming()
    m = FrameMatcher(timing)
    # 600 frames at 75 Hz: the 8-bit id wraps twice; each shown 10 ms after its IMU sample.
    for k in range(600):
        m.add_frame(PresentedFrame(k, k / 75.0))
    vs = np.zeros(600 + 2, dtype=[("frame_count", "i8"), ("t_vsync_device_s", "f8"), ("frame_id", "u1")])
    rows: list[tuple[int, float, int]] = []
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


def test_matcher_counts_frames_never_shown_and_waits_for_late_records() -> None:
    m = FrameMatcher()
    vs_dtype = [("frame_count", "i8"), ("t_vsync_device_s", "f8"), ("frame_id", "u1")]
    m.add_frame(PresentedFrame(0, 0.000))
    m.add_frame(PresentedFrame(1, 0.001))  # replaced frame 0 before the vsync
    # The vsync of frame 2 arrives before frame 2's record (reader thread ahead of the render thread).
    assert len(m.add_vsyncs(np.array([(1, 0.010, 1), (2, 0.030, 2)], dtype=vs_dtype))) == 1
    assert m.counters.frames_not_shown == 1
    out = m.add_frame(PresentedFrame(2, 0.020))
    assert [int(r["index"]) for r in out] == [2]


def test_readpixel_off_gives_no_false_matches_and_bounded_memory() -> None:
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
