"""Neck model: eye positions from head orientation when position is not tracked.

Defaults are LibOVR 0.4.3's (OVR_CAPI_Keys.h): neck pivot to eye centre 0.0805 m
forward and 0.075 m up; IPD 0.064 m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from riftd.core import quat
from riftd.tracking.params import FloatArray


@dataclass(frozen=True)
class NeckModel:
    forward_m: float = 0.0805  # neck pivot -> centre eye, horizontal (head -Z)
    up_m: float = 0.075  # neck pivot -> centre eye, vertical (head +Y)
    ipd_m: float = 0.064
    pivot: tuple[float, float, float] = (0.0, 0.0, 0.0)  # neck pivot in world coordinates

    def eye_positions(self, q: FloatArray, ipd_m: float | None = None) -> tuple[FloatArray, FloatArray]:
        """World (left, right) eye positions ([3] or [N, 3] each, m) for head->world orientation(s) q ([4] or
        [N, 4]; head frame: +X right)."""
        ipd = self.ipd_m if ipd_m is None else float(ipd_m)
        if not np.isfinite(ipd) or ipd < 0:
            raise ValueError(f"IPD must be a finite non-negative length in metres, got {ipd_m!r}")
        q = quat.normalize(q)
        pivot = np.asarray(self.pivot, dtype=np.float64)
        if q.ndim == 1:  # the per-frame call: plain floats
            qf = q.tolist()
            left = pivot + quat.rotate1(qf, (-0.5 * ipd, self.up_m, -self.forward_m))
            right = pivot + quat.rotate1(qf, (0.5 * ipd, self.up_m, -self.forward_m))
            return left, right
        centre = np.array([0.0, self.up_m, -self.forward_m])
        half = np.array([0.5 * ipd, 0.0, 0.0])
        left = pivot + quat.rotate(q, centre - half)
        right = pivot + quat.rotate(q, centre + half)
        return left, right
