"""The render adapter: the governor's choices reach the raycaster (fewer rays at a lowered density, the
floor's settings rendered when the governor is at its floor), each frame reports the governor's state,
and the [render] config becomes RenderSettings. No timing."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import moderngl
import numpy as np
import pytest
from riftd.render.frame_stats import FrameStats
from riftd.render.optics import Hmd
from riftd.render.raycaster import Raycaster
from riftd.render.scene import parse_scene
from riftd.render.settings import RenderSettings

from riftd.core import paths
from riftd.daemon.config import Config
from riftd.daemon.render_process import RaycastRenderer, render_settings

pytestmark = pytest.mark.gl


@pytest.fixture(scope="module")
def rc(gl_ctx: moderngl.Context, hmd: Hmd, cheap_scene_toml: str) -> Iterator[Raycaster]:
    r = Raycaster(gl_ctx, hmd, parse_scene(cheap_scene_toml, "cheap.toml"), RenderSettings())
    yield r
    r.release()


def test_min_spacing_traces_one_ray_per_block_without_holes(rc: Raycaster) -> None:
    q = np.array([1.0, 0.0, 0.0, 0.0])
    rc.update_settings(RenderSettings(mode="full", chroma="off"))
    full = rc.render(q)
    rc.update_settings(RenderSettings(mode="full", chroma="off", min_spacing=4))
    coarse = rc.render(q)
    assert coarse.holes == 0
    assert set(coarse.rays["primary_by_tier"]) == {"1x1", "2x2", "4x4"}
    assert coarse.rays["primary_by_tier"]["1x1"] == coarse.rays["primary_by_tier"]["2x2"] == 0
    # a lattice point per 4x4 block (plus the blocks' far edges): about 1/16 of the panel
    ratio = coarse.rays["primary"] / full.rays["primary"]
    assert 1 / 20 < ratio < 1 / 10
    rc.update_settings(RenderSettings(mode="adaptive", chroma="resample", min_spacing=2))
    mid = rc.render(q)
    assert mid.rays["primary_by_tier"]["1x1"] == 0 and mid.holes == 0
    with pytest.raises(ValueError, match="min_spacing"):
        RenderSettings(min_spacing=3).validate()


def _config(**render: object) -> Config:
    c = Config.load(paths.config_file("riftd.toml"))
    c.set({"render": {"scene": "spheres", **render}})
    return c


def test_renderer_renders_the_governors_rung_and_reports_it(gl_ctx: moderngl.Context) -> None:
    r = RaycastRenderer(_config(mode="adaptive", chroma="resample", budget_ms=50.0), ctx=gl_ctx)
    try:
        q = np.array([1.0, 0.0, 0.0, 0.0])
        top = r.render(q)
        assert top.governor is not None
        assert top.governor["level"] == 0 and top.governor["budget_ms"] == 50.0
        g = r.governor
        assert g is not None
        g.governor.level = len(g.governor.ladder) - 1  # as if every frame had been over budget
        r.raycaster.update_settings(g.settings())
        low = r.render(q)
        st = low.governor
        assert st is not None and st["level"] == st["levels"] - 1
        assert st["choice"]["chroma"] == "off" and st["choice"]["min_spacing"] == 4
        assert st["next_level"] == st["level"] and st["wall_ms"] == low.wall_ms
        # what was traced, next to the mode asked: the floor's lattice, scale and chroma, in words
        assert top.governor["traced"] == "adaptive, chroma resample"
        assert st["traced"].startswith("adaptive, rings at 0.25 of their radii, one ray per 4x4 block")
        assert st["traced"].endswith(f"chroma off (governor rung {st['level']})")
        assert r.last_frame is not None and r.last_frame.chroma == "off"  # what the raycaster rendered
        assert low.rays["primary"] < top.rays["primary"] / 2
        assert low.rays["primary_by_tier"]["1x1"] == 0 and low.rays["primary_by_tier"]["2x2"] == 0
        r.apply(_config(mode="adaptive", chroma="resample", governor=False))
        assert r.governor is None and r.raycaster.settings.chroma == "resample"
        assert r.render(q).governor is None
    finally:
        r.close()


def test_render_settings_take_the_hmd_values_where_the_config_says_hmd(config: Config) -> None:
    s = render_settings(config)
    assert (s.mode, s.chroma, s.gaze) == (config["render.mode"], config["render.chroma"], None)
    config.set({"render": {"tiers": [20.0, 40.0], "gaze": [10.0, -5.0], "model": "sdk"}})
    s = render_settings(config)
    assert s.tiers == (20.0, 40.0) and s.model == "sdk"
    assert (
        s.gaze is not None
        and s.gaze[0] == s.gaze[1]
        and s.gaze[0][0] == pytest.approx(np.tan(np.radians(10.0)))
    )
    config.set(
        {"render": {"tiers": "hmd", "model": "hmd", "fovea_deg": "hmd", "falloff_deg": "hmd", "gaze": []}}
    )
    s = render_settings(config)
    assert (s.tiers, s.model, s.fovea_deg, s.falloff_deg, s.gaze) == (None, None, None, None, None)


def test_render_temporal_applies_where_the_settings_can_accumulate(config: Config) -> None:
    config.set({"render": {"temporal": "accumulate", "mode": "full", "chroma": "resample"}})
    assert render_settings(config).temporal == "accumulate"
    for mode in ("adaptive", "foveated", "matched"):  # the sampled modes' gap filling
        config.set({"render": {"mode": mode, "chroma": "resample", "fov": "panel"}})
        assert render_settings(config).temporal == "accumulate", mode
    for other in ({"chroma": "rgb"}, {"mode": "adaptive", "fov": "sdk"}, {"mode": "conventional"}):
        config.set({"render": {"mode": "full", "chroma": "resample", "fov": "panel", **other}})
        assert render_settings(config).temporal == "off"  # valid settings, without it
    config.set({"render": {"mode": "full", "chroma": "off", "temporal": "off"}})
    assert render_settings(config).temporal == "off"


def _temporal(r: RaycastRenderer, q: np.ndarray) -> tuple[bool, str, int] | None:
    t = r.render(q).temporal
    return None if t is None else (t["history_valid"], t["reset_reason"], t["frames_accumulated"])


def test_a_config_change_resets_the_history_and_says_so(gl_ctx: moderngl.Context) -> None:
    on = {"mode": "full", "chroma": "off", "temporal": "accumulate", "governor": False}
    r = RaycastRenderer(_config(**on), ctx=gl_ctx)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    try:
        assert [_temporal(r, q) for _ in range(2)] == [(False, "start", 1), (True, "start", 2)]
        r.apply(_config(**on, fps=30))  # not a render setting: the history stays
        assert _temporal(r, q) == (True, "start", 3)
        r.apply(_config(**on, gaze=[5.0, 0.0]))
        assert _temporal(r, q) == (False, "config", 1)
        r.apply(_config(**{**on, "mode": "adaptive"}))  # the sampled mode's gap filling: a new history
        assert _temporal(r, q) == (False, "config", 1)
        r.apply(_config(**{**on, "chroma": "rgb"}))  # settings that cannot accumulate: none reported
        assert _temporal(r, q) is None
        r.apply(_config(**on, gaze=[5.0, 0.0]))
        assert _temporal(r, q) == (False, "config", 1)
        r.apply(_config(**{**on, "temporal": "off"}))
        assert _temporal(r, q) is None and r.raycaster.settings.temporal == "off"
    finally:
        r.close()


def test_a_governor_rung_change_drops_and_resets_the_history(
    gl_ctx: moderngl.Context, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Frame times scripted (the governor judges what it is fed, not the machine): far over budget
    on rung 0 it steps down to rungs that cannot accumulate (no temporal state reported, the raycaster
    accepts every one), and back on rung 0 the history restarts with reason "governor"."""
    cfg = {"mode": "full", "chroma": "resample", "temporal": "accumulate", "budget_ms": 10.0}
    r = RaycastRenderer(_config(**cfg), ctx=gl_ctx)
    times = iter([100.0] + [0.01] * 12)
    real = r.raycaster.render

    def scripted(*args: Any, **kwargs: Any) -> FrameStats:
        stats = real(*args, **kwargs)
        stats.wall_ms = next(times)
        return stats

    monkeypatch.setattr(r.raycaster, "render", scripted)
    assert r.governor is not None
    r.governor.governor.retry_frames = 1  # rung 0 may be tried again a frame after it was over budget
    q = np.array([1.0, 0.0, 0.0, 0.0])
    try:
        first = r.render(q)
        assert first.temporal is not None and first.temporal["reset_reason"] == "start"
        assert first.governor is not None and first.governor["choice"]["temporal"] == "accumulate"
        assert "temporal accumulation" in first.governor["traced"]
        assert first.governor["next_level"] > 1
        states = []
        for _ in range(12):
            res = r.render(q)
            assert res.governor is not None
            states.append((res.governor["level"], res.temporal))
            if res.governor["level"] == 0:
                break
        stepped = [t for level, t in states if level > 0]
        assert stepped and all(t is None for t in stepped)
        assert states[-1][0] == 0, states
        assert states[-1][1] == {"history_valid": False, "reset_reason": "governor", "frames_accumulated": 1}
    finally:
        r.close()
