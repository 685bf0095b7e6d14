"""The pipeline with the real raycaster (in its render process, on llvmpipe here): two replays of
the same capture and config give the same poses and the same GPU-counted rays, frame for frame;
config.set reaches the render process; snapshots and --out write the rendered frames."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest
from riftd.drivers.dk2.replay import ReplaySource
from riftd.render.optics import Hmd
from riftd.render.raycount import count_rays

from riftd.core import paths
from riftd.core.contracts import ConfigChange, PoseSnapshot
from riftd.daemon.config import Config
from riftd.daemon.pipeline import Pipeline
from riftd.daemon.render_process import RenderProcess

pytestmark = pytest.mark.gl


def replay(
    config: Config, frames: int, out_dir: Path | None = None, settings: Mapping[str, object] | None = None
) -> Pipeline:
    if settings:
        config.set(settings)
    p = Pipeline(
        ReplaySource(paths.bundled_capture(), speed=0),
        config,
        renderer_factory=RenderProcess,
        realtime=False,
        max_frames=frames,
        out_dir=out_dir,
    )
    p.start()
    assert p.wait(300), "replay did not finish"
    assert p.join(60)
    assert p.error is None, p.error
    return p


def test_same_capture_and_config_give_the_same_rays(
    config: Config, tmp_path: Path, mirror_scene_toml: str
) -> None:
    scene = tmp_path / "mirror.toml"
    scene.write_text(mirror_scene_toml)
    a = replay(config, 3, out_dir=tmp_path / "a", settings={"render.scene": str(scene)})
    b = replay(config, 3, settings={"render.scene": str(scene)})
    fa, fb = a.recent_records(10), b.recent_records(10)
    assert [f.index for f in fa] == [0, 1, 2]
    for x, y in zip(fa, fb, strict=True):
        assert x.q == y.q and x.rays == y.rays
    assert fa[0].rays["shadow"] > 0 and fa[0].rays["reflection"] > 0
    assert len({f.rays["shadow"] for f in fa}) > 1 or len({f.rays["reflection"] for f in fa}) > 1
    assert a.recent_frames(10) == [f.to_json() for f in fa]  # the API's frames are these records
    from PIL import Image

    img = np.asarray(Image.open(tmp_path / "a" / "frame_000002.png"))
    assert img.shape == (1080, 1920, 3) and img.std() > 5  # an image, not a blank
    fut = a.request_snapshot(tmp_path / "snap.png")
    assert fut.result(60) == str(tmp_path / "snap.png")
    assert np.array_equal(np.asarray(Image.open(tmp_path / "snap.png")), img)


def test_runtime_mode_change_reaches_the_render_process(config: Config, hmd: Hmd) -> None:
    p = Pipeline(
        ReplaySource(paths.bundled_capture(), speed=0),
        config,
        renderer_factory=RenderProcess,
        realtime=False,
        max_frames=4,
    )

    class ChangeMode:  # on the reader thread, at a point of the capture: slots 0 and 1 keep the old mode
        change: ConfigChange | None = None

        def on_pose(self, pose: PoseSnapshot) -> None:
            if self.change is None and p.samples_fed >= 10:
                self.change = p.change_config({"render.mode": "full"})

    obs = ChangeMode()
    p.add_observer(obs)
    p.start()
    try:
        assert p.wait(300)
    finally:
        p.stop()
        p.join(60)
    recs = p.recent_records(10)
    full = [r for r in recs if r.mode == "full"]
    # The analytic count for the frame's own settings (resample adds guard rays at the panel edge).
    expected = count_rays(
        hmd,
        "full",
        chroma=config["render.chroma"],
        fov=config["render.fov"],
        density=config["render.density"],
    )["primary"]
    assert full and all(r.rays["primary"] == expected for r in full)
    assert recs[0].mode == "adaptive" and recs[0].rays["primary"] < expected
    assert obs.change is not None and obs.change.first_frame.result(0) == full[0].index


def test_a_replay_with_temporal_accumulation_gives_the_same_frames_twice(tmp_path: Path) -> None:
    """render.temporal through the render process: speed 0, 3 frames, twice: the same images, and each
    frame record carries the accumulation state (the governor is off: its rung follows the wall clock)."""
    settings = {
        "render.mode": "full",
        "render.chroma": "off",
        "render.temporal": "accumulate",
        "render.governor": False,
    }
    runs = []
    for name in ("a", "b"):
        c = Config.load(paths.config_file("riftd.toml"))
        runs.append(replay(c, 3, out_dir=tmp_path / name, settings=settings))
    from PIL import Image

    for k in range(3):
        a, b = (np.asarray(Image.open(tmp_path / n / f"frame_{k:06d}.png")) for n in ("a", "b"))
        assert np.array_equal(a, b), f"frame {k} differs between two replays"
    recs = runs[0].recent_records(10)
    assert [r.temporal for r in recs] == [
        {"history_valid": k > 0, "reset_reason": "start", "frames_accumulated": k + 1} for k in range(3)
    ]
    assert [r.temporal for r in runs[1].recent_records(10)] == [r.temporal for r in recs]
    assert recs[0].to_json()["temporal"] == recs[0].temporal  # the API's frame record has it
    assert runs[0].stats()["traced"] == (
        "full, chroma off, temporal accumulation; 3 frames accumulated since the reset (start)"
    )
