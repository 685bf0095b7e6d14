"""The live link through the fake hidapi: open-time features, keep-alive timing on a fake clock,
forbidden reports, unplug/replug with backoff, permission messages, and recording."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
from riftd.drivers.dk2 import codec
from riftd.drivers.dk2.features import Dk2Reports, dk2_reports
from riftd.drivers.dk2.link import Dk2Link

from riftd.core.sensor import SAMPLE_DTYPE, LinkState, Records, SensorError, SensorSource
from riftd.sim.dk2 import FakeClock, FakeHidDevice, FakeHidModule
from riftd.sim.dk2_capture import SynthResult, synth_capture

T0 = 1000.0


@pytest.fixture(scope="module")
def synth12() -> SynthResult:
    return synth_capture(None, "demo", 12.0, seed=8)


def _reports_of(res: SynthResult) -> list[bytes]:
    assert res.report_bytes is not None
    return [r.tobytes() for r in res.report_bytes]


def _state(link: Dk2Link) -> LinkState:
    """The link's state now (read through a call: it changes between reads)."""
    return link.state


def _rig(res: SynthResult) -> tuple[FakeClock, FakeHidDevice, Dk2Link]:
    clk = FakeClock(T0)
    dev = FakeHidDevice(_reports_of(res), res.features, clock=clk)
    link = Dk2Link(hid_module=FakeHidModule(dev), clock=clk, sleep=clk.sleep)
    return clk, dev, link


def _read_until(link: Dk2Link, clk: FakeClock, t_end: float, timeout: float = 0.05) -> Records:
    got = []
    while clk() < t_end:
        b = link.read(timeout)
        if b is not None:
            got.append(b.samples)
    return np.concatenate(got) if got else np.zeros(0, SAMPLE_DTYPE)


def _reports(link: Dk2Link) -> Dk2Reports:
    reports = dk2_reports(link.device)
    assert reports is not None
    return reports


def test_open_reads_the_features_and_streams(synth12: SynthResult) -> None:
    clk, dev, link = _rig(synth12)
    link.open()
    assert link.state == LinkState.CONNECTED and link.kind == "hid"
    assert dev.gets[:7] == [10, 19, 9, 2, 4, 3, 22] and 20 in dev.gets and dev.gets[-1] == 21
    d = link.device
    assert d.serial == synth12.uuid and d.manufacturer == "Oculus VR, Inc." and d.path == "/dev/hidraw7"
    assert (d.vendor_id, d.product_id) == (0x2833, 0x0021)
    r = _reports(link)
    assert r.display_info is not None and r.lens_distortion is not None and r.range is not None
    assert (
        r.display_info.resolution_y == 1080
        and r.lens_distortion.num_distortions == 2
        and r.range.accel_range_g == 4
    )
    assert (d.imu.accel_range_g, d.imu.gyro_range_dps, d.imu.sample_rate_hz) == (4.0, 2000.0, 1000.0)
    assert d.imu.host_calibration is None  # the DK2 calibrates itself (UseCalibration on)
    s = _read_until(link, clk, T0 + 2.0)
    np.testing.assert_allclose(s["accel"], synth12.encoded["accel"][: len(s)] * 1e-4)
    assert link.reports_read == link.stats.reports == len(s)
    assert np.all(np.diff(s["t_host_s"]) > 0) and s["t_host_s"][0] >= T0


def test_keepalive_every_3s_on_the_link_clock(synth12: SynthResult) -> None:
    clk, dev, link = _rig(synth12)
    link.open()
    _read_until(link, clk, T0 + 11.5)
    ka = [(t - T0, b) for t, b in dev.writes if t is not None and b[0] == 17]
    times = np.array([t for t, _ in ka])
    assert len(times) == 4 and times[0] == 0.0
    assert np.all(np.abs(np.diff(times) - 3.0) < 0.01)  # each read checks; one report is 1 ms here
    assert all(codec.decode_report(b) == codec.KeepAliveMux(in_report=11, interval_ms=10_000) for _, b in ka)
    # The fake firmware streams on because the keep-alive never lapsed: 11.5 s of samples arrived.
    assert link.stats.samples > 11_000


def test_forbidden_reports_are_refused_before_reaching_the_device(synth12: SynthResult) -> None:
    _clk, dev, link = _rig(synth12)
    link.open()
    before = len(dev.writes)
    for rid in (6, 8):
        with pytest.raises(SensorError, match=f"refusing to SET feature report {rid}"):
            link.set_feature(bytes([rid]) + bytes(codec.FEATURE_SIZES[rid] - 1))
    assert len(dev.writes) == before
    assert all(b[0] not in (6, 8) for _, b in dev.writes)


