"""The fake DK2 with live reports (``FakeHeadset``, the FrameID loop's preset of ``FakeHidDevice``), on a
FakeClock: the echo timed by its own device clock, hidraw's 64-report queue, the command keep-alive and
ReadPixel, as the headset and the kernel do them."""

from __future__ import annotations

import pytest
from riftd.drivers.dk2 import codec

from riftd.sim.dk2 import FakeClock, FakeHidDevice
from riftd.sim.latency_headset import FakeHeadset


def _headset(clock: FakeClock, read_pixel: bool = True, delay_s: float = 0.007) -> FakeHeadset:
    h = FakeHeadset(delay_s=delay_s, clock=clock, skew=0.0, min_delay_s=0.0)
    h.open()
    h.set_nonblocking(True)
    if read_pixel:
        display = codec.decode_as(codec.Display, h.features[13])
        h.features[13] = codec.encode_report(display.with_flags(read_pixel=True))
    return h


def _read(h: FakeHidDevice, timeout_ms: int = 0) -> codec.TrackerReport | None:
    data = h.read(64, timeout_ms)
    return codec.decode_as(codec.TrackerReport, bytes(data)) if data else None


def test_echo_follows_the_device_clock_not_the_reading_thread() -> None:
    """A report queued before the host said what it presented still carries the frame from the report's
    own tick on, as the headset's would."""
    clock = FakeClock(100.0)
    h = _headset(clock)
    t_present = clock()
    clock.advance(0.030)  # 30 reports are due, none read yet: this thread was off the CPU
    first = _read(h)
    h.delivered(green=77, t_present_host=t_present)  # told late, after the reports were due
    reps = [first] + [_read(h) for _ in range(29)]
    assert all(r is not None for r in reps)
    ticks = [r.timestamp_us for r in reps if r is not None]
    ids = [r.frame_id for r in reps if r is not None]
    assert ticks == sorted(ticks) and len(set(ticks)) == 30
    assert h.device_clock is not None
    t_vsync_us = round((h.device_clock.device(t_present) + 0.007) * 1e6)
    assert all(fid == 77 for fid, t in zip(ids, ticks, strict=True) if t >= t_vsync_us)
    assert all(fid == 0 for fid, t in zip(ids, ticks, strict=True) if t < t_vsync_us)
    assert h.dropped == 0 and h.late_deliveries == 0
    clock.advance(0.5)  # far behind: hidraw keeps the newest 64, the rest is counted
    h.read(64)
    assert h.dropped > 400 and h.queued <= h.QUEUE


def test_a_reader_behind_loses_the_oldest_reports_and_the_counter_shows_the_gap() -> None:
    clock = FakeClock(100.0)
    h = _headset(clock)
    a = _read(h, 5)  # a blocking read on a FakeClock waits for the first report without sleeping
    assert a is not None
    clock.advance(0.1005)  # 100 more reports emitted (half a tick to spare), 64 kept
    rest = []
    while (r := _read(h)) is not None:
        rest.append(r)
    assert len(rest) == h.QUEUE and h.dropped == 100 - h.QUEUE
    assert rest[0].sample_count - a.sample_count == 100 - h.QUEUE + 1  # the dropped ones are a gap
    assert [r.sample_count for r in rest] == list(range(rest[0].sample_count, rest[0].sample_count + h.QUEUE))


def test_reports_stop_when_the_keepalive_expires_and_resume_after_one() -> None:
    clock = FakeClock(100.0)
    h = _headset(clock)
    clock.advance(0.005)
    assert _read(h) is not None
    clock.advance(10.5)  # the default KeepAliveMux interval is 10 s: no SET since the open
    assert _read(h, 50) is None
    h.send_feature_report(codec.encode_report(codec.KeepAliveMux(in_report=11, interval_ms=10_000)))
    clock.advance(0.002)
    assert _read(h) is not None


def test_frame_id_reads_zero_while_read_pixel_is_off() -> None:
    clock = FakeClock(50.0)
    h = _headset(clock, read_pixel=False, delay_s=0.0)
    h.delivered(green=9, t_present_host=clock())
    clock.advance(0.01)
    reps = [r for r in iter(lambda: _read(h), None)]
    assert reps and all(r.frame_id == 0 for r in reps)
    assert reps[-1].frame_count == 1  # the vsync happened; only the pixel is not read
    display = codec.decode_as(codec.Display, h.features[13])
    h.send_feature_report(codec.encode_report(display.with_flags(read_pixel=True)))
    clock.advance(0.003)
    reps = [r for r in iter(lambda: _read(h), None)]
    assert reps and all(r.frame_id == 9 for r in reps)


def test_captured_reports_are_served_one_per_read_moving_a_fake_clock() -> None:
    clock = FakeClock(10.0)
    reports = [codec.encode_report(codec.TrackerReport(num_samples=1, sample_count=k)) for k in range(3)]
    dev = FakeHidDevice(reports, clock=clock, report_period_s=0.002)
    dev.open()
    got = [codec.decode_as(codec.TrackerReport, bytes(dev.read(64))).sample_count for _ in range(3)]
    assert got == [0, 1, 2] and clock() == pytest.approx(10.006)
    assert dev.read(64, 20) == [] and clock() == pytest.approx(
        10.026
    )  # the end: a blocking read waits its timeout


def test_the_feature_port_treats_hidapis_minus_one_as_a_failure() -> None:
    from riftd.core.sensor import SensorError
    from riftd.sim.latency_headset import HidFeatures

    h = _headset(FakeClock(100.0))
    port = HidFeatures(h)
    display = h.features[13]
    port.set_feature(display)
    h.fail_set_ids = {13}
    with pytest.raises(SensorError, match="SET feature report 13 failed: hidapi returned -1"):
        port.set_feature(display)
