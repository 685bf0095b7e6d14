"""Pipeline with fakes: sample accounting, frame slots on the capture clock, determinism, no-render runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from riftd.daemon.config import Config
from riftd.daemon.frame_slots import frames_expected
from riftd.daemon.pipeline import Pipeline
from tests.support.daemon import FakeRenderer, Fakes, FakeSource, fake_tracker


def run(
    fakes: Fakes, config: Config, seconds: float = 1.0, renderer: bool = True, drop_every: int = 0
) -> tuple[Pipeline, FakeSource]:
    src = fakes["source"](seconds=seconds, drop_every=drop_every)
    p = Pipeline(
        src,
        config,
        renderer_factory=fakes["renderer"] if renderer else None,
        tracker_factory=fake_tracker,
        realtime=False,
    )
    p.start()
    assert p.wait(60), "pipeline did not finish"
    assert p.join(10)
    return p, src


def test_every_sample_reaches_the_tracker_and_slots_follow_the_capture_clock(
    fakes: Fakes, config: Config
) -> None:
    p, src = run(fakes, config, seconds=1.5)
    assert p.error is None
    n = len(src.all)
    assert p.status()["samples"] == n == p.samples_read
    assert p.continuity()["lost_in_pipeline"] == 0 and p.sample_gaps == 0
    duration = float(src.all["t_host_s"][-1] - src.all["t_host_s"][0])
    assert p.frames == frames_expected(duration, 75)
    recs = p.recent_records(10_000)
    # slot times are k/75 s apart on the capture's clock, whatever the wall clock did
    t = np.array([r.t for r in recs])
    assert np.allclose(np.diff(t), 1 / 75)
    # each frame saw exactly the samples that had arrived by its slot time
    for r in recs[:50]:
        arrived = int(np.sum(src.all["t_host_s"] <= r.t))
        assert r.samples == arrived
    assert all(0 <= r.prediction_s <= 0.1 for r in recs)
    assert [f["t"] for f in p.recent_frames(10_000)] == [r.t for r in recs]  # the API's view of them
    assert src.closed
    assert p.state() == "ended"


def test_two_replays_give_identical_frames(fakes: Fakes, config: Config) -> None:
    a, _ = run(fakes, config, seconds=1.0)
    b, _ = run(fakes, config, seconds=1.0)
    fa, fb = a.recent_frames(1000), b.recent_frames(1000)
    assert len(fa) == len(fb) > 10
    keys = ("index", "t", "q", "rays", "samples", "prediction_s")
    assert [{k: f[k] for k in keys} for f in fa] == [{k: f[k] for k in keys} for f in fb]
    # and the poses do change over the capture (a constant pose would make this vacuous)
    assert len({tuple(r.q) for r in a.recent_records(1000)}) > 10


def test_no_render_still_ticks_frames_with_zero_rays(fakes: Fakes, config: Config) -> None:
    p, _src = run(fakes, config, seconds=0.5, renderer=False)
    assert p.frames > 0
    last = p.last_record()
    assert last is not None and last.rendered is False and last.rays["primary"] == 0
    assert p.stats()["last_frame"] == last.to_json()
    fut = p.request_snapshot(Path("/nonexistent/x.png"))
    assert "rendering is off" in str(fut.exception(5))


def test_gaps_in_the_sample_counter_are_counted(fakes: Fakes, config: Config) -> None:
    p, _src = run(fakes, config, seconds=0.5, renderer=False, drop_every=100)
    # samples 99, 199, 299, 399 missing between neighbours (499 is the last, not a gap)
    assert p.sample_gaps == 4 and p.gap_samples == 4
    assert p.continuity()["lost_in_pipeline"] == 0


def test_rendered_frames_carry_the_renderers_counts_and_the_renderer_is_closed(
    fakes: Fakes, config: Config
) -> None:
    built: list[FakeRenderer] = []

    def factory(cfg: Config) -> FakeRenderer:
        r = fakes["renderer"](cfg)
        built.append(r)
        return r

    p = Pipeline(
        fakes["source"](seconds=0.5),
        config,
        renderer_factory=factory,
        tracker_factory=fake_tracker,
        realtime=False,
    )
    p.start()
    assert p.wait(60) and p.join(10)
    recs = p.recent_records(1000)
    assert recs and all(r.rendered and r.rays["primary"] >= 2000 for r in recs)
    assert p.rays_total == sum(r.rays_total for r in recs)
    assert len(built) == 1 and built[0].closed
