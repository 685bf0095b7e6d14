"""A DK2's DeviceInfo from its feature reports: the reports kept as the family's extras, the
device-neutral IMU description derived from them, and the JSON view ``status.device`` serves."""

from __future__ import annotations

import json

import numpy as np
from riftd.drivers.dk2 import codec
from riftd.drivers.dk2.features import Dk2Reports, device_info_from_features, dk2_reports, parse_features

from riftd.core.device_info import DeviceInfo, ImuInfo

#: The keys ``status.device`` serves for a DK2 (docs/api.md), ``imu`` after them.
DK2_KEYS = [
    "vendor_id",
    "product_id",
    "manufacturer",
    "product",
    "serial",
    "path",
    "uuid",
    "config",
    "range",
    "calibrate",
    "display_info",
    "lens_distortion",
    "temperature",
    "gyro_offset",
]


def _answers() -> list[bytes]:
    defaults = codec.default_feature_reports()
    uuid = codec.encode_report(codec.Uuid(uuid="ABCDEFGHJKMNPQRSTVWX"))
    serial = codec.encode_report(codec.Serial(serial="SERIAL000012"))
    return [*defaults.values(), uuid, serial]


def test_reports_are_kept_and_the_imu_is_described() -> None:
    info = device_info_from_features(_answers(), path="/dev/hidraw3")
    assert (info.vendor_id, info.product_id, info.path) == (0x2833, 0x0021, "/dev/hidraw3")
    assert info.serial == "ABCDEFGHJKMNPQRSTVWX"  # the UUID is the DK2's USB serial string
    assert info.imu == ImuInfo(
        gyro_range_dps=2000.0, accel_range_g=4.0, mag_range_gauss=4.0, sample_rate_hz=1000.0
    )
    reports = dk2_reports(info)
    assert reports is not None and reports.display_info == codec.DisplayInfo()
    assert reports.temperature == [codec.Temperature()] and reports.serial_report is not None
    assert dk2_reports(DeviceInfo(product="another family")) is None


def test_serial_falls_back_to_the_usb_string_then_the_serial_report() -> None:
    serial = codec.encode_report(codec.Serial(serial="SERIAL000012"))
    assert parse_features([serial]).device_info(serial="USBSTRING").serial == "USBSTRING"
    assert parse_features([serial]).device_info().serial == "SERIAL000012"
    assert Dk2Reports().device_info().serial is None


def test_an_undecodable_answer_is_skipped() -> None:
    good = codec.encode_report(codec.Range(gyro_range_dps=500))
    info = device_info_from_features([b"", b"\x04\x00", good, b"\xee" * 8])
    assert info.imu.gyro_range_dps == 500.0 and info.imu.sample_rate_hz is None


def test_host_calibration_only_when_the_firmware_does_not_calibrate() -> None:
    cal = codec.Calibrate(accel_offset=(0.1, 0.0, 0.0), gyro_offset=(0.01, 0.0, 0.0), temperature_c=21.0)
    on = Dk2Reports(config=codec.Config(flags=0x2C), calibrate=cal)
    assert on.device_info().imu.host_calibration is None
    assert Dk2Reports(calibrate=cal).device_info().imu.host_calibration is None  # Config unknown: FW default
    off = Dk2Reports(config=codec.Config(flags=0x20), calibrate=cal).device_info().imu.host_calibration
    assert off is not None
    np.testing.assert_array_equal(off.accel_offset, [0.1, 0.0, 0.0])
    np.testing.assert_array_equal(off.offset_temps_c, [21.0])  # the factory offset at its temperature
    np.testing.assert_array_equal(off.offset_table, [[0.01, 0.0, 0.0]])
    assert Dk2Reports(config=codec.Config(flags=0x20)).device_info().imu.host_calibration is None


def test_the_temperature_table_and_autocalibration_outrank_the_factory_offset() -> None:
    table = [
        codec.Temperature(version=1, actual_temperature_c=30.0, offset=(0.0, 0.03, 0.0)),
        codec.Temperature(version=0, actual_temperature_c=99.0, offset=(9.0, 9.0, 9.0)),  # an empty bin
    ]
    auto = codec.GyroOffset(version=2, offset=(0.0, 0.01, 0.0), temperature_c=20.0)
    reports = Dk2Reports(
        config=codec.Config(flags=0x20), calibrate=codec.Calibrate(), temperature=table, gyro_offset=auto
    )
    cal = reports.device_info().imu.host_calibration
    assert cal is not None
    np.testing.assert_array_equal(cal.offset_temps_c, [20.0, 30.0])  # sorted by temperature
    np.testing.assert_array_equal(cal.offset_table[:, 1], [0.01, 0.03])


def test_as_dict_keeps_the_dk2_keys_and_adds_the_imu() -> None:
    info = device_info_from_features(_answers())
    d = info.as_dict()
    assert list(d) == [*DK2_KEYS, "imu"]
    assert d["vendor_id"] == 0x2833 and isinstance(d["range"], dict) and d["range"]["gyro_range_dps"] == 2000
    assert isinstance(d["temperature"], list) and isinstance(d["lens_distortion"], dict)
    assert d["imu"] == {
        "gyro_range_dps": 2000.0,
        "accel_range_g": 4.0,
        "mag_range_gauss": 4.0,
        "sample_rate_hz": 1000.0,
        "host_calibration": None,
    }
    json.dumps(d)  # plain JSON all the way down (reserved bytes as hex)
    off = Dk2Reports(config=codec.Config(flags=0x20), calibrate=codec.Calibrate()).device_info()
    imu = off.as_dict()["imu"]
    assert isinstance(imu, dict) and isinstance(imu["host_calibration"], dict)
    assert imu["host_calibration"]["gyro_matrix"] == [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    json.dumps(imu)


def test_a_device_without_extras_serves_its_identity_and_imu() -> None:
    d = DeviceInfo(vendor_id=1, product_id=2, product="sine").as_dict()
    assert list(d) == ["vendor_id", "product_id", "manufacturer", "product", "serial", "path", "imu"]
