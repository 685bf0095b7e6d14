"""A recording made by the live path while serving equals its source, packet for packet (the fake
HID device plays the headset, serving the bundled capture's IN reports)."""

from __future__ import annotations

import time

import pytest

from riftd import paths
from riftd.pipeline import Pipeline
from riftd.server import Server

fake = pytest.importorskip("riftd.drivers.dk2.fake")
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
