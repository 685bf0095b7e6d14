"""A recording made by the live path while serving equals its source, packet for packet (the fake
HID device plays the headset, serving the bundled capture's IN reports), and the live path goes
through an unplug. The fake headset paces its reports by the wall clock, so these run in real time;
they assert on counts and orderings, and each wait has a hang guard."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from riftd.drivers.dk2.link import Dk2Link

from riftd.api.server import Server
from riftd.core import paths
from riftd.core.contracts import FrameRecord
from riftd.core.sensor import SampleBatch
from riftd.daemon.config import Config
from riftd.daemon.pipeline import Pipeline
from riftd.sim import dk2 as fake
from tests.support.daemon import RawClientFactory

HANG_GUARD_S = 120.0

pytestmark = pytest.mark.realtime


def wait_for(pred: Callable[[], bool], what: str, hang_guard_s: float = 60.0) -> None:
    """Poll a condition nothing signals (a link state, a counter), bounded by the hang guard."""
    deadline = time.monotonic() + hang_guard_s
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def test_recording_while_serving_is_lossless(
    config: Config, tmp_path: Path, sock_path: Path, raw_client: RawClientFactory
) -> None:
    from riftd.drivers.usbmon import CaptureWriter, read_capture

    source = read_capture(paths.bundled_capture())
    want = source.in_payloads()
    device = fake.FakeHidDevice.from_capture(paths.bundled_capture())
    link = Dk2Link(hid_module=fake.FakeHidModule(device))
    writer = CaptureWriter(tmp_path / "rec.pcapng")
    link.record_to(writer)  # as `riftd run --record` does: before the link opens
    served_all = threading.Event()

    class AllRead:
        def on_batch(self, batch: SampleBatch) -> None:
            if link.reports_read >= len(want):  # the fake headset has served every report
                served_all.set()

    p = Pipeline(link, config, realtime=True, observers=[AllRead()])  # tracking only: the recording is tested
    p.start()
    srv = Server(p, sock_path)
    srv.start()
    try:
        c = raw_client(sock_path)
        deadline = time.monotonic() + HANG_GUARD_S
        while not served_all.wait(
            0.02
        ):  # clients keep asking meanwhile (an error before the first sample is fine)
            assert time.monotonic() < deadline, "the fake headset's reports never all arrived"
            c.request("pose")
        st = c.call("status")
        assert st["source"] == "hid" and st["state"] == "connected" and st["samples"] > 0
        assert "recording" in st
    finally:
        srv.stop()
        p.stop()
        p.join(30)
        writer.close()
    got = read_capture(tmp_path / "rec.pcapng").in_payloads()
    assert len(got) == len(want)
    assert got == want  # byte for byte, in order


class Counts:
    """Observer: samples and frames as they happen, with an event once each passes a mark."""

    def __init__(self) -> None:
        self.samples = 0
        self.frames = 0
        self.marks: list[tuple[int, int, threading.Event]] = []

    def at(self, samples: int, frames: int) -> threading.Event:
        event = threading.Event()
        self.marks.append((samples, frames, event))
        return event

    def _check(self) -> None:
        for samples, frames, event in self.marks:
            if self.samples >= samples and self.frames >= frames:
                event.set()

    def on_batch(self, batch: SampleBatch) -> None:
        self.samples += len(batch)
        self._check()

    def on_frame(self, record: FrameRecord) -> None:
        self.frames += 1
        self._check()


def test_unplug_and_replug_while_serving(
    config: Config, sock_path: Path, raw_client: RawClientFactory
) -> None:
    """The live path through an unplug: status says so, no frames are made while the headset is
    gone, and samples flow again after the replug."""
    device = fake.FakeHidDevice.from_synth("yaw_sweep", seconds=1.0, loop=True)
    link = Dk2Link(hid_module=fake.FakeHidModule(device), backoff_s=(0.05, 0.1))
    reconnected = threading.Event()
    link.on_connect.append(lambda _link: reconnected.set() if link.disconnects else None)
    counts = Counts()
    first = counts.at(samples=100, frames=3)
    p = Pipeline(link, config, realtime=True, observers=[counts])
    p.start()
    srv = Server(p, sock_path)
    srv.start()
    try:
        c = raw_client(sock_path)
        assert first.wait(HANG_GUARD_S), "no samples and frames"
        assert c.call("status")["samples"] > 100
        device.unplug()
        wait_for(lambda: c.call("status")["state"] in ("disconnected", "reconnecting"), "the unplug to show")
        frames_gone, samples_gone = p.frames, p.samples_fed
        # a stretch with the headset away: until a reconnect attempt has failed
        wait_for(lambda: not str(link.last_error).startswith("lost the DK2"), "a failed reconnect attempt")
        assert p.frames <= frames_gone + 1  # at most the frame that was in flight
        assert p.samples_fed == samples_gone
        after = counts.at(samples=counts.samples + 100, frames=counts.frames + 3)
        device.replug()
        assert reconnected.wait(HANG_GUARD_S), "the link never reconnected"
        assert after.wait(HANG_GUARD_S), "no samples and frames after the replug"
        wait_for(lambda: c.call("status")["state"] == "connected", "status to say connected")
        assert p.samples_fed > samples_gone + 100 and p.frames > frames_gone + 2
        assert link.reconnects >= 1 or device.open_count >= 2
    finally:
        srv.stop()
        p.stop()
        p.join(30)
