"""The radial lens models of the DK2 optics and their per-channel chromatic factors (numpy, float64).

Each model maps the display radius r (centre-tan units, render/optics.py) to the green tan radius T(r)
and gives dT/dr for the Newton inverse. Vectorised over any shape, finite for every r >= 0.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]


class LensModel(Protocol):
    """A radial model: ``radius(r) -> (T(r), dT/dr)``, both shaped like r."""

    name: str

    def radius(self, r: ArrayLike) -> tuple[F64, F64]: ...


class SdkSpline:
    """LibOVR's Catmull-Rom scale s(r^2) over 11 knots; T(r) = r s(r^2). Linear beyond the last knot."""

    name = "sdk"

    def __init__(self, k: list[float], max_r: float, variant: str):
        self.k: F64 = np.asarray(k, dtype=np.float64)
        self.max_r = float(max_r)
        self.variant = variant
        self.segments = self._segments()

    def _segments(self) -> F64:
        """Hermite (p0, p1, m0, m1) [11, 4] per segment k = 0..10 (the SDK's table, k = 10 is the line)."""
        k = self.k
        seg = np.zeros((11, 4))
        seg[0] = (1.0, k[1], k[1] - k[0], 0.5 * (k[2] - k[0]))  # pinned to 1 at r = 0; K[0] is a slope
        for i in range(1, 9):
            seg[i] = (k[i], k[i + 1], 0.5 * (k[i + 1] - k[i - 1]), 0.5 * (k[i + 2] - k[i]))
        m0_last = 0.5 * (k[10] - k[9]) if self.variant == "0.4.4" else 0.5 * (k[10] - k[8])
        seg[9] = (k[9], k[10], m0_last, k[10] - k[9])
        slope = k[10] - k[9]
        seg[10] = (k[10], k[10] + slope, slope, slope)
        return seg

    def scale(self, r2: ArrayLike) -> tuple[F64, F64]:
        """s(r^2) and ds/d(r^2), shaped like r2."""
        u = 10.0 * np.asarray(r2, dtype=np.float64) / (self.max_r * self.max_r)
        seg_i = np.clip(np.floor(u), 0, 10).astype(np.intp)
        t = u - seg_i  # t > 1 in the last segment: a straight line there, so extrapolation is linear
        p0, p1, m0, m1 = np.moveaxis(self.segments[seg_i], -1, 0)
        t2, t3 = t * t, t * t * t
        s = (2 * t3 - 3 * t2 + 1) * p0 + (t3 - 2 * t2 + t) * m0 + (-2 * t3 + 3 * t2) * p1 + (t3 - t2) * m1
        ds_dt = (
            (6 * t2 - 6 * t) * p0 + (3 * t2 - 4 * t + 1) * m0 + (-6 * t2 + 6 * t) * p1 + (3 * t2 - 2 * t) * m1
        )
        # Beyond the last knot the cubic is a straight line; evaluate it as one, since the cubic's t^3
        # terms cancel badly for large t (r^2 >> 1).
        last = seg_i == 10
        slope = self.segments[10, 2]
        s_out: F64 = np.where(last, self.k[10] + slope * t, s)
        ds_out: F64 = np.where(last, slope, ds_dt) * 10.0 / (self.max_r * self.max_r)
        return s_out, ds_out

    def radius(self, r: ArrayLike) -> tuple[F64, F64]:
        ra = np.asarray(r, dtype=np.float64)
        s, ds = self.scale(ra * ra)
        return ra * s, s + 2.0 * ra * ra * ds


class PowerModel:
    """The barrel power law: T(r) = tan_ref (r / r_ref)^p (about the viewport or the lens centre)."""

    name = "power"

    def __init__(self, p: float, r_ref: float, tan_ref: float, centre: str):
        self.p, self.r_ref, self.tan_ref, self.centre = float(p), float(r_ref), float(tan_ref), centre

    def radius(self, r: ArrayLike) -> tuple[F64, F64]:
        x = np.maximum(np.asarray(r, dtype=np.float64), 0.0) / self.r_ref
        pos = x > 0
        xs = np.where(pos, x, 1.0)  # keep pow() away from 0 (p < 1 would give inf slopes there)
        t: F64 = np.where(pos, self.tan_ref * xs**self.p, 0.0)
        # dT/dr at r = 0 is 0 (p > 1), tan_ref/r_ref (p = 1) or unbounded (p < 1): report a large finite slope.
        slope0 = 0.0 if self.p > 1 else (self.tan_ref / self.r_ref if self.p == 1 else 1e12)
        dt: F64 = np.where(pos, self.tan_ref * self.p * xs ** (self.p - 1) / self.r_ref, slope0)
        return t, dt


class PanotoolsModel:
    """OpenHMD's polynomial: T(r) = (r_m (d + c q + b q^2 + a q^3)) / f, q = r_m / warp_scale, r_m in metres."""

    name = "panotools"

    def __init__(
        self, abcd: list[float], warp_scale_m: float, meters_per_tan: float, centre_m_per_tan: float
    ):
        self.a, self.b, self.c, self.d = (float(v) for v in abcd)
        self.warp_scale_m, self.meters_per_tan = float(warp_scale_m), float(meters_per_tan)
        self.m_per_unit = float(centre_m_per_tan)  # metres per centre-tan unit of display radius

    def radius(self, r: ArrayLike) -> tuple[F64, F64]:
        rm = np.asarray(r, dtype=np.float64) * self.m_per_unit
        q = rm / self.warp_scale_m
        poly = self.d + q * (self.c + q * (self.b + q * self.a))
        dpoly_dq = self.c + q * (2 * self.b + q * 3 * self.a)
        t = rm * poly / self.meters_per_tan
        dt = (poly + q * dpoly_dq) * self.m_per_unit / self.meters_per_tan
        return t, dt


class Chroma:
    """Per-channel radial factors: SDK-style 1 + c0 + c2 r^2 (R, B; G = 1) or constant scales."""

    def __init__(
        self, ca: tuple[float, float, float, float] | None, constant: tuple[float, float, float] | None
    ):
        self.ca = None if ca is None else (float(ca[0]), float(ca[1]), float(ca[2]), float(ca[3]))
        self.constant = None if constant is None else tuple(float(v) for v in constant)

    def factors(self, r2: ArrayLike) -> tuple[F64, F64]:
        """[..., 3] factors and their derivatives d/d(r^2)."""
        r2a = np.asarray(r2, dtype=np.float64)
        one = np.ones_like(r2a)
        if self.constant is not None:
            f = np.stack([one * c for c in self.constant], axis=-1)
            return f, np.zeros_like(f)
        if self.ca is None:
            raise ValueError("Chroma needs either CA coefficients or constant scales")
        r0, r2c, b0, b2c = self.ca
        f = np.stack([1 + r0 + r2c * r2a, one, 1 + b0 + b2c * r2a], axis=-1)
        df = np.stack([one * r2c, 0 * one, one * b2c], axis=-1)
        return f, df


def interpolate_ca(
    relief_m: float, knots_m: list[float], ca: list[list[float]], mode: str
) -> tuple[float, ...]:
    """CA at an eye relief: linear between the calibration reliefs; outside them clamp (SDK) or extrapolate."""
    (e0, e1), (c0, c1) = knots_m, ca
    w = (relief_m - e0) / (e1 - e0)
    if mode == "clamp":
        w = min(max(w, 0.0), 1.0)
    return tuple(a + w * (b - a) for a, b in zip(c0, c1, strict=True))
