"""Host-side application of the DK2's own IMU calibration (docs/dk2-protocol.md §3.3, §3.20, §3.21, §6.2).

The firmware applies ``gyro' = G·(gyro − offset(T))`` and ``accel' = A·(accel − accel_offset)`` itself when
Config.UseCalibration is set (the power-on default). Only when a device or capture says it is off
(LibOVR 0.3 turns it off and calibrates on the host) does the tracker apply it, so it is never applied twice.
offset(T) is interpolated over temperature from the Temperature table (report 20), the latest
autocalibration result (GyroOffset, report 21) and the factory offset in Calibrate (report 3).

The codec dataclasses are read by their contract field names (CONTRACTS.md A); anything missing counts as
"not provided" rather than an error, because captures often lack some reports.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _vec3(v) -> np.ndarray | None:
    try:
        a = np.asarray(v, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        return None
    return a if np.all(np.isfinite(a)) else None


def _mat3(m) -> np.ndarray | None:
    try:
        a = np.asarray(m, dtype=np.float64).reshape(3, 3)
    except (TypeError, ValueError):
        return None
    return a if np.all(np.isfinite(a)) else None


def _temp(v) -> float | None:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if np.isfinite(x) else None


@dataclass
class ImuCalibration:
    accel_offset: np.ndarray  # m/s^2
    accel_matrix: np.ndarray  # 3x3, row i -> output axis i
    gyro_matrix: np.ndarray
    offset_temps_c: np.ndarray  # sorted temperatures of the gyro offset table
    offset_table: np.ndarray  # [K, 3] rad/s at those temperatures

    @classmethod
    def from_device(cls, device) -> ImuCalibration | None:
        """The calibration the host must apply, or None when the device applies it (or gave none).

        Config missing = unknown = the firmware default (UseCalibration on): apply nothing."""
        if device is None:
            return None
        config = getattr(device, "config", None)
        if config is None or bool(getattr(config, "use_calibration", True)):
            return None
        cal = getattr(device, "calibrate", None)
        a_off = _vec3(getattr(cal, "accel_offset", None)) if cal is not None else None
        a_mat = _mat3(getattr(cal, "accel_matrix", None)) if cal is not None else None
        g_mat = _mat3(getattr(cal, "gyro_matrix", None)) if cal is not None else None
        points: list[tuple[float, np.ndarray]] = []
        for entry in getattr(device, "temperature", None) or []:
            if int(getattr(entry, "version", 1) or 0) == 0:
                continue  # empty bin
            t = _temp(getattr(entry, "actual_temperature_c", None))
            off = _vec3(getattr(entry, "offset", None))
            if t is not None and off is not None:
                points.append((t, off))
        go = getattr(device, "gyro_offset", None)
        if go is not None and int(getattr(go, "version", 1) or 0) != 0:
            t, off = _temp(getattr(go, "temperature_c", None)), _vec3(getattr(go, "offset", None))
            if t is not None and off is not None:
                points.append((t, off))
        if not points and cal is not None:
            t, off = _temp(getattr(cal, "temperature_c", None)), _vec3(getattr(cal, "gyro_offset", None))
            if off is not None:
                points.append((t if t is not None else 25.0, off))
        if a_off is None and a_mat is None and g_mat is None and not points:
            return None
        points.sort(key=lambda p: p[0])
        temps = np.array([p[0] for p in points]) if points else np.array([25.0])
        table = np.array([p[1] for p in points]) if points else np.zeros((1, 3))
        return cls(
            accel_offset=a_off if a_off is not None else np.zeros(3),
            accel_matrix=a_mat if a_mat is not None else np.eye(3),
            gyro_matrix=g_mat if g_mat is not None else np.eye(3),
            offset_temps_c=temps,
            offset_table=table,
        )

    def gyro_offset_at(self, temperature_c: np.ndarray) -> np.ndarray:
        """Zero-rate offset(s) at the given temperature(s), linear between table points, clamped at the
        ends; a non-finite temperature uses the table's mean temperature."""
        temp = np.asarray(temperature_c, dtype=np.float64)
        temp = np.where(np.isfinite(temp), temp, float(np.mean(self.offset_temps_c)))
        return np.stack(
            [np.interp(temp, self.offset_temps_c, self.offset_table[:, k]) for k in range(3)], axis=-1
        )

    def apply(self, gyro: np.ndarray, accel: np.ndarray, temperature_c: np.ndarray):
        g = (gyro - self.gyro_offset_at(temperature_c)) @ self.gyro_matrix.T
        a = (accel - self.accel_offset) @ self.accel_matrix.T
        return g, a
