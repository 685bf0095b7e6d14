"""The FrameID loop end to end: Xvfb window -> fake headset echoing the presented pixel -> latency.

The fake headset (riftd.sim.latency_headset.FakeHeadset) has its own drifting microsecond clock and starts
the scan-out of each delivered frame a chosen delay after it was presented; riftd must measure that delay
through its clock estimate within 1 ms, with ReadPixel switched on for the run and restored after it.
"""

from __future__ import annotations

import numpy as np
import pytest
from riftd.drivers.dk2.codec import Display, decode_as
from riftd.render.present import open_display

from riftd.core.sensor import SensorSource
from riftd.latency import LatencyTracker
from riftd.sim.latency_headset import FakeHeadset
from riftd.sim.latency_loop import latency_loop
from tests.latency.helpers import num, obj
from tests.support.xvfb import FreshThread

pytestmark = pytest.mark.realtime  # a window under Xvfb, presenting in real time


def _run_loop(
    headset: FakeHeadset, seconds: float, source: SensorSource | None = None
) -> tuple[LatencyTracker, dict[int, int]]:
    presenter = open_display("window", size=(216, 384))  # small: llvmpipe keeps up with 75 Hz
    assert presenter is not None
    try:
        img = np.full((1080, 1920, 3), 90, np.uint8)
        tex = presenter.ctx.texture((1920, 1080), 3, img.tobytes())
        try:
            return latency_loop(presenter, headset, tex, seconds=seconds, source=source)
        finally:
            tex.release()
    finally:
        presenter.close()


@pytest.mark.parametrize("delay_ms", [5.0, 13.0, 30.0])
def test_measured_latency_matches_the_injected_scan_out_delay(
    x_env: str, fresh_thread: FreshThread, delay_ms: float
) -> None:
    headset = FakeHeadset(delay_s=delay_ms * 1e-3, skew=120e-6)
    before = headset.features[13]
    tracker, delivered = fresh_thread(_run_loop, headset, 2.0)
    # ReadPixel was on during the run and the previous Display report is back.
    sets = [decode_as(Display, s) for s in headset.sets if s[0] == 13]
    assert [d.read_pixel for d in sets] == [True, False]
    assert headset.features[13] == before
    # The green that went out is the frame counter.
    assert len(delivered) > 60 and all(g == i % 256 for i, g in delivered.items())
    m = tracker.matches()
    stats = tracker.stats()
    c = obj(stats["counters"])
    # Every frame the panel showed is matched; frames it replaced before a vsync (presented less than half
    # a period after the previous one, when the loop caught up after a stall) are counted as not shown.
    assert headset.panel is not None
    shown = len(headset.panel.shown)
    # (A frame first seen right after vsyncs whose reports were all lost is counted, not measured.)
    # A frame whose only vsync no received report carried (the reader lost >= 13 reports) is invisible.
    hidden = num(c["vsyncs_unreported"])
    matched, ambiguous = num(stats["matched"]), num(c["ambiguous_matches"])
    assert shown - 2 - hidden <= matched + ambiguous <= shown, c
    assert matched + ambiguous + num(c["frames_not_shown"]) >= len(delivered) - 3, c
    assert matched > 0.7 * shown, c
    assert num(c["unmatched_vsyncs"]) <= 1, c  # only the stream's state before the first vsync
    settled = m[m["t_vsync_device_s"] > m["t_vsync_device_s"][0] + 0.5]  # after the clock fit settled
    err = settled["present_to_vsync_s"] - delay_ms * 1e-3
    assert np.all(np.abs(err) < 1e-3), (err.min(), err.max(), stats["clock"])
    assert num(obj(obj(stats["stages"])["present_to_vsync_ms"])["p50"]) == pytest.approx(delay_ms, abs=1.0)
    # Motion-to-photon adds the render path and half the scan-out on top of the injected delay.
    assert num(stats["p50"]) > delay_ms + 6.5


def test_loop_through_the_live_link(x_env: str, fresh_thread: FreshThread) -> None:
    """The same loop through Dk2Link on a FakeHidModule: keep-alive, feature reads, ReadPixel via
    the link's get_feature/set_feature, restored before the link closes."""
    from riftd.drivers.dk2.link import Dk2Link

    from riftd.sim.dk2 import FakeHidModule

    headset = FakeHeadset(delay_s=0.013)
    before = headset.features[13]
    link = Dk2Link(hid_module=FakeHidModule(headset))
    link.open()
    try:
        tracker, _ = fresh_thread(_run_loop, headset, 2.5, link)
    finally:
        link.close()
    assert headset.features[13] == before
    assert [decode_as(Display, s).read_pixel for s in headset.sets if s[0] == 13] == [True, False]
    m = tracker.matches()
    settled = m[m["t_vsync_device_s"] > m["t_vsync_device_s"][0] + 0.5]
    assert len(settled) > 20, tracker.stats()["counters"]  # llvmpipe on shared cores: often fewer than 75 fps
    err = settled["present_to_vsync_s"] - 0.013
    assert np.all(np.abs(err) < 1e-3), (err.min(), err.max())
