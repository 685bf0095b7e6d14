"""The peer orientation estimators ``riftd bench fusion`` compares riftd against, reached only here: x-io
Fusion (the ``imufusion`` package, which ships its own stubs) and the Madgwick and Mahony filters of the
untyped ``ahrs`` package, whose values are taken as float64 arrays at this boundary.

Each runs sample by sample with its documented default settings and returns q(sensor -> ENU) per input
sample, (w, x, y, z) [N, 4]; an exception ends the peer and the rows after it are NaN ('failed': a peer
crashing on adversarial input is a result, not a bench error). Inputs: gyro rad/s [N, 3], accel m/s^2
[N, 3], magnetometer µT [N, 3], sample times s [N].
"""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from riftd.core import quat
from riftd.core.sensor import STANDARD_GRAVITY

F64 = NDArray[np.float64]

#: ahrs's NWU frame to ENU: a quarter turn about +Z.
_Q_ENU_FROM_NWU = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), math.pi / 2)


def installed(module: str) -> bool:
    """Whether the peer's package is importable (the bench extra)."""
    return importlib.util.find_spec(module) is not None


def _guarded_loop(n: int, step: Callable[[int], F64]) -> F64:
    """Per-sample peer loop; an exception ends the peer (rows after it are NaN, i.e. 'failed')."""
    out = np.full((n, 4), np.nan)
    for k in range(n):
        try:
            out[k] = step(k)
        except Exception:  # a peer crashing on adversarial input is a result, not a bench error
            break
    return out


def _dts(t: F64, rate_hz: float) -> F64:
    """Each sample's period: the time since the one before (the first: one nominal period)."""
    return np.diff(t, prepend=t[0] - 1.0 / rate_hz)


def _f64(value: object) -> F64:
    """A peer's quaternion as float64 (w, x, y, z)."""
    return np.asarray(value, dtype=np.float64)


def imufusion_ahrs(gyr: F64, acc: F64, mag: F64, t: F64, rate_hz: float) -> F64:
    """x-io Fusion's AHRS (ENU), gain 0.5, rejection on, its gyro range 2000 dps."""
    import imufusion

    ahrs = imufusion.Ahrs()
    s = imufusion.AhrsSettings()
    s.convention = (
        imufusion.CONVENTION_ENU
    )  # set after construction (imufusion drops the constructor argument)
    s.gain, s.gyroscope_range = 0.5, 2000.0
    s.acceleration_rejection, s.magnetic_rejection = 10.0, 10.0
    s.sample_rate = round(rate_hz)
    s.rejection_timeout = int(5 * rate_hz)
    ahrs.set_settings(s)
    g = np.degrees(gyr)
    a = acc / STANDARD_GRAVITY
    dt = _dts(t, rate_hz)

    def step(k: int) -> F64:
        ahrs.set_sample_period(float(dt[k]))
        ahrs.update(g[k], a[k], mag[k])
        return _f64(ahrs.get_quaternion())

    return _guarded_loop(len(gyr), step)


def madgwick(gyr: F64, acc: F64, mag: F64, t: F64, rate_hz: float) -> F64:
    """ahrs's Madgwick MARG filter (gain 0.041), started from an e-compass (NED) fix; NWU out."""
    from ahrs.common.orientation import ecompass
    from ahrs.filters import Madgwick

    f = Madgwick(frequency=rate_hz, gain=0.041)
    dt = _dts(t, rate_hz)
    state: list[F64] = []

    def step(k: int) -> F64:
        if not state:
            state.append(_f64(ecompass(acc[k], mag[k], frame="NED", representation="quaternion")))
        else:
            state[0] = _f64(f.updateMARG(state[0], gyr[k], acc[k], mag[k], dt=float(dt[k])))
        return quat.mul(_Q_ENU_FROM_NWU, state[0])

    return _guarded_loop(len(gyr), step)


def mahony(gyr: F64, acc: F64, mag: F64, t: F64, rate_hz: float) -> F64:
    """ahrs's Mahony MARG filter (k_P 1.0, k_I 0.3), started from accelerometer + magnetometer."""
    from ahrs.common.orientation import am2q
    from ahrs.filters import Mahony

    f = Mahony(frequency=rate_hz, k_P=1.0, k_I=0.3)
    dt = _dts(t, rate_hz)
    state: list[F64] = []

    def step(k: int) -> F64:
        if not state:
            state.append(_f64(am2q(acc[k], mag[k])))
        else:
            state[0] = _f64(f.updateMARG(state[0], gyr[k], acc[k], mag[k], dt=float(dt[k])))
        return state[0]

    return _guarded_loop(len(gyr), step)
