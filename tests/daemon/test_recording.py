"""A recording made by the live path while serving equals its source, packet for packet (the fake
HID device plays the headset, serving the bundled capture's IN reports)."""

from __future__ import annotations

import time

import pytest

from riftd.api.server import Server
from riftd.core import paths
from riftd.daemon.pipeline import Pipeline

fake = pytest.importorskip("riftd.sim.dk2")
link_mod = pytest.importorskip("riftd.drivers.dk2.link")


def test_recording_while_serving_is_lossless(config, tmp_path, sock_path, raw_client):
    from riftd.drivers.usbmon import CaptureWriter, read_capture

    source = read_capture(paths.bundled_capture())
    want = source.in_payloads()
    device = fake.FakeHidDevice.from_capture(paths.bundled_capture())
    link = link_mod.Dk2Link(hid_module=fake.FakeHidModule(device))
    writer = CaptureWriter(tmp_path / "rec.pcapng")
    link.record_to(writer)  # as `riftd run --record` does: before the link opens
    p = Pipeline(link, config, realtime=True)  # tracking only: the recording path is what is tested
    p.start()
    srv = Server(p, sock_path)
    srv.start()
    try:
        c = raw_client(sock_path)
        deadline = time.monotonic() + 120
        while link.reports_read < len(want):  # the fake headset has served every report
            assert time.monotonic() < deadline, "the fake headset's reports never all arrived"
            c.request("pose")  # clients keep asking meanwhile (an error before the first sample is fine)
            time.sleep(0.02)
        st = c.call("status")
        assert st["source"] == "hid" and st["state"] == "connected" and st["samples"] > 0
    finally:
        srv.stop()
        p.stop()
        p.join(30)
        writer.close()
    got = read_capture(tmp_path / "rec.pcapng").in_payloads()
    assert len(got) == len(want)
    assert got == want  # byte for byte, in order


def test_unplug_and_replug_while_serving(config, sock_path, raw_client):
    """The live path through an unplug: status says so, no frames are made while the headset is
    gone, and samples flow again after the replug."""
    device = fake.FakeHidDevice.from_synth("yaw_sweep", seconds=1.0, loop=True)
    link = link_mod.Dk2Link(hid_module=fake.FakeHidModule(device), backoff_s=(0.05, 0.1))
    p = Pipeline(link, config, realtime=True)
    p.start()
    srv = Server(p, sock_path)
    srv.start()

    def wait(pred, what):
        deadline = time.monotonic() + 60
        while not pred():
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            time.sleep(0.01)

    try:
        c = raw_client(sock_path)
        wait(lambda: c.call("status")["samples"] > 100 and p.frames > 2, "first samples and frames")
        device.unplug()
        wait(lambda: c.call("status")["state"] in ("disconnected", "reconnecting"), "the unplug to show")
        frames_gone, samples_gone = p.frames, p.samples_fed
        time.sleep(0.3)  # not an assert on time: just a stretch with the headset away
        assert p.frames <= frames_gone + 1  # at most the frame that was in flight
        assert p.samples_fed == samples_gone
        device.replug()
        wait(
            lambda: c.call("status")["state"] == "connected" and p.samples_fed > samples_gone + 100,
            "samples after the replug",
        )
        wait(lambda: p.frames > frames_gone + 2, "frames after the replug")
        assert link.reconnects >= 1 or device.open_count >= 2
    finally:
        srv.stop()
        p.stop()
        p.join(30)
