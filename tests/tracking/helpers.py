"""Shared builders for the tracking tests (imported by module path: tests use importlib mode)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from riftd.core import quat
from riftd.core.sensor import SAMPLE_DTYPE
from riftd.tracking.params import SampleArray

G = 9.80665


def still(
    n: int,
    rate_hz: float = 1000.0,
    accel: ArrayLike = (0.0, G, 0.0),
    gyro: ArrayLike = (0.0, 0.0, 0.0),
    t0: float = 0.0,
    mag: ArrayLike = (0.0, -0.46, -0.18),
) -> SampleArray:
    """n samples at rate_hz from t0 with constant channels (gravity straight up, a level field by default)."""
    s = np.zeros(n, SAMPLE_DTYPE)
    s["t_device_s"] = t0 + np.arange(n) / rate_hz
    s["t_host_s"] = s["t_device_s"]
    s["sample_count"] = np.arange(n)
    s["accel"] = accel
    s["gyro"] = gyro
    s["mag"] = mag
    s["temperature_c"] = 30.0
    return s


def angle_deg(a: ArrayLike, b: ArrayLike) -> float:
    """The rotation angle between two orientations, degrees."""
    return math.degrees(float(quat.angle_between(np.asarray(a, np.float64), np.asarray(b, np.float64))))
