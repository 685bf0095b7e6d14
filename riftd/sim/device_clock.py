"""Clocks of the simulated bench: the headset's own (``DeviceClock``: the DK2's microsecond counter runs off
its crystal, which is tens of ppm fast or slow against the host's clock and drifts with temperature)
and the host clock of a simulator that runs behind real time (``HeldClock``)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import overload

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass
class DeviceClock:
    """device = (host - host0) * (1 + skew + drift_per_s * (host - host0) / 2): a skew that changes linearly.

    ``device`` and ``host`` map a time (s) or an array of them [...] either way."""

    host0: float = 0.0
    skew: float = 80e-6
    drift_per_s: float = 0.0  # change of skew per second (temperature)

    @overload
    def device(self, t_host: float) -> float: ...
    @overload
    def device(self, t_host: F64) -> F64: ...
    def device(self, t_host: float | F64) -> float | F64:
        if not isinstance(t_host, np.ndarray):  # one time: plain floats (the same IEEE operations)
            d = float(t_host) - self.host0
            return d * (1.0 + self.skew + 0.5 * self.drift_per_s * d)
        dt = t_host.astype(np.float64) - self.host0
        out: F64 = dt * (1.0 + self.skew + 0.5 * self.drift_per_s * dt)
        return out

    @overload
    def host(self, t_device: float) -> float: ...
    @overload
    def host(self, t_device: F64) -> F64: ...
    def host(self, t_device: float | F64) -> float | F64:
        # Invert the quadratic with Newton steps (converges in 2-3 for ppm-sized terms).
        if not isinstance(t_device, np.ndarray):
            d = float(t_device)
            x = d / (1.0 + self.skew)
            for _ in range(4):
                x = x - (x * (1.0 + self.skew + 0.5 * self.drift_per_s * x) - d) / (
                    1.0 + self.skew + self.drift_per_s * x
                )
            return x + self.host0
        da = t_device.astype(np.float64)
        xa = da / (1.0 + self.skew)
        for _ in range(4):
            f = xa * (1.0 + self.skew + 0.5 * self.drift_per_s * xa) - da
            fp = 1.0 + self.skew + self.drift_per_s * xa
            xa = xa - f / fp
        out: F64 = xa + self.host0
        return out


class HeldClock:
    """``time.monotonic() - hold_s``: the host clock of simulated devices that can only make a sample once
    what it shows is known (a rig position, a presented frame) and so run ``hold_s`` behind real time."""

    def __init__(self, hold_s: float):
        self.hold_s = float(hold_s)

    def __call__(self) -> float:
        return time.monotonic() - self.hold_s
