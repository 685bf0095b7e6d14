"""The presenter: monitor selection, rotation, --display semantics, and frames on a real (Xvfb) window."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Unpack

import moderngl
import numpy as np
import pytest
from numpy.typing import NDArray
from riftd.render.displays import (
    DisplayError,
    EdidInfo,
    MonitorInfo,
    find_dk2_monitor,
    parse_edid,
    pick_monitor,
    probe_displays,
    read_drm_edids,
)
from riftd.render.present import Presenter, PresenterOptions, PresentTiming, open_display
from riftd.render.screen_layout import letterbox, resolve_rotation, rotate_image, rotation_from_config

from tests.support.xvfb import FreshThread

#: An 8-bit image or pixel array (frames, framebuffers, their corners).
Image8 = NDArray[np.uint8]


def _edid(vendor: str, name: str) -> bytes:
    e = bytearray(128)
    e[:8] = b"\x00\xff\xff\xff\xff\xff\xff\x00"
    v = 0
    for c in vendor:
        v = (v << 5) | (ord(c) - 64)
    e[8], e[9] = v >> 8, v & 0xFF
    d = bytearray(18)
    d[3] = 0xFC
    d[5:18] = (name.encode() + b"\n").ljust(13, b" ")
    e[72:90] = d
    return bytes(e)


def test_parse_edid_vendor_and_name(tmp_path: Path) -> None:
    assert parse_edid(_edid("OVR", "Rift DK2")) == ("OVR", "Rift DK2")
    assert parse_edid(b"\x00" * 128) is None and parse_edid(b"") is None
    card = tmp_path / "card0-HDMI-A-1"
    card.mkdir()
    (card / "edid").write_bytes(_edid("OVR", "Rift DK2"))
    (tmp_path / "card0-DP-1").mkdir()
    (tmp_path / "card0-DP-1" / "edid").write_bytes(b"")  # nothing connected there
    assert read_drm_edids(tmp_path) == [EdidInfo("HDMI-A-1", "OVR", "Rift DK2")]


DESK = MonitorInfo("DP-1", 2560, 1440, 60.0)
DK2_PORTRAIT = MonitorInfo("HDMI-1", 1080, 1920, 75.0)
OTHER_PORTRAIT = MonitorInfo("DP-2", 1080, 1920, 75.0)


def test_find_dk2_monitor_rules() -> None:
    m, why = find_dk2_monitor([DESK, MonitorInfo("Rift DK2", 1080, 1920, 75.0)])
    assert m is not None and m.name == "Rift DK2" and "name" in why
    oculus = EdidInfo("HDMI-A-1", "OVR", "Rift DK2")
    m, why = find_dk2_monitor([DESK, DK2_PORTRAIT], [oculus])
    assert m is DK2_PORTRAIT and "HDMI-A-1" in why
    # Connector names that do not line up (vendor drivers number differently): the one DK2-mode monitor.
    m, why = find_dk2_monitor([DESK, MonitorInfo("HDMI-0", 1920, 1080, 75.0)], [oculus])
    assert m is not None and m.name == "HDMI-0" and "mode" in why
    # A 75 Hz portrait monitor without an Oculus EDID is not a DK2; two candidates are not guessed.
    assert find_dk2_monitor([DESK, OTHER_PORTRAIT], [EdidInfo("DP-A-2", "DEL", "U2415")])[0] is None
    m, why = find_dk2_monitor(
        [MonitorInfo("X-0", 1080, 1920, 75.0), MonitorInfo("X-1", 1080, 1920, 75.0)], [oculus]
    )
    assert m is None and "--display NAME" in why
    m, why = find_dk2_monitor([MonitorInfo("screen", 1280, 1024, 0.0)])
    assert m is None and "'screen'" in why


def test_pick_monitor_by_name() -> None:
    mons = [DESK, DK2_PORTRAIT, OTHER_PORTRAIT]
    assert pick_monitor("hdmi-1", mons) is DK2_PORTRAIT
    assert pick_monitor("HDMI", mons) is DK2_PORTRAIT  # unique substring
    with pytest.raises(DisplayError, match="several"):
        pick_monitor("DP", mons)
    with pytest.raises(DisplayError, match=r"no such monitor.*'DP-1'"):
        pick_monitor("VGA-1", mons)


def test_rotation_rules() -> None:
    assert rotation_from_config({"orientation": "portrait", "portrait_rotation_deg": 90}) == ("auto", "left")
    assert rotation_from_config({"orientation": "portrait", "portrait_rotation_deg": -90}) == (
        "auto",
        "right",
    )
    assert rotation_from_config({"orientation": "landscape", "portrait_rotation_deg": 270})[0] == "none"
    with pytest.raises(ValueError, match="portrait_rotation_deg"):
        rotation_from_config({"portrait_rotation_deg": 45})
    with pytest.raises(ValueError, match="portrait_rotation_deg"):
        rotation_from_config({"portrait_rotation_deg": [90]})
    assert resolve_rotation("auto", (1080, 1920), "right") == "right"
    assert resolve_rotation("auto", (1920, 1080), "right") == "none"
    with pytest.raises(ValueError):
        resolve_rotation("sideways", (1, 1))
    img = np.zeros((2, 3), int)
    img[0, 2] = 1  # top-right of the landscape image: the panel's first scanned pixel
    assert rotate_image(img, "left")[0, 0] == 1  # counter-clockwise: right edge at the top
    assert rotate_image(img, "right")[2, 1] == 1
    assert letterbox((1000, 1000), (1920, 1080)) == (0, 219, 1000, 562)
    assert letterbox((1080, 1920), (1080, 1920)) == (0, 0, 1080, 1920)


def test_open_display_without_a_display_server(caplog: pytest.LogCaptureFixture) -> None:
    env = {"HOME": "/tmp"}
    with caplog.at_level(logging.INFO, logger="riftd.render.present"):
        assert open_display("auto", env=env) is None
    assert "no display server" in caplog.text and "headless" in caplog.text
    assert open_display("none", env=env) is None
    with pytest.raises(DisplayError, match="no display server"):
        open_display("window", env=env)
    with pytest.raises(DisplayError, match="no display server"):
        open_display("HDMI-1", env=env)


@pytest.mark.gl
@pytest.mark.realtime
def test_presenter_refuses_a_thread_holding_an_egl_context(x_env: str, fresh_thread: FreshThread) -> None:
    fresh_thread(_refused_beside_egl)


def _refused_beside_egl() -> None:
    """On a thread of its own, so the session's EGL context stays current on the main thread."""
    from riftd.render.context import create_context
    from riftd.render.present import egl_context_current

    ctx = create_context()  # a standalone context is current on the thread that made it
    try:
        assert egl_context_current()
        with pytest.raises(DisplayError, match="EGL context is current"):
            open_display("window", size=(64, 64))
    finally:
        ctx.release()


