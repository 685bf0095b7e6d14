"""The shared state's parts: the frame history (ring, counters, frame rate on an injected clock) and
the observers (a raising observer costs a log line, never the others or the pipeline)."""

from __future__ import annotations

import logging

import pytest

from riftd.core.contracts import FrameRecord, PoseSnapshot
from riftd.core.logs import RateLimitedLog
from riftd.daemon.config import Config
from riftd.daemon.state import FrameHistory, Observers, PipelineState
from tests.support.daemon import Fakes


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_frame_history_keeps_a_ring_and_counts_everything() -> None:
    clock = Clock()
    h = FrameHistory(ring_frames=3, clock=clock)
    assert h.last() is None and h.recent(5) == [] and h.fps() == 0.0
    for i in range(5):
        rec = FrameRecord(index=i, t=float(i))
        rec.rays["primary"], rec.rays["shadow"] = 10, 1
        h.add(rec)
        clock.t += 0.02  # 50 Hz on the injected clock
    assert h.count == 5 and h.rays_total == 55
    assert [r.index for r in h.recent(5)] == [2, 3, 4] and [r.index for r in h.recent(1)] == [4]
    assert h.recent(0) == [] and h.last() is not None and h.last() is h.recent(1)[0]
    assert h.fps() == pytest.approx(50.0)


def test_a_raising_observer_is_logged_and_the_others_still_hear(caplog: pytest.LogCaptureFixture) -> None:
    obs = Observers(RateLimitedLog(logging.getLogger("riftd.daemon.pipeline")))
    heard: list[str] = []

    class Bad:
        def on_pose(self, pose: PoseSnapshot) -> None:
            raise ValueError("boom")

    class Good:
        def on_pose(self, pose: PoseSnapshot) -> None:
            heard.append("pose")

        def on_frame(self, record: FrameRecord) -> None:
            heard.append("frame")

    obs.add(Bad())
    obs.add(Good())
    obs.add(object())  # implements nothing: called for nothing
    assert len(obs.on_pose) == 2 and len(obs.on_frame) == 1 and not obs.on_batch and not obs.close
    pose = PoseSnapshot(0.0, 0.0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, "connected")
    with caplog.at_level(logging.ERROR, logger="riftd.daemon.pipeline"):
        obs.pose(pose)
        obs.frame(FrameRecord(index=0, t=0.0))
    assert heard == ["pose", "frame"]
    assert any("on_pose raised" in r.getMessage() for r in caplog.records)


def test_frame_indices_only_grow_across_free_running_and_back(fakes: Fakes, config: Config) -> None:
    """Slots 0..2304 latched (most skipped by a slow renderer: 57 frames made), then fps "max": the
    free-running frames go on from 2305, not from the frame count; back at 75 Hz the slots go on after
    them, and the index the reader resumes at is reserved against a free-running frame made meanwhile."""
    s = PipelineState(fakes["source"](seconds=0.1), config, realtime=True, clock=Clock())
    for _ in range(57):
        s.frames.add(FrameRecord(index=0, t=0.0))
    s.index_used(2304)
    assert [s.claim_index() for _ in range(3)] == [2305, 2306, 2307]
    k = s.resume_index(2305)  # the reader's own next slot number lags behind the free-running frames
    assert k == 2308 and s.claim_index() == 2309


def test_a_rendered_frame_is_counted_apart_from_a_ticked_or_unrendered_one() -> None:
    h = FrameHistory(ring_frames=4, clock=Clock())
    h.add(FrameRecord(index=0, t=0.0, rendered=True))
    h.add(FrameRecord(index=1, t=0.1, rendered=False))
    assert h.count == 2 and h.rendered == 1