def test_unplug_replug_resumes_with_backoff(synth12: SynthResult) -> None:
    clk, dev, link = _rig(synth12)
    hooks: list[str] = []

    def failing(source: SensorSource) -> None:
        raise ZeroDivisionError("a failing hook is logged, the link carries on")

    assert link.add_connect_hook(lambda source: hooks.append("connect"))
    link.on_connect.append(failing)
    link.open()
    a = _read_until(link, clk, T0 + 1.0)
    dev.unplug()
    assert link.read(0.05) is None and _state(link) == LinkState.DISCONNECTED
    states = set()
    attempts_t: list[tuple[float, int]] = []
    for _ in range(40):  # ~4 s unplugged: attempts at 0.5, 1, 2, 5 s spacing, no busy loop
        link.read(0.1)
        states.add(link.state)
        if link.last_error and (not attempts_t or attempts_t[-1][1] != link._attempts):
            attempts_t.append((clk() - T0, link._attempts))
    assert LinkState.RECONNECTING in states and _state(link) != LinkState.CONNECTED
    assert link.last_error is not None and "no Oculus Rift DK2 found" in link.last_error
    assert 2 <= link._attempts <= 4
    dev.replug()
    b = _read_until(link, clk, clk() + 6.0)
    assert _state(link) == LinkState.CONNECTED and link.reconnects == 1 and link.disconnects == 1
    assert dev.open_count == 2 and len(b) > 1000
    assert hooks == ["connect", "connect"]
    # The timeline continues across the gap; the samples the headset took while away are counted lost.
    assert b["t_device_s"][0] > a["t_device_s"][-1]
    assert link.stats.samples == len(a) + len(b)


def test_permission_error_names_the_node_and_the_fix(synth12: SynthResult) -> None:
    """hid.pyx raises a bare OSError("open failed") for EACCES too; hidapi's error() says why."""
    _clk, dev, link = _rig(synth12)
    dev.permission_denied = True
    with pytest.raises(SensorError) as e:
        link.open()
    msg = str(e.value)
    assert ("/dev/hidraw7" in msg and "Permission denied" in msg) or "permission" in msg
    assert "70-riftd.rules" in msg and "udevadm control --reload-rules" in msg


def test_no_headset_and_lookalikes(synth12: SynthResult) -> None:
    clk = FakeClock()
    fake = FakeHidDevice([], manufacturer="VR-Tek", path=b"/dev/hidraw2", clock=clk)
    link = Dk2Link(hid_module=FakeHidModule(fake), clock=clk, sleep=clk.sleep)
    with pytest.raises(SensorError, match=r"no Oculus Rift DK2 found.*hidraw2: manufacturer 'VR-Tek'"):
        link.open()
    with pytest.raises(SensorError, match="no Oculus Rift DK2 found"):
        Dk2Link(hid_module=FakeHidModule(), clock=clk).open()


def test_config_is_fixed_when_calibration_is_off(synth12: SynthResult) -> None:
    feats = dict(synth12.features)
    feats[2] = codec.encode_report(codec.Config(flags=0x20, packet_interval=3))
    _clk, dev, link = _rig(synth12)
    dev.features = feats
    link.open()
    sets = [codec.decode_as(codec.Config, b) for _, b in dev.writes if b[0] == 2]
    assert len(sets) == 1 and sets[0].flags == 0x2C and sets[0].packet_interval == 0
    config = _reports(link).config
    assert config is not None and config.use_calibration
    assert link.device.imu.host_calibration is None  # turned on: the host must not apply it too


def test_record_to_writes_everything_read(synth12: SynthResult, tmp_path: Path) -> None:
    from riftd.drivers.usbmon import CaptureWriter, read_capture

    clk, _dev, link = _rig(synth12)
    link.open()
    w = CaptureWriter(tmp_path / "rec.pcapng")
    link.record_to(w)
    s = _read_until(link, clk, T0 + 4.0)
    w.close()
    cap = read_capture(tmp_path / "rec.pcapng")
    assert cap.n_in == w.counts["in"] == link.reports_read == len(s)
    assert cap.feature_reports()[19] == synth12.features[19]  # open-time reads were written too
    assert sum(p.kind == "set" and p.report_id == 17 for p in cap.features) == 2  # at 0 s and 3 s
    np.testing.assert_allclose(cap.in_t_host_s, s["t_host_s"], atol=1e-9)


