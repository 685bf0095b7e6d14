"""Pipeline with fakes: sample accounting, frame slots on the capture clock, determinism, snapshots."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from riftd.daemon.pipeline import Pipeline, frames_expected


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


class _Once:
    """An observer that makes a config change from the reader thread once the fused device time
    reaches ``t``: a point fixed by the capture, not by how fast this machine runs."""

    def __init__(self, pipeline, t, params):
        self.pipeline, self.t, self.params = pipeline, t, params
        self.change = None
        self.fed_at = None
        self.t_host_at = None

    def on_pose(self, pose):
        if self.change is None and pose.t_device_s >= self.t:
            self.fed_at = self.pipeline.samples_fed
            self.t_host_at = pose.t
            self.change = self.pipeline.change_config(self.params)


class _ModeRenderer:
    """The fake renderer, remembering which mode rendered which frame."""

    def __init__(self, fakes, config, log):
        self._inner, self._log = fakes["renderer"](config), log

    def render(self, q, eye_positions=None, gaze=None, index=0):
        self._log[index] = self._inner.mode
        return self._inner.render(q, eye_positions, gaze, index)

    def __getattr__(self, name):
        return getattr(self._inner, name)


def test_runtime_config_applies_from_the_next_frame(fakes, config, tmp_path):
    """Every setting of a change (render mode and frame rate) takes effect at one slot, the first
    latched after the change; ``first_frame`` names it, and every frame before it used the old ones."""
    rendered_mode: dict[int, str] = {}
    p = Pipeline(
        fakes["source"](seconds=2.0),
        config,
        renderer_factory=lambda c: _ModeRenderer(fakes, c, rendered_mode),
        tracker_factory=lambda c, d: fakes["tracker"](),
        realtime=False,
    )
    once = _Once(p, 0.7, {"render.mode": "full", "render.fps": 30})
    p.add_observer(once)
    p.start()
    assert p.wait(60), "pipeline did not finish"
    assert p.join(10)
    assert p.error is None and once.change is not None
    first = once.change.first_frame.result(0)
    recs = p.recent_records(10_000)
    assert [r.index for r in recs] == list(range(len(recs)))  # speed 0: every slot rendered
    before, after = recs[:first], recs[first:]
    assert len(before) > 10 and len(after) > 10
    # the first frame with the new settings is the first slot latched after the change
    assert before[-1].samples <= once.fed_at <= after[0].samples
    assert {r.mode for r in before} == {"adaptive"} and {r.mode for r in after} == {"full"}
    assert all(rendered_mode[r.index] == r.mode for r in recs)  # the renderer saw what the record says
    # slots 1/75 s apart up to and including the first new one (its interval was scheduled at 75 Hz),
    # 1/30 s from there on
    t = np.array([r.t for r in recs])
    assert np.allclose(np.diff(t[: first + 1]), 1 / 75) and np.allclose(np.diff(t[first:]), 1 / 30)
    fut = p.request_snapshot(tmp_path / "snap.png")  # after the run: the last frame, written at once
    assert fut.result(10) == str(tmp_path / "snap.png")
    from PIL import Image

    assert Image.open(tmp_path / "snap.png").size == (96, 54)


def test_a_change_before_any_frame_and_a_rejected_one(fakes, config):
    p = Pipeline(fakes["source"](seconds=0.3), config, tracker_factory=lambda c, d: fakes["tracker"]())
    early = p.change_config({"render.chroma": "off"})
    from riftd.daemon.config import ConfigError

    with pytest.raises(ConfigError, match=r"render\.chroma"):
        p.change_config({"render.chroma": "blue"})
    p.start()
    assert p.wait(60) and p.join(10)
    assert early.first_frame.result(0) == 0
    assert {r.chroma for r in p.recent_records(1000)} == {"off"}


def test_loss_between_source_and_tracker_is_detected(fakes):
    """The accounting the bench relies on: a sample that the source delivered but the tracker
    never saw shows up as lost, even where the source itself had no gap."""
    from riftd.core.sensor import REPORT_DTYPE, SampleBatch
    from riftd.daemon.accounting import SampleAccounting

    src = fakes["source"](seconds=0.1)
    acc = SampleAccounting()
    batch = SampleBatch(src.all[:50], np.zeros(0, REPORT_DTYPE))
    acc.delivered(batch)
    acc.consumed(SampleBatch(src.all[:20], batch.reports))
    acc.consumed(SampleBatch(src.all[21:50], batch.reports))  # sample 20 went missing inside the pipeline
    c = acc.continuity(reader_done=True)
    assert c["sample_gaps"] == 0 and c["lost_in_pipeline"] >= 1
    assert c["samples_read"] == 50 and c["samples_fed"] == 49 and c["in_flight"] == 1


def test_fps_max_and_back_restarts_slots_from_the_present(fakes, config):
    """Free-running and back: slot times never go back, and the 75 Hz slots restart at the reader's
    position, not where they stopped (no burst of stale slots)."""
    p = Pipeline(
        fakes["source"](seconds=2.0),
        config,
        renderer_factory=fakes["renderer"],
        tracker_factory=lambda c, d: fakes["tracker"](),
        realtime=False,
    )
    to_max = _Once(p, 0.5, {"render.fps": "max"})
    back = _Once(p, 1.0, {"render.fps": 75})
    p.add_observer(to_max)
    p.add_observer(back)
    p.start()
    assert p.wait(60) and p.join(10)
    assert p.error is None
    recs = p.recent_records(10_000)
    t = [r.t for r in recs]
    assert all(b >= a - 1e-9 for a, b in itertools.pairwise(t))
    first_back = back.change.first_frame.result(0)
    rec = next(r for r in recs if r.index == first_back and r.t >= back.t_host_at)
    after = [r.t for r in recs[recs.index(rec) :]]
    assert len(after) > 10 and np.allclose(np.diff(after), 1 / 75)
    assert p.skipped_frames == 0  # speed 0 renders every slot


def test_slot_clock_changes_rate_at_a_slot_and_does_not_drift():
    from riftd.daemon.frame_slots import SlotClock

    c = SlotClock()
    c.start(100.0, 0, 75)
    assert c.time(1_000_000, 75) == 100.0 + 1_000_000 / 75  # from the base, not summed periods
    assert c.time(10, 75) == 100.0 + 10 / 75
    # slot 10 keeps its place (its interval was scheduled at 75 Hz); 30 Hz from there on
    assert c.time(10, 30) == 100.0 + 10 / 75
    assert c.time(13, 30) == pytest.approx(100.0 + 10 / 75 + 3 / 30, abs=1e-12)
    c.reset()
    assert not c.started
    with pytest.raises(RuntimeError):
        c.time(0, 75)


def _latch(i):
    from riftd.daemon.frame_slots import Latch

    return Latch(i, float(i), np.array([1.0, 0, 0, 0]), 0.0, 0.0, 0, 0.0, 0.0, None, 0)


def test_latch_queue_catch_up_overflow_and_end():
    from riftd.daemon.frame_slots import LatchQueue

    overflows = []
    q = LatchQueue(on_overflow=lambda: overflows.append(1), max_pending=3)
    for i in range(5):
        q.put(_latch(i))
    assert q.dropped == 2 and len(overflows) == 2  # the two oldest went, counted
    assert q.take(catch_up=False, interrupt=lambda: False).index == 2
    assert q.take(catch_up=True, interrupt=lambda: False).index == 4 and q.skipped == 1
    assert q.take(catch_up=False, interrupt=lambda: True, timeout=0.01) is None  # e.g. a snapshot to serve
    q.close()
    assert q.take(catch_up=False, interrupt=lambda: False) is None and q.drained()


def test_status_says_starting_while_the_renderer_starts_and_samples_flow_meanwhile(fakes, config):
    import threading
    import time

    from riftd.daemon.pipeline import STARTING

    gate = threading.Event()

    def slow_renderer(cfg):  # a renderer whose start (GL context, shaders) takes as long as the test says
        assert gate.wait(30), "test never released the renderer"
        return fakes["renderer"](cfg)

    src = fakes["source"](seconds=30.0, speed=1.0)
    p = Pipeline(
        src,
        config,
        renderer_factory=slow_renderer,
        tracker_factory=lambda c, d: fakes["tracker"](),
        realtime=True,
    )
    p.start()
    try:
        deadline = time.monotonic() + 30
        while p.status()["samples"] == 0 or p.pose_snapshot is None:  # bounded wait (hang guard)
            assert time.monotonic() < deadline, "no samples while the renderer starts"
            time.sleep(0.01)
        st = p.status()
        assert st["state"] == STARTING and "renderer is starting" in st["state_reason"]
        assert p.pose(None) is not None and p.frames == 0
        gate.set()
        while p.frames == 0:
            assert time.monotonic() < deadline, "no frame after the renderer started"
            time.sleep(0.01)
        st = p.status()
        assert st["state"] == "connected" and st["state_reason"] is None
    finally:
        gate.set()
        p.stop()
        assert p.join(10)
