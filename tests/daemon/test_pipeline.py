"""Pipeline with fakes: sample accounting, frame slots on the capture clock, determinism, snapshots."""

from __future__ import annotations

import itertools
import math

import numpy as np

from riftd.pipeline import Pipeline, frames_expected


def run(fakes, config, seconds=1.0, renderer=True, **kw):
    src = fakes["source"](seconds=seconds, **kw)
    p = Pipeline(
        src,
        config,
        renderer_factory=fakes["renderer"] if renderer else None,
        tracker_factory=lambda c, d: fakes["tracker"](),
        realtime=False,
    )
    p.start()
    assert p.wait(60), "pipeline did not finish"
    assert p.join(10)
    return p, src


def test_every_sample_reaches_the_tracker_and_slots_follow_the_capture_clock(fakes, config):
    p, src = run(fakes, config, seconds=1.5)
    assert p.error is None
    n = len(src.all)
    assert p.status()["samples"] == n == p.samples_read
    assert p.continuity()["lost_in_pipeline"] == 0 and p.sample_gaps == 0
    duration = src.all["t_host_s"][-1] - src.all["t_host_s"][0]
    assert p.frames == frames_expected(duration, 75)
    recs = p.recent_frames(10_000)
    # slot times are k/75 s apart on the capture's clock, whatever the wall clock did
    t = np.array([r["t"] for r in recs])
    assert np.allclose(np.diff(t), 1 / 75)
    # each frame saw exactly the samples that had arrived by its slot time
    for r in recs[:50]:
        arrived = int(np.sum(src.all["t_host_s"] <= r["t"]))
        assert r["samples"] == arrived
    assert all(0 <= r["prediction_s"] <= 0.1 for r in recs)
    assert src.closed
    assert p.state() == "ended"


def test_two_replays_give_identical_frames(fakes, config):
    a, _ = run(fakes, config, seconds=1.0)
    b, _ = run(fakes, config, seconds=1.0)
    fa, fb = a.recent_frames(1000), b.recent_frames(1000)
    assert len(fa) == len(fb) > 10
    keys = ("index", "t", "q", "rays", "samples", "prediction_s")
    assert [{k: f[k] for k in keys} for f in fa] == [{k: f[k] for k in keys} for f in fb]
    # and the poses do change over the capture (a constant pose would make this vacuous)
    assert len({tuple(f["q"]) for f in fa}) > 10


def test_no_render_still_ticks_frames_with_zero_rays(fakes, config):
    p, _src = run(fakes, config, seconds=0.5, renderer=False)
    assert p.frames > 0
    last = p.stats()["last_frame"]
    assert last["rendered"] is False and last["rays"]["primary"] == 0
    fut = p.request_snapshot(p.source and __import__("pathlib").Path("/nonexistent/x.png"))
    assert "rendering is off" in str(fut.exception(5))


def test_gaps_in_the_sample_counter_are_counted(fakes, config):
    p, _src = run(fakes, config, seconds=0.5, renderer=False, drop_every=100)
    # samples 99, 199, 299, 399 missing between neighbours (499 is the last, not a gap)
    assert p.sample_gaps == 4 and p.gap_samples == 4
    assert p.continuity()["lost_in_pipeline"] == 0


def test_runtime_config_applies_from_the_next_frame(fakes, config, tmp_path):
    src = fakes["source"](seconds=2.0, speed=1.0)
    p = Pipeline(
        src,
        config,
        renderer_factory=fakes["renderer"],
        tracker_factory=lambda c, d: fakes["tracker"](),
        realtime=True,
    )
    p.start()
    try:
        while p.frames < 3:
            assert not p.wait(0.02)
        p.set_config({"render.mode": "full", "render.fps": 30})
        applied_from = p.frames
        while p.frames < applied_from + 5 and not p.finished:
            p.wait(0.02)
        fut = p.request_snapshot(tmp_path / "snap.png")
        assert fut.result(10) == str(tmp_path / "snap.png")
    finally:
        p.stop()
        p.join(10)
    recs = p.recent_frames(1000)
    later = [r for r in recs if r["index"] > recs[0]["index"] and r["mode"] == "full"]
    assert later, "mode change never reached the frame records"
    # after the change, slots are 1/30 s apart
    t = [r["t"] for r in recs if r["mode"] == "full"]
    steps = np.diff(t)
    assert len(steps) and all(
        math.isclose(s % (1 / 30), 0, abs_tol=1e-6) or math.isclose(s % (1 / 30), 1 / 30, abs_tol=1e-6)
        for s in steps
    )
    from PIL import Image

    assert Image.open(tmp_path / "snap.png").size == (96, 54)


def test_loss_between_source_and_tracker_is_detected(fakes, config):
    """The accounting the bench relies on: a sample that the source delivered but the tracker
    never saw shows up as lost, even where the source itself had no gap."""
    from riftd.drivers.base import REPORT_DTYPE, SampleBatch

    src = fakes["source"](seconds=0.1)
    p = Pipeline(src, config, tracker_factory=lambda c, d: fakes["tracker"]())
    p._tracker = fakes["tracker"]()
    batch = SampleBatch(src.all[:50], np.zeros(0, REPORT_DTYPE))
    p._account(batch)
    p._fed(SampleBatch(src.all[:20], batch.reports))
    p._fed(SampleBatch(src.all[21:50], batch.reports))  # sample 20 went missing inside the pipeline
    c = p.continuity()
    assert c["sample_gaps"] == 0 and c["lost_in_pipeline"] >= 1


def test_fps_max_and_back_restarts_slots_from_the_present(fakes, config):
    src = fakes["source"](seconds=3.0, speed=1.0)
    p = Pipeline(
        src,
        config,
        renderer_factory=fakes["renderer"],
        tracker_factory=lambda c, d: fakes["tracker"](),
        realtime=True,
    )
    p.start()
    try:
        while p.frames < 3:
            assert not p.wait(0.01)
        p.set_config({"render.fps": "max"})
        n = p.frames
        while p.frames < n + 20:
            assert not p.wait(0.01), "frames stopped after switching to fps max"
        p.set_config({"render.fps": 75})
        n = p.frames
        while p.frames < n + 5 and not p.finished:
            p.wait(0.01)
    finally:
        p.stop()
        p.join(10)
    recs = p.recent_frames(10_000)
    latched = [r for r in recs if r["index"] >= 0]
    # slot times never go back, and after "max" the 75 Hz slots start at the reader's position,
    # not where they stopped (no burst of stale slots)
    t = [r["t"] for r in latched]
    assert all(b >= a - 1e-9 for a, b in itertools.pairwise(t))
    assert p.skipped_frames < 75
