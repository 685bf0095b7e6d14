"""The fake headset times its FrameID echo by its own device clock: a report queued before the host
said what it presented still carries the frame from the report's own tick on, as the headset's would."""

from __future__ import annotations

from riftd.drivers.dk2 import codec

from riftd.sim.dk2 import FakeClock
from riftd.sim.latency_headset import FakeHeadset


def test_echo_follows_the_device_clock_not_the_reading_thread():
    clock = FakeClock(100.0)
    h = FakeHeadset(delay_s=0.007, clock=clock, skew=0.0, min_delay_s=0.0)
    h.open()
    h.set_nonblocking(True)
    display = codec.decode_as(codec.Display, h.features[13])
    h.features[13] = codec.encode_report(display.with_flags(read_pixel=True))
    t_present = clock()
    clock.advance(0.030)  # 30 reports are due, none read yet: this thread was off the CPU
    first = codec.decode_report(bytes(h.read(64)))
    h.delivered(green=77, t_present_host=t_present)  # told late, after the reports were due
    reps = [first] + [codec.decode_report(bytes(h.read(64))) for _ in range(29)]
    ticks = [r.timestamp_us for r in reps]
    ids = [r.frame_id for r in reps]
    assert ticks == sorted(ticks) and len(set(ticks)) == 30
    t_vsync_us = round((float(h.device_clock.device(t_present)) + 0.007) * 1e6)
    assert all(fid == 77 for fid, t in zip(ids, ticks, strict=True) if t >= t_vsync_us)
    assert all(fid == 0 for fid, t in zip(ids, ticks, strict=True) if t < t_vsync_us)
    assert h.dropped == 0 and h.late_deliveries == 0
    clock.advance(0.5)  # far behind: hidraw keeps the newest 64, the rest is counted
    h.read(64)
    assert h.dropped > 400 and len(h._pending) <= h.QUEUE
