"""Photodiode light probe: a board that samples a photodiode taped to one lens at >= 2 kHz and streams
timestamped levels over serial, framed as in docs/probe-protocol.md. Its edges are ground truth for
motion-to-photon latency; mapping its clock to the host is the daemon side's job (a drift-tracking
estimator over (probe time, host arrival) pairs, as for the DK2's own clock)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class ProbeBlock:
    """Consecutive samples from one frame: probe clock times (s, unwrapped), levels (ADC counts), the
    host time the frame arrived, and its sequence number."""

    t_probe_s: NDArray[np.float64]
    levels: NDArray[np.float64]
    t_host_s: float
    seq: int


class LightProbe(Protocol):
    def open(self) -> None: ...
    def read(self, timeout_s: float = 0.1) -> list[ProbeBlock]: ...
    def close(self) -> None: ...