@pytest.mark.realtime
def test_open_display_auto_without_a_dk2_runs_headless(x_env: str, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="riftd.render.present"):
        assert open_display("auto", edids=[]) is None
    assert "no DK2 among the monitors ('screen')" in caplog.text
    with pytest.raises(DisplayError, match="no such monitor"):
        open_display("Rift DK2")


def _test_image(seed: int = 0) -> Image8:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (1080, 1920, 3), dtype=np.uint8)
    img[:40, :40] = (255, 0, 0)  # a red top-left block: orientation visible by eye in a failure dump
    return img


def _corners(a: Image8) -> list[Image8]:
    return [a[0, 0], a[0, -1], a[-1, 0], a[-1, -1]]


def _window(**kwargs: Unpack[PresenterOptions]) -> Presenter:
    """``--display window``: a mirror window (the test fails if none opens)."""
    p = open_display("window", **kwargs)
    assert p is not None
    return p


def _shown(result: tuple[PresentTiming, Image8 | None]) -> tuple[PresentTiming, Image8]:
    """A present() with readback: its timing and the framebuffer as presented."""
    timing, shown = result
    assert shown is not None
    return timing, shown


@pytest.mark.realtime
@pytest.mark.parametrize(
    ("size", "rotation", "expect"),
    [((1080, 1920), "auto", "left"), ((1080, 1920), "right", "right"), ((1920, 1080), "auto", "none")],
)
def test_window_presents_the_rotated_frame_exactly(
    x_env: str, fresh_thread: FreshThread, size: tuple[int, int], rotation: str, expect: str
) -> None:
    fresh_thread(_present_rotated, size, rotation, expect)


