"""Runtime config changes: each takes effect at one slot, and says which frame was the first made with it."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from riftd.core.contracts import ConfigChange, EyePositions, Gaze, PoseSnapshot
from riftd.core.errors import ConfigError
from riftd.daemon.config import Config
from riftd.daemon.pipeline import Pipeline
from riftd.daemon.runtime_config import RuntimeConfig
from tests.support.daemon import FakeRenderer, Fakes, Stats, fake_tracker


class _Once:
    """An observer that makes a config change from the reader thread once the fused device time
    reaches ``t``: a point fixed by the capture, not by how fast this machine runs."""

    def __init__(self, pipeline: Pipeline, t: float, params: dict[str, object]) -> None:
        self.pipeline, self.t, self.params = pipeline, t, params
        self.change: ConfigChange | None = None
        self.fed_at = -1
        self.t_host_at = float("nan")

    def on_pose(self, pose: PoseSnapshot) -> None:
        if self.change is None and pose.t_device_s >= self.t:
            self.fed_at = self.pipeline.samples_fed
            self.t_host_at = pose.t
            self.change = self.pipeline.change_config(self.params)

    def first_frame(self) -> int:
        assert self.change is not None, "the change was never made"
        return self.change.first_frame.result(0)


class _ModeRenderer:
    """The fake renderer, remembering which mode rendered which frame."""

    def __init__(self, config: Config, log: dict[int, str]) -> None:
        self._inner = FakeRenderer(config)
        self._log = log

    def render(
        self,
        q: NDArray[np.float64],
        eye_positions: EyePositions | None = None,
        gaze: Gaze | None = None,
        index: int = 0,
    ) -> Stats:
        self._log[index] = self._inner.mode
        return self._inner.render(q, eye_positions, gaze, index)

    def read_image(self) -> NDArray[np.uint8]:
        image: NDArray[np.uint8] = self._inner.read_image()
        return image

    def apply(self, config: Config) -> None:
        self._inner.apply(config)

    def close(self) -> None:
        self._inner.close()


def test_runtime_config_applies_from_the_next_frame(fakes: Fakes, config: Config, tmp_path: Path) -> None:
    """Every setting of a change (render mode and frame rate) takes effect at one slot, the first
    latched after the change; ``first_frame`` names it, and every frame before it used the old ones."""
    rendered_mode: dict[int, str] = {}
    p = Pipeline(
        fakes["source"](seconds=2.0),
        config,
        renderer_factory=lambda c: _ModeRenderer(c, rendered_mode),
        tracker_factory=fake_tracker,
        realtime=False,
    )
    once = _Once(p, 0.7, {"render.mode": "full", "render.fps": 30})
    p.add_observer(once)
    p.start()
    assert p.wait(60), "pipeline did not finish"
    assert p.join(10)
    assert p.error is None
    first = once.first_frame()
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


def test_a_change_before_any_frame_and_a_rejected_one(fakes: Fakes, config: Config) -> None:
    p = Pipeline(fakes["source"](seconds=0.3), config, tracker_factory=fake_tracker)
    early = p.change_config({"render.chroma": "off"})
    with pytest.raises(ConfigError, match=r"render\.chroma"):
        p.change_config({"render.chroma": "blue"})
    p.start()
    assert p.wait(60) and p.join(10)
    assert early.first_frame.result(0) == 0
    assert {r.chroma for r in p.recent_records(1000)} == {"off"}


def test_fps_max_and_back_restarts_slots_from_the_present(fakes: Fakes, config: Config) -> None:
    """Free-running and back: slot times never go back, and the 75 Hz slots restart at the reader's
    position, not where they stopped (no burst of stale slots)."""
    p = Pipeline(
        fakes["source"](seconds=2.0),
        config,
        renderer_factory=fakes["renderer"],
        tracker_factory=fake_tracker,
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
    index = [r.index for r in recs]  # frame indices only grow, across both switches
    assert all(b > a for a, b in itertools.pairwise(index)), index
    first_back = back.first_frame()
    rec = [r for r in recs if r.index == first_back][-1]
    after = [r.t for r in recs[recs.index(rec) :]]
    assert len(after) > 10 and np.allclose(np.diff(after), 1 / 75)
    assert p.skipped_frames == 0  # speed 0 renders every slot


def test_changes_resolve_in_order_at_the_frame_made_with_them(config: Config) -> None:
    rc = RuntimeConfig(config)
    assert rc.current.version == 0 and rc.current.config["render.mode"] == "adaptive"
    a = rc.change({"render.mode": "full"})
    b = rc.change({"render": {"chroma": "off"}})
    assert (a.version, b.version) == (1, 2) and a.changes == {"render": {"mode": "full"}}
    snap = rc.current
    assert snap.version == 2 and snap.config["render.chroma"] == "off"
    assert config["render.mode"] == "full"  # the live config (config.get) has both
    rc.change({"render.mode": "conventional"})
    assert snap.config["render.mode"] == "full"  # a snapshot does not change with later changes
    rc.made(1, 40)  # frame 40 was made with version 1: only the first change is resolved
    assert a.first_frame.result(0) == 40 and not b.first_frame.done()
    rc.made(3, 41)
    assert b.first_frame.result(0) == 41


def test_a_scene_is_checked_before_the_change_is_accepted(config: Config) -> None:
    rc = RuntimeConfig(config)
    asked: list[str] = []

    def check(name: str, cfg: Config) -> None:
        assert cfg is rc.config  # the scene bounds the check applies are this config's
        asked.append(name)
        raise ConfigError("render.scene", f"{name}: no such scene")

    with pytest.raises(ConfigError, match="no such scene"):
        rc.change({"render.scene": "nowhere"}, check)
    assert asked == ["nowhere"] and rc.current.version == 0 and config["render.scene"] != "nowhere"
