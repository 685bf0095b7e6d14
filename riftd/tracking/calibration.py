"""Host-side application of the IMU calibration a device does not apply itself.

The driver decides whether the host must calibrate and with what (``riftd.core.sensor.ImuInfo``
``host_calibration``; for a DK2 from its Config, Calibrate, Temperature and GyroOffset reports,
docs/dk2-protocol.md §3.3, §3.20, §3.21, §6.2), so it is never applied twice. This module applies it:
``gyro' = G·(gyro − offset(T))`` and ``accel' = A·(accel − accel_offset)``, offset(T) interpolated over
temperature.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from riftd.core.device_info import DeviceInfo, HostCalibration


@dataclass(frozen=True, eq=False)
class ImuCalibration(HostCalibration):
    """A :class:`HostCalibration` with the arithmetic that applies it."""

    @classmethod
    def from_device(cls, device: DeviceInfo | None) -> ImuCalibration | None:
        """The calibration the host must apply, or None when the device applies it (or gave none)."""
        cal = device.imu.host_calibration if device is not None else None
        if cal is None:
            return None
        return cls(
            accel_offset=cal.accel_offset,
            accel_matrix=cal.accel_matrix,
            gyro_matrix=cal.gyro_matrix,
            offset_temps_c=cal.offset_temps_c,
            offset_table=cal.offset_table,
        )

    def gyro_offset_at(self, temperature_c: NDArray[np.float64]) -> NDArray[np.float64]:
        """Zero-rate offset(s) (..., 3) at the given temperature(s) (...), linear between table points,
        clamped at the ends; a non-finite temperature uses the table's mean temperature."""
        temp = np.asarray(temperature_c, dtype=np.float64)
        temp = np.where(np.isfinite(temp), temp, float(np.mean(self.offset_temps_c)))
        return np.stack(
            [np.interp(temp, self.offset_temps_c, self.offset_table[:, k]) for k in range(3)], axis=-1
        )

    def apply(
        self, gyro: NDArray[np.float64], accel: NDArray[np.float64], temperature_c: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Calibrated (gyro, accel), each (N, 3), from raw (N, 3) rates and accelerations and the (N,)
        temperatures they were measured at."""
        g = (gyro - self.gyro_offset_at(temperature_c)) @ self.gyro_matrix.T
        a = (accel - self.accel_offset) @ self.accel_matrix.T
        return g, a