def test_recording_marks_an_unplug(synth12: SynthResult, tmp_path: Path) -> None:
    from riftd.drivers.usbmon import CaptureWriter, read_capture

    clk, dev, link = _rig(synth12)
    link.open()
    with CaptureWriter(tmp_path / "rec.pcapng") as w:
        link.record_to(w)
        _read_until(link, clk, T0 + 1.0)
        dev.unplug()
        _read_until(link, clk, T0 + 2.0)
        dev.replug()
        _read_until(link, clk, T0 + 5.0)
    cap = read_capture(tmp_path / "rec.pcapng")
    assert cap.counts.in_errors == 1 and link.reconnects == 1
    assert cap.n_in == link.reports_read
    # The reconnect re-read the features: two rounds of GETs in the recording.
    assert sum(p.kind == "get" and p.report_id == 19 for p in cap.features) == 2


def test_reader_thread_and_control_thread_share_the_link(synth12: SynthResult) -> None:
    """read() on one thread; get/set_feature, stats, state, device and clock from another."""
    _clk, dev, link = _rig(synth12)
    link.open()
    errors: list[Exception] = []
    stop = threading.Event()

    def control() -> None:
        try:
            while not stop.is_set():
                assert link.get_feature(4)[0] == 4
                link.set_feature(codec.encode_report(codec.Display(brightness=255)))
                _ = (link.stats.samples, link.state, link.device.serial, link.clock())
        except Exception as exc:  # surfaced below
            errors.append(exc)

    t = threading.Thread(target=control)
    t.start()
    try:
        n = 0
        while n < 3000:
            b = link.read(0.01)
            n += len(b) if b is not None else 0
    finally:
        stop.set()
        t.join(5)
    assert not errors and link.stats.samples >= 3000
    assert any(b[0] == 13 for _, b in dev.writes)


def test_device_nodes_for_both_hidapi_backends() -> None:
    from riftd.drivers import discovery

    assert discovery.hidraw_node(b"/dev/hidraw4") == "/dev/hidraw4"
    assert discovery.hidraw_node(b"0003:000a:00") == "/dev/bus/usb/003/010"  # libusb backend path
    assert discovery.hidraw_node(b"IOService:/AppleACPI") is None


def test_fake_device_serves_a_capture_like_replay_does(repo_root: Path) -> None:
    """The same capture through the live link (fake hidapi) and through replay gives the same samples."""
    from riftd.drivers.dk2.replay import ReplaySource

    demo = repo_root / "riftd" / "data" / "demo.pcapng"
    clk = FakeClock(T0)
    dev = FakeHidDevice.from_capture(demo, clock=clk)
    link = Dk2Link(hid_module=FakeHidModule(dev), clock=clk, sleep=clk.sleep)
    link.open()
    live = _read_until(link, clk, T0 + 10.5)
    src = ReplaySource(demo, speed=0, max_batch=10_000)
    src.open()
    batch = src.read()
    assert batch is not None
    rep = batch.samples
    assert len(live) == len(rep) == 10_000
    for k in ("t_device_s", "sample_count", "accel", "gyro", "mag", "temperature_c"):
        np.testing.assert_array_equal(live[k], rep[k])
    assert link.device.serial == src.device.serial


def test_accel_range_is_set_read_back_and_restored_at_close(synth12: SynthResult) -> None:
    clk = FakeClock(T0)
    dev = FakeHidDevice(_reports_of(synth12), synth12.features, clock=clk)
    link = Dk2Link(hid_module=FakeHidModule(dev), clock=clk, sleep=clk.sleep, accel_range_g=8)
    found = dev.features[4]
    assert codec.decode_as(codec.Range, found).accel_range_g == 4  # the DK2's power-on range
    link.open()
    assert codec.decode_as(codec.Range, dev.features[4]).accel_range_g == 8  # sent...
    rng_read = _reports(link).range
    assert rng_read is not None and rng_read.accel_range_g == 8  # ... and read back into the device info
    assert link.device.imu.accel_range_g == 8.0  # where the tracker's clip level comes from
    assert dev.gets.count(4) == 2
    rng = codec.decode_as(codec.Range, dev.features[4])
    assert (rng.gyro_range_dps, rng.mag_range_mgauss) == (2000, 4000)  # the other ranges kept
    link.close()
    assert dev.features[4] == found  # restored at exit, like the Display report


def test_accel_range_already_right_sends_nothing(synth12: SynthResult) -> None:
    clk = FakeClock(T0)
    dev = FakeHidDevice(_reports_of(synth12), synth12.features, clock=clk)
    link = Dk2Link(hid_module=FakeHidModule(dev), clock=clk, sleep=clk.sleep, accel_range_g=4)
    link.open()
    link.close()
    assert not [b for b in dev.sets if b[0] == 4]
