"""The frame loop's stages and outputs: stages fill in records in order, are told when the source
opens, add to ``stats`` and are closed as observers; ``--frames`` stops the run; ``--out`` writes PNGs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from riftd.core.contracts import (
    EyePositions,
    FrameRecord,
    Gaze,
    JsonObject,
    PresentReport,
    RenderResult,
    RenderStats,
    empty_rays,
)
from riftd.daemon.config import Config
from riftd.daemon.pipeline import Pipeline
from tests.support.daemon import FakeRenderer, Fakes, fake_tracker


class Stage:
    """A frame stage that stamps its name into ``frame_id`` (the first one) or checks it (the second)."""

    def __init__(self, name: str, log: list[str]) -> None:
        self.name, self.log = name, log
        self.rendered = 0

    def on_open(self) -> None:
        self.log.append(f"{self.name}: open")

    def on_rendered(self, record: FrameRecord, present: PresentReport | None) -> None:
        if self.name == "first":
            record.update({"frame_id": record.index % 256, "presented": False})
        else:
            assert record.frame_id == record.index % 256  # the first stage's fields are already set
        self.rendered += 1

    def stats(self) -> JsonObject:
        return {self.name: self.rendered}

    def close(self) -> None:
        self.log.append(f"{self.name}: close")


def test_stages_run_in_order_and_report(fakes: Fakes, config: Config) -> None:
    log: list[str] = []
    first, second = Stage("first", log), Stage("second", log)
    p = Pipeline(
        fakes["source"](seconds=0.5),
        config,
        renderer_factory=fakes["renderer"],
        tracker_factory=fake_tracker,
        realtime=False,
        stages=(first, second),
    )
    p.start()
    assert p.wait(60) and p.join(10)
    assert p.error is None
    assert first.rendered == second.rendered == p.frames > 0
    stats = p.stats()
    assert stats["first"] == stats["second"] == p.frames  # each stage's part of stats
    assert all(r.frame_id == r.index % 256 and r.presented is False for r in p.recent_records(1000))
    assert log == ["first: open", "second: open", "first: close", "second: close"]


def test_no_stage_runs_without_a_renderer(fakes: Fakes, config: Config) -> None:
    log: list[str] = []
    stage = Stage("first", log)
    p = Pipeline(fakes["source"](seconds=0.3), config, tracker_factory=fake_tracker, stages=(stage,))
    p.start()
    assert p.wait(60) and p.join(10)
    assert p.frames > 0 and stage.rendered == 0
    assert all(r.presented is None for r in p.recent_records(1000))


@pytest.mark.parametrize("frames", [1, 7])
def test_max_frames_stops_the_run_and_out_writes_each_frame(
    fakes: Fakes, config: Config, tmp_path: Path, frames: int
) -> None:
    p = Pipeline(
        fakes["source"](seconds=1.0),
        config,
        renderer_factory=fakes["renderer"],
        tracker_factory=fake_tracker,
        realtime=False,
        max_frames=frames,
        out_dir=tmp_path / "out",
    )
    p.start()
    assert p.wait(60) and p.join(10)
    assert p.frames == frames and p.error is None
    assert sorted(f.name for f in (tmp_path / "out").iterdir()) == [
        f"frame_{i:06d}.png" for i in range(frames)
    ]


class _DownFirst:
    """The fake renderer whose first ``down`` frames are answered "unrendered", as a supervised
    renderer answers while its render process is down (riftd.daemon.supervisor)."""

    def __init__(self, config: Config, down: int = 3) -> None:
        self._inner = FakeRenderer(config)
        self.down = down

    def render(
        self,
        q: NDArray[np.float64],
        eye_positions: EyePositions | None = None,
        gaze: Gaze | None = None,
        index: int = 0,
    ) -> RenderStats:
        if self.down > 0:
            self.down -= 1
            return RenderResult(empty_rays(), 0, 0.0, 0.0, unrendered=True)
        return self._inner.render(q, eye_positions, gaze, index)

    def read_image(self) -> NDArray[np.uint8]:
        return self._inner.read_image()

    def apply(self, config: Config) -> None:
        self._inner.apply(config)

    def close(self) -> None:
        self._inner.close()


def test_max_frames_counts_rendered_frames(fakes: Fakes, config: Config) -> None:
    """`--frames 2` stops after two frames were traced, not after two slots (three were lost first)."""
    p = Pipeline(
        fakes["source"](seconds=1.0),
        config,
        renderer_factory=_DownFirst,
        tracker_factory=fake_tracker,
        realtime=False,
        max_frames=2,
    )
    p.start()
    assert p.wait(60) and p.join(10)
    recs = p.recent_records(100)
    assert [r.rendered for r in recs] == [False, False, False, True, True]
    assert p.frames == 5 and p.error is None
