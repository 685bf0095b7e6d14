"""What the raycaster renders: ``RenderSettings`` and the choices each of its fields takes.

The option tuples and ranges here are the one definition the CLI, the daemon's config and the frame
governor read (``DENSITY_RANGE``, ``RENDER_SCALES``, ``CHROMAS``, ...).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

MODES = ("full", "adaptive", "foveated", "matched", "conventional")
BASELINES = ("sdk", "clamp", "black")  # conventional's warp: see render/baseline.py
CHROMAS = ("off", "rgb", "resample")
FOVS = ("panel", "sdk")
AOVS = ("origin", "raydir", "depth", "id", "prim")
AOV_FRAMES = ("eye", "world")
BVH_CHOICES = ("auto", "on", "off")
# "auto" traverses a BVH for scenes with meshes, and for analytic objects only from this many (spheres and
# boxes): below it the per-object loops cost less than the traversal.
BVH_AUTO_MIN_OBJECTS = 16
# Conventional eye-buffer density: one range for the CLI, the daemon config and these settings
# (0.1 = a 118 x 146 eye buffer, 3.0 = 3546 x 4383, about 2 x 124 MB of rgba16f).
DENSITY_RANGE = (0.1, 3.0)
RENDER_SCALES = (1, 2)  # display pixels per grid pixel and axis (RenderSettings.scale)
TEMPORALS = ("off", "accumulate")  # RenderSettings.temporal: render/temporal.py
RECONSTRUCTS = ("bilinear", "cubic")  # RenderSettings.reconstruct: shaders/k_reconstruct.glsl
SAMPLED_MODES = ("adaptive", "foveated", "matched")  # tier maps and reconstruction
QUALITY_MAX = 1e4  # matched quality knob's upper bound (render/matched.py)

#: Per-eye gaze tan-angles ((lx, ly), (rx, ry)), y up.
Gaze = tuple[tuple[float, float], tuple[float, float]]
#: validate()'s checker: raises ValueError with the message when the condition is false.
_Check = Callable[[object, str], None]


@dataclass(frozen=True)
class RenderSettings:
    """What to render. ``None`` fields take the HMD config's ``[sampling]`` defaults.

    - mode: full | adaptive | foveated | matched | conventional; fov: panel | sdk (black outside the SDK's
      DefaultEyeFov rectangle).
    - chroma: off (one green-tan ray per pixel for all channels) | rgb (one ray per channel, each with its
      own tan-angle) | resample (one green-tan ray per pixel; R and B read bilinearly from the traced
      image at the display points whose green ray has that channel's tan: CA corrected without extra rays).
    - density: conventional eye-buffer pixel density (1.0 = 1182 x 1461 per eye), DENSITY_RANGE.
    - baseline: conventional warp sampling: sdk (clamp-to-edge taps and the SDK's edge vignette, as
      LibOVR 0.4.4 shipped it) | clamp (clamp-to-edge, no vignette) | black (0 outside the eye buffer).
    - tiers: adaptive ring radii in degrees of eccentricity from the lens axis (ascending pair).
    - fovea_deg / falloff_deg: foveated rings at fovea + falloff and fovea + 3 falloff around the gaze.
    - quality: matched mode's knob, a scale of the required samples per pixel (acuity density x pixel
      solid angle, render/matched.py); None = the HMD config's ``matched_quality``.
    - reconstruct: how sampled modes fill untraced pixels: "bilinear" or "cubic" (Catmull-Rom over the
      traced lattice, shaders/k_reconstruct.glsl).
    - gaze: per-eye gaze tan-angles ((lx, ly), (rx, ry)), y up; None = the lens axis. render() may override.
    - model: lens model ("sdk" | "power" | "panotools"), None = the HMD config's; spline / power_p /
      eye_relief_m likewise override the Hmd (None = keep).
    - min_spacing: direct modes trace at most one ray per min_spacing x min_spacing pixels (1, 2 or 4:
      the 1x1 / 2x2 / 4x4 tier lattices; untraced pixels are reconstructed as in adaptive mode). The frame
      governor lowers it to stay in its time budget (riftd/daemon/governor.py). Conventional mode ignores it.
    - scale: render scale of the direct modes, 1 or 2 (RENDER_SCALES): at 2 the pipeline traces and
      reconstructs a half-resolution grid through the same lens model (``Hmd.at_scale``), then one
      upscale pass fills every display pixel bilinearly within its eye (the frame governor's last step,
      dynamic resolution). Ray counts then refer to grid pixels. Conventional mode ignores it.
    - spp: n for n x n stratified sub-samples per pixel (the bench reference; full mode only).
    - shader: "scene" (generated for the scene's features) or "all" (every analytic feature compiled in).
    - temporal: "off" | "accumulate" (see can_accumulate and can_fill_gaps): full
      mode traces one ray per pixel at a sub-pixel jitter (R2 sequence by frame index) and blends it into
      a history reprojected by the pose change; the sampled modes move each cell's traced pixel by frame
      index and fill the untraced ones from that history (render/temporal.py); a settings change resets
      the history.
    - bvh: "auto" (a BVH for meshes and for >= BVH_AUTO_MIN_OBJECTS spheres + boxes), "on", or "off"
      (every ray tests every object; the benchmark's comparison).
    """

    mode: str = "full"
    chroma: str = "off"
    fov: str = "panel"
    density: float = 1.0
    baseline: str = "sdk"
    tiers: tuple[float, float] | None = None
    fovea_deg: float | None = None
    falloff_deg: float | None = None
    gaze: Gaze | None = None
    model: str | None = None
    spline: str | None = None
    power_p: float | None = None
    eye_relief_m: float | None = None
    min_spacing: int = 1
    scale: int = 1
    spp: int = 1
    shader: str = "scene"
    ipd_m: float = 0.064
    bvh: str = "auto"
    temporal: str = "off"
    quality: float | None = None
    reconstruct: str = "bilinear"

    def validate(self) -> RenderSettings:
        """This object, or ValueError naming the first field out of range."""

        def check(ok: object, msg: str) -> None:
            if not ok:
                raise ValueError(f"RenderSettings: {msg}")

        check(self.mode in MODES, f"mode must be one of {MODES}, got {self.mode!r}")
        check(self.chroma in CHROMAS, f"chroma must be one of {CHROMAS}, got {self.chroma!r}")
        check(self.fov in FOVS, f"fov must be one of {FOVS}, got {self.fov!r}")
        lo, hi = DENSITY_RANGE
        check(
            math.isfinite(self.density) and lo <= self.density <= hi,
            f"density must be in [{lo:g}, {hi:g}], got {self.density!r}",
        )
        check(self.baseline in BASELINES, f"baseline must be one of {BASELINES}, got {self.baseline!r}")
        self._validate_sampling(check)
        check(self.shader in ("scene", "all"), f"shader must be 'scene' or 'all', got {self.shader!r}")
        check(self.bvh in BVH_CHOICES, f"bvh must be one of {BVH_CHOICES}, got {self.bvh!r}")
        check(self.temporal in TEMPORALS, f"temporal must be one of {TEMPORALS}, got {self.temporal!r}")
        check(
            self.temporal == "off" or self.can_accumulate or self.can_fill_gaps,
            "temporal accumulate needs chroma off or resample, spp 1, scale 1, and either mode full with"
            " min_spacing 1, or mode adaptive / foveated / matched with fov panel and reconstruct bilinear",
        )
        check(math.isfinite(self.ipd_m) and 0 <= self.ipd_m < 0.2, f"ipd_m out of range: {self.ipd_m!r}")
        if self.gaze is not None:
            g = np.asarray(self.gaze, dtype=np.float64)
            check(
                g.shape == (2, 2) and np.isfinite(g).all(),
                f"gaze must be ((lx, ly), (rx, ry)), got {self.gaze!r}",
            )
        return self

    @property
    def can_accumulate(self) -> bool:
        """Whether full-mode accumulation (jittered rays) is valid for these settings: direct full mode,
        chroma off or resample, one ray per pixel (min_spacing 1, spp 1), scale 1. The daemon's
        ``render.temporal`` applies only here (riftd/daemon/render_process.py)."""
        return self.mode == "full" and not self.sampled and self._accumulable

    @property
    def can_fill_gaps(self) -> bool:
        """Whether sampled-mode accumulation (the history fills the untraced pixels) is valid: adaptive,
        foveated or matched on the whole panel (fov panel: every cell traces one pixel at each offset), the
        bilinear reconstruction, chroma off or resample, spp 1, scale 1."""
        return (
            self.mode in SAMPLED_MODES
            and self.fov == "panel"
            and self.reconstruct == "bilinear"
            and self._accumulable
        )

    @property
    def _accumulable(self) -> bool:
        return self.chroma != "rgb" and self.spp == 1 and self.scale == 1

    def _validate_sampling(self, check: _Check) -> None:
        """The tier rings, the lattice spacing, sub-samples and render scale."""
        if self.tiers is not None:
            t = tuple(float(v) for v in self.tiers)
            check(
                len(t) == 2 and all(math.isfinite(v) for v in t) and 0 <= t[0] <= t[1],
                f"tiers must be 2 ascending angles >= 0, got {self.tiers!r}",
            )
        for name, v in (("fovea_deg", self.fovea_deg), ("falloff_deg", self.falloff_deg)):
            check(v is None or (math.isfinite(v) and v >= 0), f"{name} must be >= 0, got {v!r}")
        check(self.falloff_deg is None or self.falloff_deg > 0, "falloff_deg must be > 0")
        check(isinstance(self.spp, int) and 1 <= self.spp <= 8, f"spp must be 1..8, got {self.spp!r}")
        check(self.spp == 1 or self.mode == "full", "spp > 1 only in full mode")
        check(self.min_spacing in (1, 2, 4), f"min_spacing must be 1, 2 or 4, got {self.min_spacing!r}")
        check(self.spp == 1 or self.min_spacing == 1, "spp > 1 only with min_spacing 1")
        check(
            isinstance(self.scale, int) and self.scale in RENDER_SCALES,
            f"scale must be one of {RENDER_SCALES}, got {self.scale!r}",
        )
        check(self.spp == 1 or self.scale == 1, "spp > 1 only at scale 1")
        q = self.quality
        check(
            q is None or (isinstance(q, int | float) and math.isfinite(q) and 0 < q <= QUALITY_MAX),
            f"quality must be in (0, {QUALITY_MAX:g}], got {q!r}",
        )
        check(self.min_spacing == 1 or self.mode != "matched", "matched mode takes quality, not min_spacing")
        check(
            self.reconstruct in RECONSTRUCTS,
            f"reconstruct must be one of {RECONSTRUCTS}, got {self.reconstruct!r}",
        )

    @property
    def sampled(self) -> bool:
        """Tiered lattices (classify, trace per block, reconstruct) rather than a ray per pixel."""
        return self.mode in SAMPLED_MODES or (self.mode == "full" and self.min_spacing > 1)