def _present_rotated(size: tuple[int, int], rotation: str, expect: str) -> None:
    p = _window(size=size, rotation=rotation, portrait_rotation="left")
    try:
        assert p.ctx.version_code >= 430
        img = _test_image()
        tex = p.ctx.texture((1920, 1080), 3, img.tobytes())  # texel row 0 = the image's top row
        timings = []
        for index in (254, 255, 256):  # the FrameID wraps at 256
            timing, shown = _shown(p.present(tex, index, readback=True))
            timings.append(timing)
            assert timing.rotation == expect and timing.frame_id == index % 256
            assert shown.shape == (size[1], size[0], 3)
            ref = rotate_image(img, expect)
            mask = np.ones(shown.shape[:2], bool)
            mask[[0, 0, -1, -1], [0, -1, 0, -1]] = False
            np.testing.assert_array_equal(shown[mask], ref[mask])
            assert [int(c[1]) for c in _corners(shown)] == [index % 256] * 4  # FrameID in the green
            # Red and blue of the corners are the image's own.
            assert [int(c[0]) for c in _corners(shown)] == [int(c[0]) for c in _corners(ref)]
        t = [x.t_present for x in timings]
        assert t == sorted(t) and all(x.present_ms >= 0 for x in timings)
        assert p.presented == 3 and p.stats()["rotation"] == expect
        rec = timings[-1].as_record()
        present_ms = rec["present_ms"]
        assert rec["presented"] is True and isinstance(rec["missed_vsync"], int)
        assert isinstance(present_ms, float) and present_ms >= 0
        tex.release()
    finally:
        p.close()


@pytest.mark.realtime
def test_mirror_window_letterboxes_and_scales(x_env: str, fresh_thread: FreshThread) -> None:
    fresh_thread(_mirror)


def _mirror() -> None:
    p = _window(size=(960, 700))
    try:
        img = np.zeros((1080, 1920, 3), np.uint8)
        img[:, :960] = (200, 10, 10)  # left eye red, right eye blue
        img[:, 960:] = (10, 10, 200)
        tex = p.ctx.texture((1920, 1080), 3, img.tobytes())
        timing, shown = _shown(p.present(tex, 7, readback=True))
        assert timing.rotation == "none"
        x, y, w, h = letterbox((960, 700), (1920, 1080))
        assert (x, y, w, h) == (0, 80, 960, 540)
        assert shown[y + 10 : y + h - 10, 10:470].mean(axis=(0, 1)).round().tolist() == [200, 10, 10]
        assert shown[y + 10 : y + h - 10, 490:950].mean(axis=(0, 1)).round().tolist() == [10, 10, 200]
        assert shown[y - 5 :: -1, 5:-5].max() == 0 and shown[y + h + 1 : -1].max() == 0  # black bars
        tex.release()
    finally:
        p.close()


@pytest.mark.realtime
def test_missed_vsync_from_swap_intervals(x_env: str, fresh_thread: FreshThread) -> None:
    fresh_thread(_missed_vsync)


def _missed_vsync() -> None:
    clock_t = [0.0]
    p = Presenter.open(None, size=(64, 64), clock=lambda: clock_t[0])
    try:
        tex = p.ctx.texture((1920, 1080), 3)
        for dt in (0.0, 1 / 75, 1 / 75, 3 / 75, 1 / 75):  # one present came two periods late
            clock_t[0] += dt
            timing, _ = p.present(tex, 0)
        assert p.missed_total == 2 and timing.missed_vsync == 0
        assert p.next_vsync_estimate(clock_t[0] + 0.001) == pytest.approx(clock_t[0] + 1 / 75)
        tex.release()
    finally:
        p.close()


