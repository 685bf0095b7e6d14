"""The latency tester switch behind ``SensorSource.latency_tester()``: ReadPixel on for a run, the
user's Display report put back byte for byte, failures reported instead of raised. No window needed."""

from __future__ import annotations

from riftd.drivers.dk2.codec import Display, decode_as
from riftd.drivers.dk2.link import Dk2Link
from riftd.drivers.dk2.replay import ReplaySource

from riftd.core import paths
from riftd.daemon.present_stage import PresentStage
from riftd.sim.dk2 import FakeHidModule
from riftd.sim.latency_headset import FakeHeadset, HidFeatures


def test_dk2_link_switches_read_pixel_on_and_restores_the_exact_report():
    headset = FakeHeadset(delay_s=0.013)
    before = bytes(headset.features[13])
    link = Dk2Link(hid_module=FakeHidModule(headset))
    link.open()
    try:
        assert link.capabilities.latency_tester
        switch = link.latency_tester()
        assert switch.enable() and headset.read_pixel and switch.error is None
        assert switch.enable()  # already on (a reconnect re-enables): nothing to change, still fine
        switch.restore()
        assert bytes(headset.features[13]) == before and not headset.read_pixel
        sets = [decode_as(Display, s).read_pixel for s in headset.sets if s[0] == 13]
        assert sets == [True, False]  # one SET on, one SET back: the second enable wrote nothing
    finally:
        link.close()


def test_a_failing_device_is_reported_not_raised():
    class Unplugged(HidFeatures):
        def get_feature(self, report_id):
            raise OSError("unplugged")

    switch = Unplugged(None).latency_tester()
    assert switch.enable() is False and "Display report 13" in switch.error
    switch.restore()  # nothing was changed: nothing to put back, no error


def test_sources_without_a_tester_offer_none_and_the_stage_goes_on():
    replay = ReplaySource(paths.bundled_capture(), speed=0.0)
    assert not replay.capabilities.latency_tester and replay.latency_tester() is None

    class Bare:  # claims a tester but offers no switch: the stage logs it and keeps presenting
        capabilities = Dk2Link.capabilities

    stage = PresentStage("auto", Bare())
    stage.on_open()
    assert stage.tracker is not None and stage.stats()["latency"]["matched"] == 0
    stage.close()
