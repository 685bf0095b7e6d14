"""The HIL panel on a real (Xvfb) window: the probe patch where it was placed, white or black as asked,
the FrameID in the corner pixels, the present time after the swap; and `riftd hil` with a live headset
(the fake DK2 whose latency tester echoes the window's FrameIDs) and a light probe that sees the window's
own pixels, giving back the delays injected into both."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from riftd.render.present import open_display
from riftd.render.screen_layout import frame_point_on_screen, rotate_image

from riftd.hil.panel import PanelClosed, PatchError, PresentedPatch, WindowPanel, place_patch
from riftd.sim.latency_headset import FakeHeadset
from tests.support.xvfb import FreshThread

from .conftest import HERE, GrblFactory

FLASH = HERE / "flash.toml"  # rests, patch flashing on a timer
#: What ``_dk2_fullscreen`` saw per frame: (asked at, returned, swap time, rotation, framebuffer)
Shown = tuple[float, float, float, str, NDArray[np.uint8]]


def test_place_patch_specs() -> None:
    left = place_patch()
    assert left.eye == "left" and left.centre_px == pytest.approx((475.3, 540.0), abs=0.1)  # lens axis
    right = place_patch("right", 100)
    assert right.eye == "right" and right.centre_px[0] == pytest.approx(1920 - 475.3, abs=0.1)
    assert right.scan_s < left.scan_s  # the scan runs right to left across the landscape frame
    assert place_patch("frac:0.25,0.5").centre_px == (480.0, 540.0)
    assert place_patch("px:300,200", 50).rect() == (275, 175, 325, 225)
    for bad in ("middle", "px:1,2,3", "frac:a,b", "px:1910,540", "px:nan,3"):
        with pytest.raises(PatchError, match="probe-patch"):
            place_patch(bad)
    with pytest.raises(PatchError, match="size"):
        place_patch("left", 1)


def test_a_required_display_says_why_there_is_none() -> None:
    from riftd.render.displays import DisplayError

    with pytest.raises(DisplayError, match=r"\$DISPLAY / \$WAYLAND_DISPLAY unset"):
        open_display("auto", env={}, required=True)
    with pytest.raises(DisplayError, match="needs a window"):
        open_display("none", required=True)
    assert open_display("auto", env={}) is None  # not required: headless, as before


@pytest.mark.realtime
def test_a_required_auto_display_without_a_dk2_fails_with_the_rule(x_env: str) -> None:
    from riftd.render.displays import DisplayError

    with pytest.raises(DisplayError, match=r"no DK2 among the monitors \('screen'\).*--display NAME"):
        open_display("auto", edids=[], required=True)


@pytest.mark.parametrize("rotation", ["left", "right", "none"])
def test_frame_points_land_where_the_present_pass_draws_them(rotation: str) -> None:
    """``frame_point_on_screen`` against ``rotate_image`` (the present pass's reference) at full size."""
    img = np.zeros((1080, 1920), np.uint8)
    img[200, 1500] = 1
    shown = rotate_image(img, rotation)
    fb = (shown.shape[1], shown.shape[0])
    x, y = frame_point_on_screen((1500.5, 200.5), (1920, 1080), fb, rotation)
    assert shown[int(y), int(x)] == 1


def _dk2_fullscreen(
    frames: list[tuple[int, bool]], monkeypatch: pytest.MonkeyPatch
) -> tuple[list[Shown], list[PresentedPatch], dict[str, Any]]:
    """Fullscreen on the Xvfb monitor in the DK2's mode (rotation from dk2.toml: portrait, left)."""
    panel = WindowPanel.open("screen", place_patch("left"), clock=time.monotonic)
    seen: list[PresentedPatch] = []
    panel.listeners.append(seen.append)
    drawn: list[NDArray[np.uint8]] = []
    present = panel.presenter.present

    def spy(*args: Any, **kwargs: Any) -> Any:  # what the panel's own present call drew and read back
        timing, image = present(*args, **kwargs)
        assert image is not None  # the panel reads back when it has listeners
        drawn.append(image)
        return timing, image

    monkeypatch.setattr(panel.presenter, "present", spy)
    try:
        out: list[Shown] = []
        for frame_id, white in frames:
            t0 = time.monotonic()
            t = panel.present(t0, frame_id, white)
            timing = panel.presenter.last
            assert timing is not None
            out.append((t0, t, timing.t_present, timing.rotation, drawn[-1]))
        return out, seen, panel.stats()
    finally:
        panel.close()


@pytest.mark.realtime
def test_window_panel_draws_the_patch_and_the_frame_id(
    dk2_screen_env: str, fresh_thread: FreshThread, monkeypatch: pytest.MonkeyPatch
) -> None:
    frames = [(254, False), (255, True), (0, True), (1, False)]
    out, seen, stats = fresh_thread(_dk2_fullscreen, frames, monkeypatch)
    placement = place_patch("left")
    dark, lit = placement.frames()
    for (frame_id, white), (t0, t, t_swap, rotation, image), shown in zip(frames, out, seen, strict=True):
        assert rotation == "left" and image.shape == (1920, 1080, 3)
        expect = rotate_image(lit if white else dark, "left")
        corners = np.zeros(image.shape[:2], bool)
        corners[[0, 0, -1, -1], [0, -1, 0, -1]] = True
        np.testing.assert_array_equal(image[~corners], expect[~corners])  # the patch exactly, the rest black
        assert all(int(g) == frame_id for g in image[corners][:, 1])  # FrameID in every corner's green
        assert shown.green == frame_id and shown.lit is white and shown.frame_id == frame_id
        assert shown.patch_level == (255.0 if white else 0.0)
        assert t == t_swap == shown.t_present and t >= t0  # the time after the swap, not when asked
    # the left lens' centre on the portrait panel: the frame's x runs up the panel when rotated left
    x, y = frame_point_on_screen(placement.centre_px, (1920, 1080), (1080, 1920), "left")
    assert (x, y) == pytest.approx((540.0, 1920 - 475.3), abs=0.5)
    assert out[1][4][int(y), int(x)].tolist() == [255, 255, 255]
    assert stats["presented"] == 4 and stats["green_mismatches"] == 0 and stats["patch"]["eye"] == "left"


def _mirror(rotation: str, size: tuple[int, int]) -> list[PresentedPatch]:
    presenter = open_display("window", size=size, rotation=rotation, portrait_rotation="left")
    assert presenter is not None
    panel = WindowPanel(presenter, place_patch("px:1500,300", 120))
    seen: list[PresentedPatch] = []
    panel.listeners.append(seen.append)
    try:
        for k in range(4):
            panel.present(time.monotonic(), k, k % 2 == 1)
        import glfw

        assert presenter.window is not None  # open until the panel closes it
        glfw.set_window_should_close(presenter.window, True)  # as the window manager's close button
        with pytest.raises(PanelClosed):
            panel.present(time.monotonic(), 4, False)
        return seen
    finally:
        panel.close()


@pytest.mark.parametrize("rotation,size", [("left", (216, 384)), ("right", (216, 384)), ("none", (384, 216))])
@pytest.mark.realtime
def test_patch_read_back_where_it_was_placed_in_a_scaled_window(
    x_env: str, fresh_thread: FreshThread, rotation: str, size: tuple[int, int]
) -> None:
    seen = fresh_thread(_mirror, rotation, size)
    assert [s.lit for s in seen] == [False, True, False, True]
    assert [s.green for s in seen] == [0, 1, 2, 3]
    assert seen[1].patch_level > 250 and seen[0].patch_level < 5


# ------------------------------------------------------------------------------------------------------
# `riftd hil` with a live headset and the real panel
# ------------------------------------------------------------------------------------------------------


@pytest.fixture
def fake_dk2_scheme() -> Iterator[FakeHeadset]:
    """``fakedk2:``: a Dk2Link on the fake DK2 of the FrameID tests, injected scan-out delay 5 ms."""
    from riftd.drivers import register_scheme
    from riftd.drivers.dk2.link import Dk2Link
    from riftd.drivers.registry import SourceSpec, unregister_scheme

    from riftd.core.sensor import SensorSource
    from riftd.sim.dk2 import FakeHidModule

    headset = FakeHeadset(delay_s=0.005, skew=60e-6)

    def factory(spec: SourceSpec, /, **opts: object) -> SensorSource:
        return Dk2Link(hid_module=FakeHidModule(headset))

    register_scheme("fakedk2", factory)
    yield headset
    unregister_scheme("fakedk2")


@pytest.mark.slow
@pytest.mark.realtime
def test_hil_with_a_live_headset_measures_the_window_flashes(
    x_env: str, grbl_sim: GrblFactory, fake_dk2_scheme: FakeHeadset, tmp_path: Path
) -> None:
    from riftd.drivers.dk2.codec import Display, decode_as

    from riftd.hil.profile import load_profile
    from riftd.hil.report import write_report
    from riftd.hil.runner import HilOptions, run_hil
    from riftd.sim.probe import SimProbe
    from riftd.sim.window_patch import WindowPatchWatch

    headset = fake_dk2_scheme
    before = headset.features[13]
    watch = WindowPatchWatch()
    probe_delay = 0.013
    probe = SimProbe(watch, time.monotonic, delay_s=probe_delay).start()
    rig = grbl_sim()
    out = tmp_path / "run"
    try:
        outcome = run_hil(
            HilOptions(
                load_profile(FLASH),
                f"grbl:{rig.path}",
                out,
                headset="fakedk2:",
                probe=probe.path,
                display="window",
                panel_listeners=[watch.on_present, lambda p: headset.delivered(p.green, p.t_present)],
            )
        )
    finally:
        probe.close()
    assert outcome.ok, outcome.reason
    # ReadPixel was switched on for the run and the Display report put back
    assert [decode_as(Display, s).read_pixel for s in headset.sets if s[0] == 13] == [True, False]
    assert headset.features[13] == before
    frames = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    onsets = [f for f in frames if f["onset"]]
    assert len(frames) > 60 and len(onsets) >= 8 and watch.lit_frames >= len(onsets)
    meta = json.loads((out / "run.json").read_text())
    assert meta["patch"]["eye"] == "left" and meta["panel"]["green_mismatches"] == 0
    rep = write_report(out, plots=False)  # the numbers; tests/hil/test_loop.py looks at the plots
    lm = rep["latency_ms"]
    # where scan-out reaches the left lens' centre: 27.3 us + 13.1 ms * (1919 - 475.3) / 1919 (dk2.toml)
    assert lm["scan_to_patch_ms"] == pytest.approx(9.88, abs=0.01)
    assert "scan-out reaches the patch 9.88 ms after vsync" in (out / "report.md").read_text()
    assert lm["matched_photodiode"] >= 0.8 * lm["frames"] and lm["matched_frameid"] >= 0.8 * lm["frames"], lm
    # Both paths see the same frames: the difference is the two injected delays' difference, plus what the
    # probe's clock mapping keeps of its frames' transmission (sent a sample period, 0.5 ms, or more after
    # their last sample; docs/hil.md, limits): measured 8.9 ms here for 8 injected.
    expect = (probe_delay - 0.005) * 1e3
    assert expect - 0.5 <= lm["photodiode_minus_frameid"]["p50"] <= expect + 1.5, lm
    # Per flash, the photodiode's latency is the frame's age at its swap plus the probe's delay. The age
    # known here runs from the sample's arrival, later than the sample by its transport and the reader's
    # delay, so each measured figure may only be longer; the flash whose sample arrived soonest bounds
    # the measurement's own error (here 0.85 ms, most of it the probe mapping's, as above).
    from riftd.hil.analysis import analyse

    by_index = {f["index"]: f for f in onsets}
    err = np.array(
        [
            s["photodiode_ms"]
            - (by_index[s["frame"]]["t_present"] - by_index[s["frame"]]["t_sample_host"]) * 1e3
            - probe_delay * 1e3
            for s in analyse(out)["_latency_samples"]
            if np.isfinite(s["photodiode_ms"])
        ]
    )
    assert err.size >= 0.8 * lm["frames"] and err.min() >= -0.5 and err.min() <= 2.0, np.round(err, 2)


@pytest.mark.realtime
def test_hil_without_a_dk2_monitor_stops_before_touching_the_rig(
    x_env: str, grbl_sim: GrblFactory, tmp_path: Path
) -> None:
    from riftd.hil.profile import load_profile
    from riftd.hil.runner import HilOptions, run_hil

    rig = grbl_sim()
    outcome = run_hil(
        HilOptions(load_profile(FLASH), f"grbl:{rig.path}", tmp_path / "run", probe="/dev/null")
    )
    assert not outcome.ok
    assert "window on the DK2's monitor" in outcome.reason and "no DK2 among the monitors" in outcome.reason
    assert "nothing was moved" in outcome.reason and not rig.lines
