"""The ``matched`` sampling mode: rays per display pixel from the lens and the eye (docs/render.md,
"Lens-matched density").

Each 4x4 block asks for ``n = quality * D(e) * A`` samples per pixel, where

- ``A`` is the solid angle of one display pixel at the block centre (deg^2), from the lens Jacobian:
  ``1 / (display_radial * display_tangential)`` of ``Hmd.local_density`` (pixels per degree, both axes);
- ``D(e) = (60 / MAR(e))^2`` is the eye's acuity as a sampling density (samples per deg^2: one sample
  per minimum angle of resolution along each axis, the Nyquist rate of a grating of period 2 MAR), with
  the linear law ``MAR(e) = MAR0 (1 + e / E2)`` (arcmin; Levi, Klein & Aitsebaomo 1985; Strasburger,
  Rentschler & Juttner 2011), ``e`` the block's eccentricity from the gaze or, without one, the lens axis;
- ``quality`` is the one knob (1 = the acuity model as configured).

The block gets the sparsest tier that still delivers ``n`` (1/16, 1/4, 1 ray per pixel), or, where
``n > 1``, 2x2 stratified rays per pixel (``SS_TIER``). The constants live in configs/hmd ``[sampling]``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import replace

import numpy as np
from numpy.typing import ArrayLike, NDArray
from riftd.render.optics import Hmd, HmdKey, eye_index
from riftd.render.settings import QUALITY_MAX

__all__ = [
    "QUALITY_MAX",
    "SS_SUB",
    "SS_TIER",
    "TIER_RAYS_PER_PX",
    "acuity_density",
    "block_solid_angle",
    "matched_tier_map",
    "ray_model",
    "rays_per_pixel",
    "required_spp",
    "tiers_for_spp",
]

SS_TIER = 3  # tier value of a block traced with SS_SUB x SS_SUB stratified rays per pixel
SS_SUB = 2
#: Rays per display pixel of tiers 0, 1, 2 (spacing 1, 2, 4) and SS_TIER.
TIER_RAYS_PER_PX = (1.0, 0.25, 1.0 / 16.0, float(SS_SUB * SS_SUB))

F64 = NDArray[np.float64]
_BLOCK = 4
_CACHE_SIZE = 8
_AREAS: dict[tuple[HmdKey, int], F64] = {}


def acuity_density(ecc_deg: ArrayLike, mar0_arcmin: float, e2_deg: float) -> F64:
    """Samples per deg^2 the eye resolves at eccentricity ``ecc_deg`` (degrees): (60 / MAR(e))^2."""
    if not (mar0_arcmin > 0 and e2_deg > 0 and math.isfinite(mar0_arcmin) and math.isfinite(e2_deg)):
        raise ValueError(f"acuity needs mar0_arcmin > 0 and e2_deg > 0, got {mar0_arcmin}, {e2_deg}")
    e = np.maximum(np.asarray(ecc_deg, dtype=np.float64), 0.0)
    mar = mar0_arcmin * (1.0 + e / e2_deg)
    out: F64 = (60.0 / mar) ** 2
    return out


def block_solid_angle(hmd: Hmd, eye: int | str) -> F64:
    """Solid angle (deg^2) of one display pixel at each 4x4 block's centre, float64 [blocks_y, blocks_x].

    From the lens Jacobian (``Hmd.local_density``: pixels per degree radially and tangentially); cached
    per HMD setting, read-only.
    """
    e = eye_index(eye)
    key = (hmd.cache_key, e)
    if key not in _AREAS:
        if len(_AREAS) >= _CACHE_SIZE:
            _AREAS.pop(next(iter(_AREAS)))
        vw, vh = hmd.viewport_size
        bx = hmd.viewport_x0(e) + _BLOCK * np.arange(vw // _BLOCK) + _BLOCK / 2
        by = _BLOCK * np.arange(vh // _BLOCK) + _BLOCK / 2
        px, py = np.meshgrid(bx, by)
        d = hmd.display_offset(px, py, e)
        dens = hmd.local_density(np.hypot(d[..., 0], d[..., 1]))
        per_px = dens["display_radial"] * dens["display_tangential"]  # pixels per deg^2
        area: F64 = np.where(np.isfinite(per_px) & (per_px > 0), 1.0 / np.maximum(per_px, 1e-300), 0.0)
        area.setflags(write=False)
        _AREAS[key] = area
    return _AREAS[key]


def required_spp(area_deg2: ArrayLike, ecc_deg: ArrayLike, quality: float, mar0: float, e2: float) -> F64:
    """Samples per display pixel asked for: quality x acuity density x pixel solid angle."""
    if not (math.isfinite(quality) and 0 < quality <= QUALITY_MAX):
        raise ValueError(f"matched quality must be in (0, {QUALITY_MAX:g}], got {quality!r}")
    out: F64 = quality * acuity_density(ecc_deg, mar0, e2) * np.asarray(area_deg2, dtype=np.float64)
    return out


def tiers_for_spp(n: ArrayLike) -> NDArray[np.uint8]:
    """The sparsest tier whose rays per pixel reach ``n``; SS_TIER where ``n > 1`` (capped at 4 rays)."""
    v = np.asarray(n, dtype=np.float64)
    t = np.where(v > 1.0, SS_TIER, np.where(v > 0.25, 0, np.where(v > 1.0 / 16.0, 1, 2)))
    return t.astype(np.uint8)


def matched_tier_map(
    hmd: Hmd, eye: int | str, quality: float | None = None, centre_tan: ArrayLike = (0.0, 0.0)
) -> NDArray[np.uint8]:
    """Tier per 4x4 block (0, 1, 2 or SS_TIER), uint8 [blocks_y, blocks_x]; ``quality`` None = the HMD
    config's ``matched_quality``; ``centre_tan``: the gaze tan-angle (x, y up), default the lens axis."""
    from riftd.render.raycount import block_eccentricity  # raycount imports this module

    s = hmd.config["sampling"]
    q = float(s["matched_quality"] if quality is None else quality)
    ecc = block_eccentricity(hmd, eye, centre_tan)
    n = required_spp(block_solid_angle(hmd, eye), ecc, q, float(s["mar0_arcmin"]), float(s["mar_e2_deg"]))
    return tiers_for_spp(n)


def rays_per_pixel(hmd: Hmd, quality: float | None = None) -> float:
    """Mean rays per display pixel of the matched tier map (both eyes, lens axis, chroma off)."""
    per_block = [np.asarray(TIER_RAYS_PER_PX)[matched_tier_map(hmd, e, quality)] for e in (0, 1)]
    return float(np.mean(np.concatenate(per_block, axis=1)))


def ray_model(sampling: Mapping[str, object]) -> Callable[[float, int], float]:
    """The frame governor's cost model: rays per display pixel as a function of (quality scale, render
    scale), on the bundled DK2 optics with this ``[sampling]`` table (its ``matched_quality`` scaled);
    memoised."""
    hmd = Hmd.load()
    hmd = replace(hmd, config={**hmd.config, "sampling": dict(sampling)})
    base = float(hmd.config["sampling"]["matched_quality"])
    memo: dict[tuple[float, int], float] = {}

    def rays(q: float, scale: int) -> float:
        if (q, scale) not in memo:
            memo[(q, scale)] = rays_per_pixel(hmd.at_scale(scale), base * q) / (scale * scale)
        return memo[(q, scale)]

    return rays
