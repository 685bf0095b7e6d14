"""The sensor interface's declared seams: connect hooks and recordable sources, as callers use them."""

from __future__ import annotations

from pathlib import Path

from riftd.drivers.dk2.link import Dk2Link
from riftd.drivers.dk2.replay import ReplaySource
from riftd.drivers.usbmon import BackgroundCaptureWriter, CaptureWriter

from riftd.core.sensor import CaptureSink, RecordableSource, SensorSource
from riftd.sim.dk2 import FakeClock, FakeHidDevice, FakeHidModule


def test_the_live_link_records_and_a_replay_does_not() -> None:
    link = Dk2Link(hid_module=FakeHidModule())
    assert isinstance(link, RecordableSource)
    assert not isinstance(ReplaySource("unused.pcapng"), RecordableSource)


def test_connect_hooks_run_after_each_open_and_a_source_without_connects_says_so() -> None:
    clk = FakeClock()
    dev = FakeHidDevice.from_synth("still", 0.1, clock=clk)
    link = Dk2Link(hid_module=FakeHidModule(dev), clock=clk, sleep=clk.sleep)
    seen: list[SensorSource] = []
    assert link.add_connect_hook(seen.append)
    link.open()
    assert seen == [link]
    link.close()
    assert not ReplaySource("unused.pcapng").add_connect_hook(seen.append)


def test_the_recorders_are_capture_sinks_and_report_status(tmp_path: Path) -> None:
    clk = FakeClock()
    dev = FakeHidDevice.from_synth("still", 0.1, clock=clk)
    link = Dk2Link(hid_module=FakeHidModule(dev), clock=clk, sleep=clk.sleep)
    plain: CaptureSink = CaptureWriter(tmp_path / "a.pcapng")
    link.record_to(plain)
    assert link.recording_status() is None  # a plain writer keeps no report of its own
    background = BackgroundCaptureWriter(CaptureWriter(tmp_path / "b.pcapng"))
    sink: CaptureSink = background
    link.record_to(sink)
    link.open()
    status = link.recording_status()
    assert status is not None and status["path"] == str(tmp_path / "b.pcapng") and status["error"] is None
    link.record_to(None)
    link.close()
    assert background.close() is None
    assert background.counts["get"] > 0  # the open-time feature reads went to the recording
