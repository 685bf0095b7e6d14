"""What a source knows about the device behind it (``SensorSource.device``), in device-neutral terms.

``DeviceInfo`` holds the identity every USB device has and an IMU description (``ImuInfo``: ranges,
sample rate, and the calibration the host must apply when the device does not apply its own), filled
by the driver. A device family's own description (for a DK2 its decoded feature reports,
``riftd.drivers.dk2.features.Dk2Reports``) rides along as ``extras``: the family's code reads it with
its own types, everything else reads the neutral fields. ``as_dict`` is the JSON view the socket API
serves (``status.device``): the identity, the family's extras, then ``imu``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, is_dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

__all__ = ["DeviceExtras", "DeviceInfo", "HostCalibration", "ImuInfo", "json_view"]


def json_view(value: object) -> object:
    """``value`` as JSON-friendly data: dataclasses become dicts of their fields, bytes hex strings,
    tuples and arrays lists, numpy scalars Python numbers."""
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: json_view(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, bytes | bytearray):
        return value.hex()
    if isinstance(value, np.ndarray):
        return json_view(value.tolist())
    if isinstance(value, list | tuple):
        return [json_view(x) for x in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


@dataclass(frozen=True, eq=False)
class HostCalibration:
    """The IMU calibration the host applies when the device does not apply its own:
    ``gyro' = G (gyro - offset(T))`` and ``accel' = A (accel - accel_offset)``, with ``offset(T)``
    linear in temperature between the table's points and clamped at its ends.

    ``accel_offset`` (3,) m/s^2; ``accel_matrix`` and ``gyro_matrix`` (3, 3), row i gives output axis i;
    ``offset_temps_c`` (K,) sorted temperatures (degC) and ``offset_table`` (K, 3) the gyro offset
    (rad/s) at each.
    """

    accel_offset: NDArray[np.float64]
    accel_matrix: NDArray[np.float64]
    gyro_matrix: NDArray[np.float64]
    offset_temps_c: NDArray[np.float64]
    offset_table: NDArray[np.float64]


@dataclass(frozen=True)
class ImuInfo:
    """The IMU as its device reports it; None where the device (or capture) did not say.

    ``gyro_range_dps`` / ``accel_range_g`` / ``mag_range_gauss``: full-scale ranges (where clipping
    starts); ``sample_rate_hz``: samples per second; ``host_calibration``: what the host must apply,
    None when the device applies its calibration itself (or gave none)."""

    gyro_range_dps: float | None = None
    accel_range_g: float | None = None
    mag_range_gauss: float | None = None
    sample_rate_hz: float | None = None
    host_calibration: HostCalibration | None = None


class DeviceExtras(Protocol):
    """A device family's own description of the device, typed in the family's driver."""

    def as_dict(self) -> dict[str, object]:
        """JSON-friendly view, merged into ``DeviceInfo.as_dict``."""
        ...


@dataclass(frozen=True)
class DeviceInfo:
    """What the source knows about the device: USB identity (None where unknown), the IMU, and the
    family's extras (``riftd.drivers.dk2.features.dk2_reports`` reads a DK2's)."""

    vendor_id: int | None = None
    product_id: int | None = None
    manufacturer: str | None = None
    product: str | None = None
    serial: str | None = None
    path: str | None = None
    imu: ImuInfo = field(default_factory=ImuInfo)
    extras: DeviceExtras | None = None

    def as_dict(self) -> dict[str, object]:
        """JSON-friendly view: the identity fields, the extras' own keys, and ``imu``."""
        out: dict[str, object] = {
            "vendor_id": self.vendor_id,
            "product_id": self.product_id,
            "manufacturer": self.manufacturer,
            "product": self.product,
            "serial": self.serial,
            "path": self.path,
        }
        if self.extras is not None:
            out.update(self.extras.as_dict())
        out["imu"] = json_view(self.imu)
        return out
