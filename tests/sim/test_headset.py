"""The simulated DK2 on a rig (riftd.sim.headset): its IMU follows the positions the rig reports, seen
through the one fake DK2 device, on an injected clock."""

from __future__ import annotations

import math

import numpy as np
import pytest
from riftd.drivers.dk2 import codec
from riftd.drivers.rig import RigStatus

from riftd.sim.dk2 import FakeClock
from riftd.sim.headset import RigFollowingImu, rig_headset
from riftd.sim.panel import SimPanel


def test_the_imu_turns_with_the_rig_and_sees_gravity() -> None:
    clock = FakeClock(100.0)
    imu = RigFollowingImu(gyro_noise_rad_s=0.0, accel_noise_m_s2=0.0, gyro_bias_rad_s=(0.0, 0.0, 0.0))
    for k in range(41):  # yaw at 100 deg/s, reported at 20 Hz for 2 s
        imu.feed(RigStatus(100.0 + 0.05 * k, (5.0 * k, 0.0, 0.0), "Jog"))
    dev = rig_headset(imu, clock, SimPanel.free_running(100.0), transport_s=0.0)
    dev.open()
    clock.advance(1.0)
    reps = [codec.decode_as(codec.TrackerReport, bytes(d)) for d in iter(lambda: dev.read(64), [])]
    assert len(reps) == dev.QUEUE  # a reader a second late gets hidraw's newest 64
    assert [r.sample_count for r in reps] == list(range(reps[0].sample_count, reps[0].sample_count + 64))
    gyro_y = np.array([r.gyro[0][1] for r in reps])
    assert gyro_y == pytest.approx(math.radians(100.0), abs=1e-3)  # body rate about +Y
    assert all(r.accel[0] == pytest.approx((0.0, 9.8066, 0.0), abs=2e-4) for r in reps)
    assert all(r.frame_count > 0 for r in reps)  # the bench's panel, ReadPixel on


def test_no_samples_before_the_rig_reports_and_none_past_its_newest_report() -> None:
    clock = FakeClock(100.0)
    imu = RigFollowingImu()
    dev = rig_headset(imu, clock, transport_s=0.0)
    dev.open()
    clock.advance(0.1)
    assert dev.read(64, 10) == []  # no rig position yet: nothing to say
    imu.feed(RigStatus(100.1, (0.0, 0.0, 0.0), "Idle"))
    imu.feed(RigStatus(100.2, (0.0, 0.0, 0.0), "Idle"))
    clock.advance(0.2)  # now 100.4: the reports cover up to 100.2
    reps = [codec.decode_as(codec.TrackerReport, bytes(d)) for d in iter(lambda: dev.read(64), [])]
    assert reps and len(reps) <= 100
    assert imu.coverage() == pytest.approx((100.102, 100.1995))
