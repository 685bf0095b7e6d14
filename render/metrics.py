"""Image error in display space: PSNR and SSIM (scikit-image), FLIP (flip-evaluator) at the DK2's ppd.

The metric packages belong to the ``bench`` extra and are reached through render/metric_libs.py, which
imports them lazily, so the runtime never needs them. Images are H x W x 3, uint8 (0-255) or float in
[0, 1], display-referred sRGB.

FLIP needs the viewing condition as pixels per degree. Seen through the DK2's lens the panel is a
monitor 0.036 m away (MetersPerTanAngleAtCenter) that is 0.12576 m / 1920 px wide, i.e. 9.59 ppd at the
lens centre, rising to ~11.9 (tangential) at 54 deg; ``ppd=10`` (the default) is the representative
single value, :func:`dk2_viewing_condition` gives the exact centre figures.
"""

from __future__ import annotations

import math
from typing import TypedDict

import numpy as np
from numpy.typing import ArrayLike, NDArray
from riftd.render.metric_libs import (
    flip_error_map,
    peak_signal_noise_ratio,
    structural_similarity,
)
from riftd.render.optics import Hmd

__all__ = [
    "RegionError",
    "ViewingCondition",
    "as_float_image",
    "dk2_viewing_condition",
    "flip",
    "flip_map",
    "psnr",
    "region_errors",
    "ssim",
    "ssim_map",
]

F32 = NDArray[np.float32]


class RegionError(TypedDict):
    """region_errors: one region's figures."""

    pixels: int
    flip: float
    psnr: float
    ssim: float
    mae_rgb: list[float]  # mean absolute error per channel, 0-255 units


class ViewingCondition(TypedDict):
    """FLIP's viewing condition: ``vc`` [distance m, display width px, display width m] and the ppd."""

    vc: list[float]
    ppd: float


def as_float_image(img: ArrayLike, name: str = "image") -> F32:
    """float32 H x W x 3 in [0, 1] from uint8 or float input; errors name the argument."""
    a = np.asarray(img)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"{name} must be H x W x 3, got shape {a.shape}")
    if a.dtype == np.uint8:
        scaled: F32 = a.astype(np.float32) / np.float32(255.0)
        return scaled
    if not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"{name} must be uint8 or float, got {a.dtype}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} has {int((~np.isfinite(a)).sum())} non-finite values")
    if a.min() < -1e-6 or a.max() > 1 + 1e-6:
        raise ValueError(f"{name} must lie in [0, 1] (got {a.min():.4g} .. {a.max():.4g})")
    out: F32 = np.clip(a, 0.0, 1.0).astype(np.float32)
    return out


def _pair(ref: ArrayLike, img: ArrayLike) -> tuple[F32, F32]:
    r, i = as_float_image(ref, "ref"), as_float_image(img, "img")
    if r.shape != i.shape:
        raise ValueError(f"ref and img differ in shape: {r.shape} vs {i.shape}")
    return r, i


def _mask(mask: ArrayLike | None, shape: tuple[int, ...]) -> NDArray[np.bool_] | None:
    if mask is None:
        return None
    m = np.asarray(mask, dtype=bool)
    if m.shape != shape[:2]:
        raise ValueError(f"mask must be {shape[:2]}, got {m.shape}")
    if not m.any():
        raise ValueError("mask selects no pixels")
    return m


def psnr(ref: ArrayLike, img: ArrayLike, mask: ArrayLike | None = None) -> float:
    """Peak signal-to-noise ratio in dB (data range 1); ``inf`` for identical images. Optional pixel mask."""
    r, i = _pair(ref, img)
    m = _mask(mask, r.shape)
    if m is not None:
        r, i = r[m], i[m]
    mse = float(np.mean((r.astype(np.float64) - i.astype(np.float64)) ** 2))
    if mse == 0.0:
        return math.inf  # skimage would divide by zero here
    return peak_signal_noise_ratio(r, i)


def ssim(ref: ArrayLike, img: ArrayLike, mask: ArrayLike | None = None) -> float:
    """Mean structural similarity (scikit-image, 7x7 window, colour channels); mean over ``mask`` if given."""
    r, i = _pair(ref, img)
    m = _mask(mask, r.shape)
    mean, full = structural_similarity(r, i)
    if m is None:
        return mean
    return float(full.mean(axis=-1)[m].mean())


def ssim_map(ref: ArrayLike, img: ArrayLike) -> NDArray[np.float64]:
    """Per-pixel SSIM [H, W] (scikit-image, 7x7 window, mean over the colour channels)."""
    r, i = _pair(ref, img)
    _, full = structural_similarity(r, i)
    out: NDArray[np.float64] = full.mean(axis=-1)
    return out


def region_errors(
    ref: ArrayLike, img: ArrayLike, regions: dict[str, NDArray[np.bool_]], ppd: float = 10.0
) -> dict[str, RegionError]:
    """FLIP, PSNR, SSIM and per-channel mean absolute error (0-255 units) inside each named pixel mask.

    The FLIP and SSIM maps are computed once over the whole image (their filters see the neighbourhood,
    as in the whole-image figures) and averaged per region; PSNR comes from the region's MSE.
    """
    r, i = _pair(ref, img)
    fmap = flip_map(r, i, ppd)
    smap = ssim_map(r, i)
    diff = r.astype(np.float64) - i.astype(np.float64)
    out: dict[str, RegionError] = {}
    for name, mask in regions.items():
        m = _mask(mask, r.shape)
        assert m is not None  # a mask was given
        d = diff[m]
        mse = float(np.mean(d * d))
        out[name] = {
            "pixels": int(np.count_nonzero(m)),
            "flip": float(fmap[m].mean()),
            "psnr": math.inf if mse == 0.0 else float(-10.0 * math.log10(mse)),
            "ssim": float(smap[m].mean()),
            "mae_rgb": [float(v) for v in np.abs(d).mean(axis=0) * 255.0],
        }
    return out


def flip_map(ref: ArrayLike, img: ArrayLike, ppd: float = 10.0) -> F32:
    """Per-pixel LDR FLIP error [H, W] in [0, 1] at ``ppd`` pixels per degree."""
    if not (math.isfinite(ppd) and ppd > 0):
        raise ValueError(f"ppd must be a positive number, got {ppd!r}")
    r, i = _pair(ref, img)
    err, used = flip_error_map(r, i, ppd)
    if abs(used - ppd) > 1e-6 * ppd:
        raise RuntimeError(f"flip-evaluator ignored ppd={ppd} (used {used})")
    return err


def flip(ref: ArrayLike, img: ArrayLike, ppd: float = 10.0, mask: ArrayLike | None = None) -> float:
    """Mean LDR FLIP error (0 = identical) at the DK2's ~10 pixels per degree; mean over ``mask`` if given."""
    err = flip_map(ref, img, ppd)
    m = _mask(mask, err.shape)
    return float(err.mean() if m is None else err[m].mean())


def dk2_viewing_condition(hmd: Hmd) -> ViewingCondition:
    """FLIP's viewing condition for the DK2 seen through its lens, from the HMD config.

    ``vc`` is FLIP's [distance m, display width px, display width m]; ``ppd`` the equivalent figure at the
    lens centre (9.59): distance x pixels per metre x pi / 180.
    """
    dist = float(hmd.config["lens"]["meters_per_tan_angle_at_centre"])
    width_px = int(hmd.resolution[0])
    width_m = float(hmd.config["panel"]["size_m"][0])
    return {"vc": [dist, width_px, width_m], "ppd": dist * width_px / width_m * math.pi / 180.0}
