"""The latency tester switch behind ``SensorSource.latency_tester()``: ReadPixel on for a run, the
user's Display report put back byte for byte, failures reported instead of raised. No window needed."""

from __future__ import annotations

from riftd.drivers.dk2.codec import Display, decode_as
from riftd.drivers.dk2.latency_tester import ReadPixelSwitch
from riftd.drivers.dk2.link import Dk2Link
from riftd.drivers.dk2.replay import ReplaySource

from riftd.core import paths
from riftd.core.sensor import LatencyTester
from riftd.daemon.latency_stage import LatencyStage
from riftd.sim.dk2 import FakeHidModule
from riftd.sim.latency_headset import FakeHeadset


def _read_pixel(headset: FakeHeadset) -> bool:
    """ReadPixel as the headset has it now (a fresh read: the switch changes it behind the test's back)."""
    return bool(headset.read_pixel)


def test_dk2_link_switches_read_pixel_on_and_restores_the_exact_report() -> None:
    headset = FakeHeadset(delay_s=0.013)
    before = bytes(headset.features[13])
    link = Dk2Link(hid_module=FakeHidModule(headset))
    link.open()
    try:
        assert link.capabilities.latency_tester
        switch = link.latency_tester()
        assert switch is not None
        assert switch.enable() and _read_pixel(headset) and switch.error is None
        assert switch.enable()  # already on (a reconnect re-enables): nothing to change, still fine
        switch.restore()
        assert bytes(headset.features[13]) == before and not _read_pixel(headset)
        sets = [decode_as(Display, s).read_pixel for s in headset.sets if s[0] == 13]
        assert sets == [True, False]  # one SET on, one SET back: the second enable wrote nothing
    finally:
        link.close()


def test_a_failing_device_is_reported_not_raised() -> None:
    class Unplugged:
        def get_feature(self, report_id: int) -> bytes:
            raise OSError("unplugged")

        def set_feature(self, data: bytes) -> None:
            raise OSError("unplugged")

    switch = ReadPixelSwitch(Unplugged())
    assert switch.enable() is False and "Display report 13" in str(switch.error)
    switch.restore()  # nothing was changed: nothing to put back, no error


def test_sources_without_a_tester_offer_none_and_the_stage_goes_on() -> None:
    replay = ReplaySource(paths.bundled_capture(), speed=0.0)
    assert not replay.capabilities.latency_tester and replay.latency_tester() is None

    class Bare:  # claims a tester but offers no switch: the stage logs it and keeps presenting
        capabilities = Dk2Link.capabilities

        def latency_tester(self) -> LatencyTester | None:
            return None

    stage = LatencyStage(Bare(), display="auto")
    stage.on_open()
    lat = stage.stats()["latency"]
    assert stage.tracker is not None and isinstance(lat, dict) and lat["matched"] == 0
    stage.close()
