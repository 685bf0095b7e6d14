"""DK2 calibration is applied on the host only when the device did not apply it (Config.UseCalibration)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest
from riftd.drivers.dk2 import codec
from riftd.drivers.dk2.features import Dk2Reports

from riftd.core.device_info import DeviceInfo
from riftd.tracking import Tracker, frames
from riftd.tracking.calibration import ImuCalibration

from .helpers import still

CAL = codec.Calibrate(
    accel_offset=(0.1, -0.2, 0.3),
    gyro_offset=(0.01, 0.0, 0.0),
    accel_matrix=((1.01, 0.0, 0.0), (0.0, 0.99, 0.0), (0.0, 0.0, 1.0)),
    gyro_matrix=((1.0, 0.02, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
    temperature_c=25.0,
)


def _device(
    flags: int,
    temps: Sequence[codec.Temperature] = (),
    gyro_offset: codec.GyroOffset | None = None,
    rng: codec.Range | None = None,
) -> DeviceInfo:
    return Dk2Reports(
        config=codec.Config(flags=flags),
        calibrate=CAL,
        temperature=list(temps),
        gyro_offset=gyro_offset,
        range=rng,
    ).device_info()


def test_not_applied_when_device_applies_it_or_unknown() -> None:
    assert ImuCalibration.from_device(None) is None
    assert ImuCalibration.from_device(DeviceInfo()) is None  # a device that describes no calibration
    assert ImuCalibration.from_device(Dk2Reports().device_info()) is None  # no Config: firmware default is on
    assert ImuCalibration.from_device(_device(0x2C)) is None  # UseCalibration set
    assert Tracker(device=_device(0x2C)).calibration_source == "device-or-none"


def test_applied_when_use_calibration_off() -> None:
    cal = ImuCalibration.from_device(_device(0x20))
    assert cal is not None and Tracker(device=_device(0x20)).calibration_source == "host"
    g, a = cal.apply(np.array([[0.11, 0.5, 0.0]]), np.array([[0.1, 9.8, 0.3]]), np.array([25.0]))
    # G·(gyro - offset): row 0 = 1.0*(0.1) + 0.02*0.5
    assert g[0] == pytest.approx([0.1 + 0.02 * 0.5, 0.5, 0.0])
    assert a[0] == pytest.approx([0.0, 0.99 * 10.0, 0.0])


def test_temperature_interpolated_gyro_offset() -> None:
    temps = [
        codec.Temperature(version=1, bin=0, actual_temperature_c=20.0, offset=(0.0, 0.01, 0.0)),
        codec.Temperature(version=1, bin=2, actual_temperature_c=30.0, offset=(0.0, 0.03, 0.0)),
        codec.Temperature(version=0, bin=3, actual_temperature_c=99.0, offset=(9.0, 9.0, 9.0)),  # empty bin
    ]
    cal = ImuCalibration.from_device(_device(0x20, temps))
    assert cal is not None
    off = cal.gyro_offset_at(np.array([20.0, 25.0, 30.0, 40.0, np.nan]))
    assert off[:, 1] == pytest.approx([0.01, 0.02, 0.03, 0.03, 0.02])
    assert np.all(off[:, 0] == 0.0)


def test_tracker_removes_host_gyro_offset() -> None:
    """A still headset whose raw gyro carries the factory offset: with UseCalibration off the tracker
    subtracts it (no drift); reading the flag wrongly would drift 0.5 °/s until VQF's rest bias
    estimator (1.5 s of rest) takes over, so look at the first 1.2 s."""
    off = math.radians(0.5)
    dev = Dk2Reports(
        config=codec.Config(flags=0x20),
        gyro_offset=codec.GyroOffset(version=2, offset=(0.0, off, 0.0), temperature_c=30.0),
    ).device_info()
    s = still(1200, gyro=(0.0, off, 0.0))
    good, bad = Tracker("6d", device=dev), Tracker("6d")
    good.update(s)
    bad.update(s)

    assert abs(math.degrees(float(frames.yaw_of(good.orientation)))) < 0.05
    assert abs(math.degrees(float(frames.yaw_of(bad.orientation)))) > 0.5


def test_device_range_sets_clip_level() -> None:
    dev = Dk2Reports(range=codec.Range(gyro_range_dps=1000)).device_info()
    trk = Tracker("6d", device=dev)
    trk.update(still(100, gyro=(0.0, math.radians(990.0), 0.0)))
    assert trk.counters["clipped"] == 100
