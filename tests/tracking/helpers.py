"""Shared builders for the tracking tests (imported by module path: tests use importlib mode)."""

from __future__ import annotations

import numpy as np

from riftd.core.sensor import SAMPLE_DTYPE

G = 9.80665


def still(
    n: int,
    rate_hz: float = 1000.0,
    accel=(0.0, G, 0.0),
    gyro=(0.0, 0.0, 0.0),
    t0: float = 0.0,
    mag=(0.0, -0.46, -0.18),
) -> np.ndarray:
    s = np.zeros(n, SAMPLE_DTYPE)
    s["t_device_s"] = t0 + np.arange(n) / rate_hz
    s["t_host_s"] = s["t_device_s"]
    s["sample_count"] = np.arange(n)
    s["accel"] = accel
    s["gyro"] = gyro
    s["mag"] = mag
    s["temperature_c"] = 30.0
    return s
