"""The latency stage: presented frames go to the frame log and the latency tracker, the latency tester
is switched on after each (re)connect and put back at the end, and a bad frame log is named."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from riftd.drivers.dk2.latency_tester import ReadPixelSwitch
from riftd.drivers.dk2.link import Dk2Link

from riftd.core.contracts import FrameRecord
from riftd.core.errors import UserError
from riftd.core.sensor import LatencyTester, LinkState, SourceCapabilities
from riftd.daemon.latency_stage import LatencyStage
from riftd.daemon.present import PresentStage
from riftd.latency import read_frame_log
from riftd.sim.dk2 import FakeHidModule
from riftd.sim.latency_headset import FakeHeadset

LIVE = SourceCapabilities(feature_reports=True, latency_tester=True, reconnects=True)


class _Unplugged:
    """A live source whose Display report cannot be read (unplugged): ReadPixel cannot be switched on."""

    capabilities = LIVE

    def clock(self) -> float:
        return 0.0

    def get_feature(self, report_id: int) -> bytes:
        raise OSError("unplugged")

    def set_feature(self, data: bytes) -> None:
        raise OSError("unplugged")

    def latency_tester(self) -> LatencyTester | None:
        return ReadPixelSwitch(self)


def test_the_stage_takes_the_present_timing_from_a_render_process(tmp_path: Path) -> None:
    """With the raycaster in its own process the window lives there; the stages get its timing."""
    source = _Unplugged()
    stage = PresentStage("auto", source)
    latency = LatencyStage(source, display=stage.display, frame_log=tmp_path / "f.frames.jsonl")
    latency.on_open()  # logged: latency just stays empty
    rec = FrameRecord(index=300, t=10.0, t_sample=4.2, latch_to_dispatch_ms=0.5)
    out = stage.fields(
        rec,
        {
            "presented": True,
            "t_present": 10.0125,
            "present_ms": 3.0,
            "missed_vsync": 1,
            "display": {"presented": 1, "missed_vsync": 1},
        },
    )
    assert out.get("presented") and out.get("missed_vsync") == 1 and out.get("frame_id") == 44
    assert out.get("pose_to_dispatch_ms") == pytest.approx(0.5)
    assert out.get("dispatch_to_present_ms") == pytest.approx(12.0)
    assert "latency" not in out and rec.latency is None  # set only when the frame's vsync is matched
    rec.update(out)
    latency.on_rendered(rec, None)
    quiet = FrameRecord(index=301, t=10.1)
    assert stage.fields(quiet, {"presented": False}) == {"presented": False}
    quiet.update({"presented": False})
    latency.on_rendered(quiet, None)  # not presented: not logged
    latency.close()
    assert stage.stats()["display"] == {"presented": 1, "missed_vsync": 1}
    lat = latency.stats()["latency"]
    assert isinstance(lat, dict) and lat["matched"] == 0
    frames, _ = read_frame_log(tmp_path / "f.frames.jsonl")
    assert [f.index for f in frames] == [300] and frames[0].t_imu_device_s == 4.2
    # no dispatch time on the record: the pose time plus the frame loop's latch-to-dispatch
    assert frames[0].t_dispatch_host_s == pytest.approx(10.0005)


@pytest.mark.realtime
def test_readpixel_is_switched_on_again_after_a_replug() -> None:
    """A replugged DK2 powers up with its Display defaults: Dk2Link's on_connect hook turns ReadPixel on
    again, the latency clock fit restarts, and at the end the user's original report is put back."""
    headset = FakeHeadset(delay_s=0.01)
    before = headset.features[13]
    link = Dk2Link(hid_module=FakeHidModule(headset), backoff_s=(0.05,))
    stage = LatencyStage(link, display="auto", measure_latency=True)
    tracker = stage.tracker
    assert tracker is not None
    link.open()
    stage.on_open()  # the pipeline's call after open: idempotent with the hook's
    assert headset.read_pixel and tracker.resets == 0

    def read_until(state: LinkState, hang_guard_s: float = 5.0) -> bool:
        """Read (as the reader thread does) until the link reaches ``state``."""
        t_end = time.monotonic() + hang_guard_s
        while time.monotonic() < t_end:
            batch = link.read(timeout_s=0.02)
            if batch is not None:
                stage.on_batch(batch)
            if link.state == state:
                return True
        return False

    try:
        assert read_until(LinkState.CONNECTED)
        headset.unplug()
        assert read_until(LinkState.RECONNECTING) or link.state == LinkState.DISCONNECTED
        headset.features[13] = before  # power cycle: ReadPixel off again
        headset.replug()
        assert read_until(LinkState.CONNECTED)
        assert headset.read_pixel, "ReadPixel not switched on after the reconnect"
        assert tracker.resets == 1
    finally:
        stage.close()
        link.close()
    assert headset.features[13] == before


def test_the_stage_leaves_the_headset_alone_without_a_display_and_names_a_bad_frame_log(
    tmp_path: Path,
) -> None:
    source = _Unplugged()
    assert LatencyStage(source, display="none").tracker is None  # --display none: ReadPixel is not touched
    assert LatencyStage(source, display="auto").tracker is not None
    with pytest.raises(UserError, match="frame log"):
        LatencyStage(source, display="auto", frame_log=tmp_path / "missing-dir" / "run.frames.jsonl")
