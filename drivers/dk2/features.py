"""A DK2's DeviceInfo from the feature reports it answered (live at open, or from a capture).

The decoded reports are kept as the family's extras (``Dk2Reports``, read back with ``dk2_reports``);
the device-neutral IMU description is derived from them: Range gives the full-scale ranges (§3.4),
Config the sample rate and whether the firmware applies the calibration itself (UseCalibration, §3.2),
and when it does not, Calibrate, the Temperature table and GyroOffset give the calibration the host
applies (§3.3, §3.20, §3.21, §6.2 of docs/dk2-protocol.md). A missing report counts as "not provided",
because captures often lack some.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from riftd.drivers.dk2 import codec
from riftd.drivers.dk2.discovery import DK2_PID, OCULUS_VID

from riftd.core.device_info import DeviceInfo, HostCalibration, ImuInfo, json_view

log = logging.getLogger("riftd.drivers")

#: Where a calibration without a recorded temperature is placed in the offset table (degC).
_DEFAULT_TEMPERATURE_C = 25.0


@dataclass
class Dk2Reports:
    """The DK2's decoded feature reports; None (or empty) where the device or capture gave none.
    ``serial_report`` (the 12-character Serial, id 10) only names the device when the UUID is absent."""

    uuid: codec.Uuid | None = None
    config: codec.Config | None = None
    range: codec.Range | None = None
    calibrate: codec.Calibrate | None = None
    display_info: codec.DisplayInfo | None = None
    lens_distortion: codec.LensDistortion | None = None
    temperature: list[codec.Temperature] = field(default_factory=list)
    gyro_offset: codec.GyroOffset | None = None
    serial_report: codec.Serial | None = None

    def as_dict(self) -> dict[str, object]:
        """The reports as ``status.device`` serves them (dataclasses as dicts, bytes as hex)."""
        return {
            "uuid": json_view(self.uuid),
            "config": json_view(self.config),
            "range": json_view(self.range),
            "calibrate": json_view(self.calibrate),
            "display_info": json_view(self.display_info),
            "lens_distortion": json_view(self.lens_distortion),
            "temperature": json_view(self.temperature),
            "gyro_offset": json_view(self.gyro_offset),
        }

    def imu(self) -> ImuInfo:
        rng, cfg = self.range, self.config
        return ImuInfo(
            gyro_range_dps=float(rng.gyro_range_dps) if rng is not None else None,
            accel_range_g=float(rng.accel_range_g) if rng is not None else None,
            mag_range_gauss=rng.mag_range_gauss if rng is not None else None,
            sample_rate_hz=float(cfg.sample_rate) if cfg is not None else None,
            host_calibration=host_calibration(self),
        )

    def device_info(
        self,
        *,
        manufacturer: str | None = None,
        product: str | None = None,
        serial: str | None = None,
        path: str | None = None,
    ) -> DeviceInfo:
        """The DeviceInfo of a DK2 with these reports. The USB serial string of a DK2 is its
        20-character UUID (docs/dk2-protocol.md 3.19), so ``serial`` is the UUID when known, else the
        USB serial given, else the 12-character Serial report."""
        uuid = self.uuid.text if self.uuid is not None else ""
        serial12 = self.serial_report.text if self.serial_report is not None else ""
        return DeviceInfo(
            vendor_id=OCULUS_VID,
            product_id=DK2_PID,
            manufacturer=manufacturer,
            product=product,
            serial=uuid or serial or serial12 or None,
            path=path,
            imu=self.imu(),
            extras=self,
        )


def dk2_reports(info: DeviceInfo) -> Dk2Reports | None:
    """The DK2 reports a DeviceInfo carries (None for another family's device)."""
    return info.extras if isinstance(info.extras, Dk2Reports) else None


def parse_features(answers: Iterable[bytes]) -> Dk2Reports:
    """Decode each GET answer into its report; undecodable answers are logged and skipped."""
    reports = Dk2Reports()
    for data in answers:
        if not data:
            continue
        try:
            rep = codec.decode_report(bytes(data))
        except codec.MalformedReport as exc:
            log.warning("ignoring undecodable feature report %d: %s", data[0], exc.detail)
            continue
        _keep(reports, rep)
    return reports


def _keep(reports: Dk2Reports, rep: object) -> None:
    if isinstance(rep, codec.Config):
        reports.config = rep
    elif isinstance(rep, codec.Range):
        reports.range = rep
    elif isinstance(rep, codec.Calibrate):
        reports.calibrate = rep
    elif isinstance(rep, codec.DisplayInfo):
        reports.display_info = rep
    elif isinstance(rep, codec.LensDistortion):
        reports.lens_distortion = rep
    elif isinstance(rep, codec.GyroOffset):
        reports.gyro_offset = rep
    elif isinstance(rep, codec.Temperature):
        reports.temperature.append(rep)
    elif isinstance(rep, codec.Uuid):
        reports.uuid = rep
    elif isinstance(rep, codec.Serial):
        reports.serial_report = rep


def device_info_from_features(answers: Iterable[bytes], *, path: str | None = None) -> DeviceInfo:
    """The DeviceInfo a capture's (or a headset's) feature answers describe."""
    return parse_features(answers).device_info(path=path)


# ---------------------------------------------------------------------------------------------------
# The calibration the host applies when the firmware does not


def _vec3(v: Sequence[float]) -> NDArray[np.float64] | None:
    try:
        a = np.asarray(v, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        return None
    return a if np.all(np.isfinite(a)) else None


def _mat3(m: Sequence[Sequence[float]]) -> NDArray[np.float64] | None:
    try:
        a = np.asarray(m, dtype=np.float64).reshape(3, 3)
    except (TypeError, ValueError):
        return None
    return a if np.all(np.isfinite(a)) else None


def _temp(v: float) -> float | None:
    x = float(v)
    return x if np.isfinite(x) else None


def _offset_points(reports: Dk2Reports) -> list[tuple[float, NDArray[np.float64]]]:
    """(temperature, gyro offset) points: the Temperature table's filled bins and the latest
    autocalibration (GyroOffset); without either, the factory offset in Calibrate."""
    points: list[tuple[float, NDArray[np.float64]]] = []
    for entry in reports.temperature:
        if entry.version == 0:
            continue  # an empty bin
        t, off = _temp(entry.actual_temperature_c), _vec3(entry.offset)
        if t is not None and off is not None:
            points.append((t, off))
    go = reports.gyro_offset
    if go is not None and go.version != 0:
        t, off = _temp(go.temperature_c), _vec3(go.offset)
        if t is not None and off is not None:
            points.append((t, off))
    cal = reports.calibrate
    if not points and cal is not None:
        t, off = _temp(cal.temperature_c), _vec3(cal.gyro_offset)
        if off is not None:
            points.append((t if t is not None else _DEFAULT_TEMPERATURE_C, off))
    return sorted(points, key=lambda p: p[0])


def host_calibration(reports: Dk2Reports) -> HostCalibration | None:
    """The calibration the host must apply, or None when the device applies it (or gave none).

    The firmware applies it itself when Config.UseCalibration is set (the power-on default); only
    when a device or capture says it is off (LibOVR 0.3 turns it off and calibrates on the host) does
    the host apply it, so it is never applied twice. Config missing = unknown = the firmware default
    (on): apply nothing."""
    if reports.config is None or reports.config.use_calibration:
        return None
    cal = reports.calibrate
    a_off = _vec3(cal.accel_offset) if cal is not None else None
    a_mat = _mat3(cal.accel_matrix) if cal is not None else None
    g_mat = _mat3(cal.gyro_matrix) if cal is not None else None
    points = _offset_points(reports)
    if a_off is None and a_mat is None and g_mat is None and not points:
        return None
    return HostCalibration(
        accel_offset=a_off if a_off is not None else np.zeros(3),
        accel_matrix=a_mat if a_mat is not None else np.eye(3),
        gyro_matrix=g_mat if g_mat is not None else np.eye(3),
        offset_temps_c=np.array([p[0] for p in points]) if points else np.array([_DEFAULT_TEMPERATURE_C]),
        offset_table=np.array([p[1] for p in points]) if points else np.zeros((1, 3)),
    )