@pytest.mark.gl
@pytest.mark.realtime
def test_raycaster_renders_in_the_window_context_and_matches_the_headless_render(
    x_env: str, gl_ctx: moderngl.Context, fresh_thread: FreshThread, cheap_scene_toml: str
) -> None:
    """No CPU read-back on the way out: the Raycaster is built on the window's own context and its
    output texture is presented; the panel image equals the headless (EGL) render, rotated."""
    from riftd.render.optics import Hmd
    from riftd.render.raycaster import Raycaster
    from riftd.render.scene import parse_scene
    from riftd.render.settings import RenderSettings

    hmd = Hmd.load()
    scene = parse_scene(cheap_scene_toml, "cheap.toml")
    q = np.array([0.9961947, 0.0, 0.0871557, 0.0])  # 10 deg yaw: an asymmetric image
    eyes = ((-0.032, 0.0, 0.0), (0.032, 0.0, 0.0))
    headless = Raycaster(gl_ctx, hmd, scene, RenderSettings())
    try:
        headless.render(q, eye_positions=eyes)
        ref = headless.read_image()
    finally:
        headless.release()

    def on_window() -> tuple[PresentTiming, Image8]:
        p = _window(size=(1080, 1920))
        try:
            rc = Raycaster(p.ctx, hmd, scene, RenderSettings())
            try:
                rc.render(q, eye_positions=eyes)
                return _shown(p.present(rc.output_texture, 41, readback=True))
            finally:
                rc.release()
        finally:
            p.close()

    timing, shown = fresh_thread(on_window)
    assert timing.rotation == "left"
    expect = rotate_image(ref, "left")
    mask = np.ones(shown.shape[:2], bool)
    mask[[0, 0, -1, -1], [0, -1, 0, -1]] = False
    diff = np.abs(shown.astype(int) - expect.astype(int))[mask]
    assert ref.std() > 10  # a real picture, not a blank frame
    assert diff.max() <= 1 and diff.mean() < 0.01, (diff.max(), diff.mean())
    assert int(shown[0, 0, 1]) == 41


@pytest.mark.realtime
def test_auto_goes_fullscreen_on_the_dk2_monitor_and_rotates(
    dk2_screen_env: str, fresh_thread: FreshThread
) -> None:
    """`--display auto` with an Oculus EDID connected and the one monitor in the DK2's mode (Xvfb names
    its output "screen", so the connector cannot line up): borderless fullscreen there, rotated left."""
    oculus = [EdidInfo("HDMI-A-1", "OVR", "Rift DK2")]

    def body() -> tuple[PresentTiming, Image8, Image8]:
        p = open_display("auto", edids=oculus)
        assert p is not None, "auto did not take the DK2-mode monitor"
        try:
            assert p.monitor is not None and p.monitor.name == "screen"
            assert "only monitor in the DK2's mode" in str(p.stats()["found_by"])
            assert p.framebuffer_size == (1080, 1920)
            img = _test_image(3)
            tex = p.ctx.texture((1920, 1080), 3, img.tobytes())
            timing, shown = _shown(p.present(tex, 200, readback=True))
            tex.release()
            return timing, shown, img
        finally:
            p.close()

    timing, shown, img = fresh_thread(body)
    assert timing.rotation == "left"
    ref = rotate_image(img, "left")
    mask = np.ones(shown.shape[:2], bool)
    mask[[0, 0, -1, -1], [0, -1, 0, -1]] = False
    np.testing.assert_array_equal(shown[mask], ref[mask])
    assert int(shown[0, 0, 1]) == 200


@pytest.mark.realtime
def test_probe_displays_for_doctor(x_env: str) -> None:
    info = probe_displays(edids=[])
    monitors = info["monitors"]
    assert info["display_server"] and isinstance(monitors, list) and monitors[0]["name"] == "screen"
    assert info["dk2_monitor"] is None and "no DK2" in str(info["why"])
    info = probe_displays(env={}, edids=[EdidInfo("HDMI-A-1", "OVR", "Rift DK2")])
    edids = info["oculus_edids"]
    assert not info["display_server"] and isinstance(edids, list) and edids[0]["vendor"] == "OVR"
