"""Analytic primary-ray counts per sampling mode, and the sampling-tier geometry shared with the GPU.

The definition (docs/render.md, "Sampling tiers") in short: each eye viewport is cut into 4x4-pixel
blocks aligned to the viewport origin; a block's eccentricity is the angle between the green ray through
its centre (a pixel corner) and a centre direction (lens axis, or the gaze for ``foveated``); ring radii
give the tier t (0, 1, 2 = spacing 1, 2, 4 px); inside a block, pixel (x, y) (eye-local) is traced iff
``x % 2**t == 0 and y % 2**t == 0``; ``matched`` takes its block tiers from render/matched.py, whose
extra tier SS_TIER traces every pixel with 2x2 stratified rays (counted as "ss2x2"); the ``sdk`` FOV mask drops samples whose green tan is outside the
DefaultEyeFov rectangle. Chroma ``rgb`` traces 3 rays per sample. The GPU's atomic counters must equal
these numbers; uploading :func:`tier_map` (and :func:`fov_mask` for ``sdk``) as textures makes the GPU's
per-pixel decisions identical to these, independent of float32 rounding near the ring and FOV borders.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NotRequired, TypedDict

import numpy as np
from numpy.typing import ArrayLike, NDArray
from riftd.render.frame_stats import SS_TIER_NAME, TIER_NAMES
from riftd.render.matched import SS_SUB, SS_TIER, matched_tier_map
from riftd.render.optics import Hmd, HmdKey, eye_index, tan_to_dir
from riftd.render.settings import MODES

__all__ = [
    "BLOCK",
    "DIRECT_SDK_FOV_PER_EYE",
    "GUARD_B",
    "GUARD_MARGIN_PX",
    "GUARD_R",
    "ExpectedRays",
    "block_eccentricity",
    "count_rays",
    "fov_mask",
    "foveation_radii",
    "guard_map",
    "pixel_block_tiers",
    "ray_table",
    "resample_sources",
    "sample_tiers",
    "tier_map",
]

BLOCK = 4  # pixels; the coarsest tier's spacing
DIRECT_SDK_FOV_PER_EYE = 915_868  # the doc's figure; reproduced in tests, not used here
_CACHE_SIZE = 8  # entries kept per per-pixel cache (each HMD setting has its own)

F64 = NDArray[np.float64]
#: A pair of per-eye gaze tan-angles ((lx, ly), (rx, ry)), y up.
GazePair = Sequence[ArrayLike]


def foveation_radii(fovea_deg: float, falloff_deg: float) -> tuple[float, float]:
    """Ring radii of the linear acuity falloff: spacing k allowed where 1 + max(0, e - fovea)/falloff >= k."""
    if not (falloff_deg > 0 and fovea_deg >= 0):
        raise ValueError(
            f"foveation needs fovea_deg >= 0 and falloff_deg > 0, got {fovea_deg}, {falloff_deg}"
        )
    return fovea_deg + 1.0 * falloff_deg, fovea_deg + 3.0 * falloff_deg


_BLOCK_DIRS: dict[tuple[HmdKey, int], F64] = {}


def _block_dirs(hmd: Hmd, e: int) -> F64:
    """Unit green ray directions [270, 240, 3] through each 4x4 block's centre, cached per HMD setting."""
    key = (hmd.cache_key, e)
    if key not in _BLOCK_DIRS:
        if len(_BLOCK_DIRS) >= _CACHE_SIZE:
            _BLOCK_DIRS.pop(next(iter(_BLOCK_DIRS)))
        vw, vh = hmd.viewport_size
        x0 = hmd.viewport_x0(e)
        bx = x0 + BLOCK * np.arange(vw // BLOCK) + BLOCK / 2
        by = BLOCK * np.arange(vh // BLOCK) + BLOCK / 2
        px, py = np.meshgrid(bx, by)
        d = tan_to_dir(hmd.forward(px, py, e)[..., 1, :])
        d.setflags(write=False)
        _BLOCK_DIRS[key] = d
    return _BLOCK_DIRS[key]


def block_eccentricity(hmd: Hmd, eye: int | str, centre_tan: ArrayLike = (0.0, 0.0)) -> F64:
    """Degrees between each 4x4 block's centre green ray and the centre direction: float64 [270, 240]."""
    d = _block_dirs(hmd, eye_index(eye))
    c = tan_to_dir(np.asarray(centre_tan, dtype=np.float64))
    # atan2(|a x b|, a . b): accurate at small angles, where arccos(a . b) loses digits.
    cross = np.linalg.norm(np.cross(d, c), axis=-1)
    ecc: F64 = np.degrees(np.arctan2(cross, d @ c))
    return ecc


def tier_map(
    hmd: Hmd, eye: int | str, radii_deg: ArrayLike, centre_tan: ArrayLike = (0.0, 0.0)
) -> NDArray[np.uint8]:
    """Tier per 4x4 block, uint8 [270, 240]: the number of ring radii <= the block's eccentricity."""
    r = np.asarray(radii_deg, dtype=np.float64)
    if r.shape != (2,) or not (np.isfinite(r).all() and 0 <= r[0] <= r[1]):
        raise ValueError(f"ring radii must be 2 ascending finite angles >= 0 (degrees), got {radii_deg!r}")
    ecc = block_eccentricity(hmd, eye, centre_tan)
    return np.searchsorted(r, ecc, side="right").astype(np.uint8)


_MASKS: dict[tuple[HmdKey, int], NDArray[np.bool_]] = {}


def fov_mask(hmd: Hmd, eye: int | str) -> NDArray[np.bool_]:
    """True per eye pixel [1080, 960] whose green tan lies inside the DefaultEyeFov rectangle (closed).

    Cached per HMD setting (a full-eye forward map is the expensive part of every count); read-only.
    """
    key = (hmd.cache_key, eye_index(eye))
    if key not in _MASKS:
        if len(_MASKS) >= _CACHE_SIZE:
            _MASKS.pop(next(iter(_MASKS)))
        mask = hmd.inside_fov(hmd.forward_eye(eye)[..., 1, :], eye)
        mask.setflags(write=False)
        _MASKS[key] = mask
    return _MASKS[key]


# The GPU's float32 source points (k_lens_lut.glsl) agree with these float64 ones to ~1e-3 px; a bilinear
# footprint within this margin of an invalid texel gets its own ray, so the GPU never clamps a tap.
GUARD_MARGIN_PX = 0.05
GUARD_R, GUARD_B = 1, 2  # bits of the guard map
_SOURCES: dict[tuple[HmdKey, int], F64] = {}
_GUARDS: dict[tuple[HmdKey, int, str], NDArray[np.uint8]] = {}


def resample_sources(hmd: Hmd, eye: int | str) -> F64:
    """Framebuffer points [1080, 960, 2 (R, B), 2] whose green ray carries this pixel's R / B tan-angle.

    Chroma ``resample`` reads R and B there; NaN where no display point has that green tan (beyond the
    model's range). Cached per HMD setting; read-only.
    """
    e = eye_index(eye)
    key = (hmd.cache_key, e)
    if key not in _SOURCES:
        if len(_SOURCES) >= _CACHE_SIZE:
            _SOURCES.pop(next(iter(_SOURCES)))
        # The map is radial: source radius r_s(r) = T_g^-1(T_c(r)). Solve it on a fine 1-D grid (spacing
        # ~0.02 px) and interpolate; per-pixel Newton solves would cost seconds per setting.
        d = hmd.display_offset(*hmd.pixel_centres(e), e)
        r = np.hypot(d[..., 0], d[..., 1])
        grid = np.linspace(0.0, float(r.max()) * 1.001 + 1e-9, 65537)
        tc, _ = hmd.channel_radius(grid)
        cx, cy = hmd.model_centre_px(e)
        safe = np.where(r > 0, r, 1.0)
        chans = []
        for c in (0, 2):
            rs, ok, _ = hmd.inverse_radius(tc[:, c], "g")
            rs = np.where(ok, rs, np.nan)  # interp of a NaN neighbour gives NaN: no source there
            scale = np.where(r > 0, np.interp(r, grid, rs) / safe, 1.0) * hmd.px_per_tan
            chans.append(np.stack([cx + d[..., 0] * scale, cy - d[..., 1] * scale], axis=-1))
        src = np.stack(chans, axis=-2)
        src.setflags(write=False)
        _SOURCES[key] = src
    return _SOURCES[key]


def guard_map(hmd: Hmd, eye: int | str, fov: str = "panel") -> NDArray[np.uint8]:
    """Per eye pixel [1080, 960] uint8: GUARD_R | GUARD_B where resample traces that channel's own ray.

    A displayed pixel's R or B value is resampled bilinearly from the green image at its source point
    (:func:`resample_sources`); where that footprint (widened by GUARD_MARGIN_PX) reaches a texel that is off
    the eye's viewport or not displayed (``fov`` = "sdk"), the tap would clamp or renormalise onto the
    wrong texels, so the channel is traced instead: the guard band that keeps resample exact at the edge.
    """
    e = eye_index(eye)
    key = (hmd.cache_key, e, fov)
    if key not in _GUARDS:
        if len(_GUARDS) >= _CACHE_SIZE:
            _GUARDS.pop(next(iter(_GUARDS)))
        vw, vh = hmd.viewport_size
        shown = fov_mask(hmd, e) if fov == "sdk" else np.ones((vh, vw), dtype=bool)
        padded = np.zeros((vh + 6, vw + 6), dtype=bool)  # 3 invalid texels around the viewport
        padded[3:-3, 3:-3] = shown
        src = resample_sources(hmd, e)
        out = np.zeros((vh, vw), dtype=np.uint8)
        for k, bit in ((0, GUARD_R), (1, GUARD_B)):
            x = src[..., k, 0] - hmd.viewport_x0(e) - 0.5
            y = src[..., k, 1] - 0.5
            finite = np.isfinite(x) & np.isfinite(y)
            x, y = np.where(finite, x, -10.0), np.where(finite, y, -10.0)
            lo_x = np.clip(np.floor(x - GUARD_MARGIN_PX), -3, vw + 1).astype(np.intp)
            hi_x = np.clip(np.floor(x + GUARD_MARGIN_PX) + 1, -3, vw + 2).astype(np.intp)
            lo_y = np.clip(np.floor(y - GUARD_MARGIN_PX), -3, vh + 1).astype(np.intp)
            hi_y = np.clip(np.floor(y + GUARD_MARGIN_PX) + 1, -3, vh + 2).astype(np.intp)
            ok = finite.copy()
            for dy in range(3):
                for dx in range(3):
                    tx, ty = np.minimum(lo_x + dx, hi_x), np.minimum(lo_y + dy, hi_y)
                    ok &= padded[ty + 3, tx + 3]
            out |= np.where(shown & ~ok, np.uint8(bit), np.uint8(0))
        out.setflags(write=False)
        _GUARDS[key] = out
    return _GUARDS[key]


def _radii(
    hmd: Hmd, mode: str, radii_deg: ArrayLike | None, fovea_deg: float | None, falloff_deg: float | None
) -> tuple[float, ...]:
    s = hmd.config["sampling"]
    if mode == "adaptive":
        radii = np.asarray(radii_deg if radii_deg is not None else s["adaptive_radii_deg"], np.float64)
        return tuple(float(r) for r in radii.reshape(-1))
    fovea = float(s["fovea_deg"] if fovea_deg is None else fovea_deg)
    falloff = float(s["falloff_deg"] if falloff_deg is None else falloff_deg)
    return foveation_radii(fovea, falloff)


def pixel_block_tiers(
    hmd: Hmd,
    eye: int | str,
    mode: str,
    radii_deg: ArrayLike | None = None,
    fovea_deg: float | None = None,
    falloff_deg: float | None = None,
    gaze: ArrayLike | None = None,
    quality: float | None = None,
) -> NDArray[np.int8]:
    """Per eye pixel [1080, 960], int8: the tier of the 4x4 block it lies in (0 everywhere in full mode).

    ``quality``: matched mode's knob (None = the HMD config's)."""
    vw, vh = hmd.viewport_size
    if mode == "full":
        return np.zeros((vh, vw), dtype=np.int8)
    centre: ArrayLike = (0.0, 0.0) if mode == "adaptive" or gaze is None else gaze
    if mode == "matched":
        blocks = matched_tier_map(hmd, eye, quality, centre)
    else:
        blocks = tier_map(hmd, eye, _radii(hmd, mode, radii_deg, fovea_deg, falloff_deg), centre)
    return np.repeat(np.repeat(blocks, BLOCK, axis=0), BLOCK, axis=1).astype(np.int8)


def sample_tiers(
    hmd: Hmd,
    eye: int | str,
    mode: str,
    fov: str = "panel",
    radii_deg: ArrayLike | None = None,
    fovea_deg: float | None = None,
    falloff_deg: float | None = None,
    gaze: ArrayLike | None = None,
    quality: float | None = None,
) -> NDArray[np.int8]:
    """Per eye pixel [1080, 960], int8: the tier of the ray traced there, -1 where no ray is traced
    (SS_TIER: SS_SUB x SS_SUB rays at that pixel).

    ``gaze`` (foveated, matched): the gaze tan-angle (x, y up) for this eye, default the lens axis.
    """
    if mode not in ("full", "adaptive", "foveated", "matched"):
        raise ValueError(f"direct sampling mode must be full, adaptive, foveated or matched, got {mode!r}")
    if fov not in ("panel", "sdk"):
        raise ValueError(f"fov must be 'panel' or 'sdk', got {fov!r}")
    vw, vh = hmd.viewport_size
    if mode == "full":
        tiers = np.zeros((vh, vw), dtype=np.int8)
    else:
        per_px = pixel_block_tiers(hmd, eye, mode, radii_deg, fovea_deg, falloff_deg, gaze, quality)
        step = np.where(per_px == SS_TIER, 1, 1 << per_px.astype(np.int32)).astype(np.int32)
        x = np.arange(vw)[None, :]
        y = np.arange(vh)[:, None]
        on_lattice = (x % step == 0) & (y % step == 0)
        tiers = np.where(on_lattice, per_px, np.int8(-1)).astype(np.int8)
    if fov == "sdk":
        tiers = np.where(fov_mask(hmd, eye), tiers, np.int8(-1)).astype(np.int8)
    return tiers


class ExpectedRays(TypedDict):
    """count_rays: the raycaster's FrameStats.rays names, and what the frame displays."""

    primary: int
    primary_by_eye: list[int]
    primary_by_tier: dict[str, int]
    primary_by_channel: dict[str, int]
    pixels_reconstructed: int
    pixels_displayed: NotRequired[int]  # direct modes
    render_target: NotRequired[list[int]]  # conventional: the eye buffer (width, height)
    guard: NotRequired[int]  # chroma resample: the guard band's own R and B rays


def count_rays(
    hmd: Hmd,
    mode: str,
    chroma: str = "off",
    fov: str = "panel",
    density: float = 1.0,
    radii_deg: ArrayLike | None = None,
    fovea_deg: float | None = None,
    falloff_deg: float | None = None,
    gaze: GazePair | None = None,
    quality: float | None = None,
) -> ExpectedRays:
    """Expected primary rays for one stereo frame, with the key names of the raycaster's FrameStats.rays.

    ``gaze``: None or a pair of per-eye gaze tan-angles ((lx, ly), (rx, ry)), foveated and matched.
    ``quality``: matched mode's knob (None = the HMD config's).
    Conventional: 2 x render-target pixels at ``density``; chroma is done by the warp's three taps, so it
    does not change the count. Direct modes: traced samples x (3 if chroma == "rgb").
    """
    if chroma not in ("off", "rgb", "resample"):
        raise ValueError(f"chroma must be 'off', 'rgb' or 'resample', got {chroma!r}")
    if mode == "conventional":
        w, h = hmd.render_target_size(density)
        n = w * h
        return {
            "primary": 2 * n,
            "primary_by_eye": [n, n],
            "primary_by_tier": {"1x1": 2 * n},
            "primary_by_channel": {"rgb": 2 * n},
            "pixels_reconstructed": 0,
            "render_target": [w, h],
        }
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    per_ray = 3 if chroma == "rgb" else 1
    names = (*TIER_NAMES, SS_TIER_NAME) if mode == "matched" else TIER_NAMES
    subs = [1] * len(TIER_NAMES) + [SS_SUB * SS_SUB]  # rays per traced pixel of each tier
    by_eye: list[int] = []
    by_tier, reconstructed, displayed = dict.fromkeys(names, 0), 0, 0
    guard = {"r": 0, "b": 0}
    for e in (0, 1):
        g = None if gaze is None else gaze[e]
        tiers = sample_tiers(hmd, e, mode, fov, radii_deg, fovea_deg, falloff_deg, g, quality)
        counts = np.bincount(tiers[tiers >= 0].astype(np.intp), minlength=len(names))
        rays = [int(c) * sub * per_ray for c, sub in zip(counts, subs, strict=False)]
        for name, n in zip(names, rays, strict=False):
            by_tier[name] += n
        traced = int(counts.sum())
        extra = 0
        if chroma == "resample":  # the guard band's own R / B rays, counted in their block's tier
            gm = guard_map(hmd, e, fov)
            block = pixel_block_tiers(hmd, e, mode, radii_deg, fovea_deg, falloff_deg, g, quality)
            for bit, ch in ((GUARD_R, "r"), (GUARD_B, "b")):
                own = (gm & bit) != 0
                guard[ch] += int(np.count_nonzero(own))
                extra += int(np.count_nonzero(own))
                for t, name in enumerate(names):
                    by_tier[name] += int(np.count_nonzero(own & (block == t)))
        by_eye.append(sum(rays) + extra)
        shown = int(fov_mask(hmd, e).sum()) if fov == "sdk" else tiers.size
        displayed += shown
        reconstructed += shown - traced
    total = sum(by_eye)
    if chroma == "rgb":
        channels = {c: total // 3 for c in "rgb"}
    elif chroma == "resample":
        channels = {"r": guard["r"], "g": total - guard["r"] - guard["b"], "b": guard["b"]}
    else:
        channels = {"rgb": total}
    out: ExpectedRays = {
        "primary": total,
        "primary_by_eye": by_eye,
        "primary_by_tier": by_tier,
        "primary_by_channel": channels,
        "pixels_reconstructed": reconstructed,
        "pixels_displayed": displayed,
    }
    if chroma == "resample":
        out["guard"] = guard["r"] + guard["b"]
    return out


def ray_table(hmd: Hmd, density: float = 1.0) -> dict[str, dict[str, int]]:
    """The ray table: {conventional, direct_panel, direct_sdk_fov, adaptive, foveated, matched} -> primary,
    primary_rgb."""
    rows = {
        "conventional": ("conventional", "panel"),
        "direct_panel": ("full", "panel"),
        "direct_sdk_fov": ("full", "sdk"),
        "adaptive": ("adaptive", "panel"),
        "foveated": ("foveated", "panel"),
        "matched": ("matched", "panel"),
    }
    out: dict[str, dict[str, int]] = {}
    for key, (mode, fov) in rows.items():
        off = count_rays(hmd, mode, "off", fov, density)
        rgb = count_rays(hmd, mode, "rgb", fov, density)
        out[key] = {"primary": off["primary"], "primary_rgb": rgb["primary"]}
    return out
