"""DK2 optics in numpy: display pixel <-> tan-angle maps, FOV and render-target size (``Hmd``).

This is the reference implementation: the GLSL raycaster evaluates the same formulas from
``Hmd.gl_uniforms()`` and its tests compare against :meth:`Hmd.raydir`. The radial lens models are in
render/lens_models.py, the HMD description file's schema and reader in render/hmd_config.py.

Conventions (also in docs/render.md, "Optics"):

- Framebuffer pixels: landscape 1920 x 1080, left eye columns 0-959, row 0 at the top, pixel centres at
  ``+0.5``. All pixel coordinates are framebuffer coordinates (the right eye's x runs 960..1920).
- Centre-tan units: a display offset from the lens centre divided by ``px_per_tan`` (pixels per metre x
  MetersPerTanAngleAtCenter = 549.618 px). ``d = ((px - cx) / px_per_tan, (cy - py) / px_per_tan)``:
  **y is positive up** (the SDK's tan space is y-down; ours is not).
- Every lens model is radial: ``tan_c = unit(d) * T_c(|d|)`` with ``T_c(r) = T(r) * chroma_c(r^2)``;
  at ``d = 0`` the tan is exactly 0 (no atan2(0, 0), no pow(0, p)).
- Eye-frame ray (+X right, +Y up, -Z forward): ``dir = normalize(tan.x, tan.y, -1)``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import NamedTuple, TypedDict

import numpy as np
from numpy.typing import ArrayLike, NDArray
from riftd.render.hmd_config import (
    MODEL_IDS,
    SPLINE_VARIANTS,
    HmdConfig,
    HmdConfigError,
    default_config_path,
    load_hmd_config,
)
from riftd.render.lens_models import Chroma, LensModel, PanotoolsModel, PowerModel, SdkSpline, interpolate_ca

from riftd.core.tomlschema import KeyLocator

__all__ = [
    "CHANNELS",
    "EYES",
    "Hmd",
    "Inverse",
    "InverseNotConverged",
    "LensUniforms",
    "channel_index",
    "eye_index",
    "tan_to_dir",
]

F64 = NDArray[np.float64]
EYES = ("left", "right")
CHANNELS = ("r", "g", "b")
#: The hashable identity of an Hmd's optics (Hmd.cache_key).
HmdKey = tuple[str, str, str, float, float]


class InverseNotConverged(ArithmeticError):
    """The inverse map found no display point for some tan-angles (outside the model's range)."""


def eye_index(eye: int | str) -> int:
    if isinstance(eye, str):
        if eye not in EYES:
            raise ValueError(f"eye must be 'left' or 'right', got {eye!r}")
        return EYES.index(eye)
    if eye not in (0, 1):
        raise ValueError(f"eye must be 0 (left) or 1 (right), got {eye!r}")
    return int(eye)


def channel_index(channel: int | str) -> int:
    if isinstance(channel, str):
        if channel.lower() not in CHANNELS:
            raise ValueError(f"channel must be one of r, g, b, got {channel!r}")
        return CHANNELS.index(channel.lower())
    if channel not in (0, 1, 2):
        raise ValueError(f"channel must be 0, 1 or 2, got {channel!r}")
    return int(channel)


def tan_to_dir(tan: ArrayLike) -> F64:
    """Unit eye-frame directions [..., 3] (+X right, +Y up, -Z forward) for tan-angles [..., 2] (y up)."""
    t = np.asarray(tan, dtype=np.float64)
    v = np.concatenate([t, -np.ones((*t.shape[:-1], 1))], axis=-1)
    out: F64 = v / np.linalg.norm(v, axis=-1, keepdims=True)  # norm >= 1: never a division by 0
    return out


class LensUniforms(TypedDict):
    """Every number the GLSL lens model needs (:meth:`Hmd.gl_uniforms`). Formulas: docs/render.md."""

    u_model: int
    u_viewport_size: list[int]
    u_viewport_x0: list[int]
    u_px_per_tan: float
    u_lens_centre_px: list[list[float]]
    u_model_centre_px: list[list[float]]
    u_spline_k: list[float]
    u_spline_variant: int
    u_spline_max_r2: float
    u_spline_seg: list[list[float]]  # [11][p0, p1, m0, m1]
    u_chroma_mode: int
    u_ca: list[float]  # R0, R2, B0, B2 (mode 0)
    u_aberration: list[float]  # constant R, G, B scales (mode 1)
    u_power_p: float
    u_power_r_ref: float
    u_power_tan_ref: float
    u_pano_abcd: list[float]
    u_pano_m_per_unit: float
    u_pano_warp_scale_m: float
    u_pano_m_per_tan: float
    u_fov: list[list[float]]  # per eye [left, right, up, down]


class Inverse(NamedTuple):
    """Result of :meth:`Hmd.inverse`: framebuffer pixel coordinates [..., 2] (NaN where ``ok`` is False)."""

    px: F64
    ok: NDArray[np.bool_]
    iterations: int


@dataclass(frozen=True)
class Hmd:
    """A loaded, validated HMD description. Construct with :meth:`load`; vary with :meth:`replace`."""

    config: HmdConfig = field(repr=False)
    source: str = "<dict>"
    model: str = "sdk"
    spline: str = "0.4.4"
    eye_relief_m: float = 0.011
    power_p: float = 1.08

    # --- construction -------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path | None = None, **overrides: str | float) -> Hmd:
        """Read and validate a TOML HMD description (default: the bundled DK2). Overrides as in replace()."""
        path = Path(path) if path is not None else default_config_path()
        data = load_hmd_config(path)
        try:
            hmd = cls(
                config=data,
                source=str(path),
                model=data["lens"]["model"],
                spline=data["model"]["sdk"]["spline"],
                eye_relief_m=float(data["eye"]["relief_m"]),
                power_p=float(data["model"]["power"]["p"]),
            )
        except ValueError as exc:  # an extrapolated eye relief that breaks a channel (check_eye_relief)
            line = KeyLocator(Path(path).read_text()).line(("eye", "relief_m"))
            raise HmdConfigError(str(path), line, "eye.relief_m", str(exc)) from None
        return hmd.replace(**overrides) if overrides else hmd

    def __post_init__(self) -> None:
        self.check_eye_relief()

    def check_eye_relief(self) -> None:
        """Refuse an extrapolated eye relief whose chromatic scales break a channel's map over the panel.

        With ``out_of_range = "extrapolate"`` the CA line is unbounded: at 1 m the red factor
        1 + c0 + c2 r^2 turns negative beyond r^2 = 1.2 and red rays point backwards (a mirrored red
        image). Every channel must keep a positive factor and an increasing T_c(r) wherever green's T(r)
        increases, from the lens centre to the farthest panel corner. Clamped or in-range reliefs are
        convex mixes of the calibrated entries and need no check.
        """
        c = self.config.get("chroma") if isinstance(self.config, dict) else None
        if not c or c.get("out_of_range") != "extrapolate":
            return
        lo, hi = c["eye_relief_m"]
        if lo <= self.eye_relief_m <= hi or self.config["model"][self.model]["chroma"] != "relief":
            return
        r = np.linspace(0.0, self.panel_radius_max(), 4097)
        f, _ = self.chroma.factors(r * r)
        _, dtc = self.channel_radius(r)
        rising = dtc[:, 1] > 0
        for ch in (0, 2):
            bad = (f[:, ch] <= 0) | (rising & ~(dtc[:, ch] > 0))
            if bad.any():
                r0 = float(r[np.argmax(bad)])
                raise ValueError(
                    f"eye relief {self.eye_relief_m * 1e3:g} mm is outside the calibrated "
                    f"{lo * 1e3:g}-{hi * 1e3:g} mm and extrapolating chroma.ca there makes the "
                    f"{CHANNELS[ch].upper()} channel's map {'non-positive' if f[np.argmax(bad), ch] <= 0 else 'non-monotonic'}"
                    f' from r = {r0:.3f} (panel corner r = {r[-1]:.3f}); use out_of_range = "clamp" or a relief '
                    "closer to the calibration"
                )

    def panel_radius_max(self) -> float:
        """The largest display radius (centre-tan units) of any viewport corner, either eye."""
        vw, vh = self.viewport_size
        radii: list[float] = []
        for e in (0, 1):
            x0 = self.viewport_x0(e)
            d = self.display_offset(np.array([x0, x0 + vw, x0, x0 + vw]), np.array([0, 0, vh, vh]), e)
            radii.append(float(np.hypot(d[:, 0], d[:, 1]).max()))
        return max(radii)

    def replace(self, **changes: str | float) -> Hmd:
        """A copy with other settings: model, spline ("0.4.4"|"0.5"), eye_relief_m, power_p."""
        unknown = set(changes) - {"model", "spline", "eye_relief_m", "power_p"}
        if unknown:
            raise TypeError(f"Hmd.replace: unknown settings {sorted(unknown)}")
        if "model" in changes and changes["model"] not in MODEL_IDS:
            raise ValueError(f"lens model must be one of {sorted(MODEL_IDS)}, got {changes['model']!r}")
        if "spline" in changes and changes["spline"] not in SPLINE_VARIANTS:
            raise ValueError(f"spline must be one of {sorted(SPLINE_VARIANTS)}, got {changes['spline']!r}")
        for key in ("eye_relief_m", "power_p"):
            v = changes.get(key)
            if key in changes and not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{key} must be a positive finite number, got {v!r}")
        return replace(
            self,
            model=str(changes.get("model", self.model)),
            spline=str(changes.get("spline", self.spline)),
            eye_relief_m=float(changes.get("eye_relief_m", self.eye_relief_m)),
            power_p=float(changes.get("power_p", self.power_p)),
        )

    def at_scale(self, scale: int) -> Hmd:
        """The same optics on a panel with ``scale`` x fewer pixels per axis (the render-scale grid).

        Every pixel-based figure (viewport, pixels per tan, lens centre) derives from
        ``panel.resolution_px`` over the unchanged ``panel.size_m``, so grid pixel (i, j) sees exactly the
        rays of display point ((i + 0.5) s, (j + 0.5) s): tracing it is tracing the display at 1/s^2 of
        the pixels. The per-eye viewport must stay a whole number of 4x4 tier blocks."""
        if scale == 1:
            return self
        w, h = self.resolution
        if scale < 1 or w % (2 * 4 * scale) or h % (4 * scale):
            raise ValueError(
                f"render scale {scale!r} does not divide the {w}x{h} panel into whole 4x4 blocks per eye"
            )
        panel = {**self.config["panel"], "resolution_px": [w // scale, h // scale]}
        return replace(self, config={**self.config, "panel": panel})

    def __hash__(self) -> int:  # the config dict is not hashable; equal settings hash equal
        return hash(self.cache_key)

    @property
    def cache_key(self) -> HmdKey:
        """Hashable identity of everything the maps depend on (for caches of per-pixel arrays)."""
        return (
            json.dumps(self.config, sort_keys=True),
            self.model,
            self.spline,
            self.eye_relief_m,
            self.power_p,
        )

    # --- geometry -----------------------------------------------------------------------------------
    @property
    def resolution(self) -> tuple[int, int]:
        w, h = self.config["panel"]["resolution_px"]
        return int(w), int(h)

    @property
    def viewport_size(self) -> tuple[int, int]:
        """(width, height) of one eye's viewport: 960 x 1080."""
        w, h = self.resolution
        return w // 2, h

    def viewport_x0(self, eye: int | str) -> int:
        return eye_index(eye) * self.viewport_size[0]

    @property
    def pixels_per_metre(self) -> tuple[float, float]:
        (w, h), (wm, hm) = self.resolution, self.config["panel"]["size_m"]
        return w / float(wm), h / float(hm)

    @property
    def px_per_tan(self) -> float:
        """Display pixels per centre-tan unit (549.618 on the DK2): the density at the lens centre."""
        return self.pixels_per_metre[0] * float(self.config["lens"]["meters_per_tan_angle_at_centre"])

    @property
    def ppd_centre(self) -> float:
        """Display pixels per degree at the lens centre (9.59 on the DK2)."""
        return self.px_per_tan * math.pi / 180.0

    def lens_centre_px(self, eye: int | str) -> tuple[float, float]:
        """Framebuffer position of the lens axis: from panel width, lens separation and pixels per metre."""
        e = eye_index(eye)
        ppm_x, ppm_y = self.pixels_per_metre
        panel_w_m = float(self.config["panel"]["size_m"][0])
        sep = float(self.config["lens"]["separation_m"])
        x_m = panel_w_m / 2 - sep / 2 if e == 0 else panel_w_m / 2 + sep / 2
        return x_m * ppm_x, float(self.config["panel"]["lens_centre_from_top_m"]) * ppm_y

    def model_centre_px(self, eye: int | str) -> tuple[float, float]:
        """The centre the active model's radius is measured from (the lens, or the viewport for `power`)."""
        if self.model == "power" and self.config["model"]["power"]["centre"] == "viewport":
            vw, vh = self.viewport_size
            return self.viewport_x0(eye) + vw / 2, vh / 2
        return self.lens_centre_px(eye)

    # --- lens model ---------------------------------------------------------------------------------
    @property
    def lens(self) -> LensModel:
        """The active radial model (SdkSpline | PowerModel | PanotoolsModel): T(r), dT/dr."""
        m = self.config["model"]
        if self.model == "sdk":
            return SdkSpline(m["sdk"]["k"], m["sdk"]["max_r"], self.spline)
        if self.model == "power":
            pw = m["power"]
            return PowerModel(self.power_p, pw["r_ref"], pw["tan_ref"], pw["centre"])
        pt = m["panotools"]
        m_per_unit = float(self.config["lens"]["meters_per_tan_angle_at_centre"])
        return PanotoolsModel(pt["abcd"], pt["warp_scale_m"], pt["meters_per_tan_angle"], m_per_unit)

    @property
    def ca(self) -> tuple[float, float, float, float]:
        """[R0, R2, B0, B2] at this eye relief (11 mm: -0.01234, -0.0165, 0.02059, 0.0165)."""
        c = self.config["chroma"]
        r0, r2, b0, b2 = interpolate_ca(self.eye_relief_m, c["eye_relief_m"], c["ca"], c["out_of_range"])
        return r0, r2, b0, b2

    @property
    def chroma(self) -> Chroma:
        spec = self.config["model"][self.model]["chroma"]
        if spec == "relief":
            return Chroma(self.ca, None)
        return Chroma(None, (float(spec[0]), float(spec[1]), float(spec[2])))

    def channel_radius(self, r: ArrayLike, channel: int | str | None = None) -> tuple[F64, F64]:
        """Tan radius per channel T_c(r) [..., 3] (or one channel: [...]) and dT_c/dr, r in centre-tan units."""
        r = np.asarray(r, dtype=np.float64)
        t, dt = self.lens.radius(r)
        f, df = self.chroma.factors(r * r)
        tc = t[..., None] * f
        dtc = dt[..., None] * f + t[..., None] * df * 2.0 * r[..., None]
        if channel is None:
            return tc, dtc
        c = channel_index(channel)
        return tc[..., c], dtc[..., c]

    def ca_shift_px(self, r: ArrayLike) -> F64:
        """Chromatic shift [..., 3] (R, G, B) in display pixels at display radius r (centre-tan units).

        First order: how far a channel's image of a point sits from green's, along the radius,
        ``(T_c(r) - T_g(r)) / T_g'(r) * px_per_tan`` (at 11 mm: about -0.7 / +1.1 px at r = 0.1).
        """
        tc, dtc = self.channel_radius(r)
        g, dg = tc[..., 1:2], dtc[..., 1:2]
        out: F64 = (tc - g) / np.where(dg > 0, dg, np.inf) * self.px_per_tan
        return out

    def local_density(self, r: ArrayLike, density: float = 1.0) -> dict[str, F64]:
        """Sampling density at display radius r (centre-tan units, green, r > 0), in pixels per degree.

        Display: radial ``px_per_tan (1 + T^2) / T'(r)``, tangential ``px_per_tan r / sin(theta)``; a rectilinear
        eye buffer of ``density``: radial ``px_per_tan density sec^2(theta)``, tangential ``... sec(theta)``;
        ``rt_per_display`` is the area ratio (1.00 at the centre, 3.84 at 54 deg on the DK2).
        """
        r = np.maximum(np.asarray(r, dtype=np.float64), 1e-12)  # the limit r -> 0 is finite; 0/0 is not
        t, dt = self.channel_radius(r, "g")
        theta = np.arctan(t)
        k = self.px_per_tan * math.pi / 180.0
        out: dict[str, F64] = {
            "eccentricity_deg": np.degrees(theta),
            "display_radial": k * (1 + t * t) / np.where(dt > 0, dt, np.inf),
            "display_tangential": k * r / np.sin(theta),
            "rt_radial": k * density / np.cos(theta) ** 2,
            "rt_tangential": k * density / np.cos(theta),
        }
        out["rt_per_display"] = (out["rt_radial"] * out["rt_tangential"]) / (
            out["display_radial"] * out["display_tangential"]
        )
        return out

    # --- forward map --------------------------------------------------------------------------------
    def display_offset(self, px: ArrayLike, py: ArrayLike, eye: int | str) -> F64:
        """Centre-tan offsets d [..., 2] (y up) of framebuffer points from the model centre."""
        cx, cy = self.model_centre_px(eye)
        x, y = np.broadcast_arrays(np.asarray(px, dtype=np.float64), np.asarray(py, dtype=np.float64))
        return np.stack([(x - cx) / self.px_per_tan, (cy - y) / self.px_per_tan], axis=-1)

    def forward(self, px: ArrayLike, py: ArrayLike, eye: int | str) -> F64:
        """Tan-angles [..., 3 (R, G, B), 2 (x, y up)] for framebuffer points (pixel centres at +0.5)."""
        d = self.display_offset(px, py, eye)
        r = np.hypot(d[..., 0], d[..., 1])
        safe = np.where(r > 0, r, 1.0)
        unit = np.where((r > 0)[..., None], d / safe[..., None], 0.0)  # unit(0) = 0: tan 0 on the axis
        tc, _ = self.channel_radius(r)
        out: F64 = unit[..., None, :] * tc[..., :, None]
        return out

    def pixel_centres(self, eye: int | str) -> tuple[F64, F64]:
        """Framebuffer pixel-centre coordinates (px, py), each [1080, 960], for one eye's viewport."""
        vw, vh = self.viewport_size
        x0 = self.viewport_x0(eye)
        px, py = np.meshgrid(x0 + np.arange(vw) + 0.5, np.arange(vh) + 0.5)
        return px, py

    def forward_eye(self, eye: int | str) -> F64:
        """Tan-angles for every pixel centre of one eye: [1080, 960, 3, 2]."""
        return self.forward(*self.pixel_centres(eye), eye)

    def raydir(self, eye: int | str | None = None) -> F64:
        """Unit eye-frame ray directions [1080, 960, 3, 3] for one eye, or [1080, 1920, 3, 3] for both."""
        if eye is None:
            return np.concatenate([self.raydir(0), self.raydir(1)], axis=1)
        return tan_to_dir(self.forward_eye(eye))

    # --- inverse map --------------------------------------------------------------------------------
    def inverse_radius(
        self,
        t: ArrayLike,
        channel: int | str = "g",
        r_max: float = 4.0,
        tol: float = 1e-12,
        max_iter: int = 100,
    ) -> tuple[F64, NDArray[np.bool_], int]:
        """Solve T_c(r) = t for r in [0, r_max]: Newton inside a shrinking bracket, bisection fallback.

        Returns (r, ok, iterations); ok is False where t is negative/non-finite, beyond T_c(r_max), or the
        solve did not reach ``tol`` (then r is NaN).
        """
        ta = np.asarray(t, dtype=np.float64)
        valid = np.isfinite(ta) & (ta >= 0)
        tt = np.where(valid, ta, 0.0)
        t_hi, _ = self.channel_radius(np.full(ta.shape, r_max), channel)
        valid &= tt <= t_hi
        lo, hi = np.zeros_like(tt), np.full_like(tt, r_max)
        _, slope0 = self.channel_radius(np.zeros_like(tt), channel)
        r = np.clip(np.where(slope0 > 0, tt / np.where(slope0 > 0, slope0, 1.0), 0.5 * r_max), 0.0, r_max)
        done = ~valid | (tt == 0)
        r = np.where(tt == 0, 0.0, r)
        it = 0
        for it in range(1, max_iter + 1):  # noqa: B007 - the count is reported
            f, df = self.channel_radius(r, channel)
            err = f - tt
            done |= np.abs(err) <= tol * (1.0 + tt)
            if done.all():
                break
            lo = np.where(err < 0, r, lo)
            hi = np.where(err > 0, r, hi)
            with np.errstate(divide="ignore", invalid="ignore"):
                newton = r - err / df
            inside = np.isfinite(newton) & (newton > lo) & (newton < hi) & (df > 0)
            r = np.where(done, r, np.where(inside, newton, 0.5 * (lo + hi)))
        f, _ = self.channel_radius(r, channel)
        ok = valid & (np.abs(f - tt) <= tol * (1.0 + tt) * 10)
        return np.where(ok, r, np.nan), ok, it

    def inverse(
        self,
        tan: ArrayLike,
        eye: int | str,
        channel: int | str = "g",
        strict: bool = False,
        r_max: float = 4.0,
        tol: float = 1e-12,
        max_iter: int = 100,
    ) -> Inverse:
        """Framebuffer points [..., 2] whose channel ray has the tan-angle ``tan`` [..., 2] (y up).

        Non-convergence is reported, never papered over: ``ok`` is False there and ``px`` NaN; with
        ``strict=True`` it raises InverseNotConverged instead.
        """
        tan = np.asarray(tan, dtype=np.float64)
        t = np.hypot(tan[..., 0], tan[..., 1])
        r, ok, it = self.inverse_radius(t, channel, r_max, tol, max_iter)
        tan = np.where(ok[..., None], tan, 0.0)  # NaN/inf inputs are reported via ok, not propagated
        t = np.where(ok, t, 0.0)
        safe = np.where(t > 0, t, 1.0)
        unit = np.where((t > 0)[..., None], tan / safe[..., None], 0.0)
        cx, cy = self.model_centre_px(eye)
        rr = np.where(ok, r, 0.0)[..., None] * self.px_per_tan
        px = np.stack([cx + unit[..., 0] * rr[..., 0], cy - unit[..., 1] * rr[..., 0]], axis=-1)
        px = np.where(ok[..., None], px, np.nan)
        if strict and not ok.all():
            raise InverseNotConverged(
                f"inverse map: {int((~ok).sum())} of {ok.size} tan-angles have no display point"
            )
        return Inverse(px, ok, it)

    # --- FOV and render target ----------------------------------------------------------------------
    def eye_fov(self, eye: int | str = "left", samples: int = 10) -> dict[str, float]:
        """Tan half-angles {up, down, left, right} (eye frame; left = toward -X) of the SDK's DefaultEyeFov.

        On the DK2 the physical-screen clamp always wins over the lens-aperture FOV, so this is the SDK's
        GetPhysicalScreenFov: walk from the lens centre to each screen-edge midpoint of the eye viewport and
        keep the largest green tan component (left eye: 1.0586574 / 1.0923680 / 1.3292863 x 2).
        """
        e = eye_index(eye)
        cx, cy = self.model_centre_px(e)  # the lens centre, except for `power` about the viewport centre
        x0 = self.viewport_x0(e)
        vw, vh = self.viewport_size
        s = np.linspace(0.0, 1.0, samples + 1)[1:]
        ends = {"left": (x0, cy), "right": (x0 + vw, cy), "up": (cx, 0.0), "down": (cx, vh)}
        fov: dict[str, float] = {}
        for side, (ex, ey) in ends.items():
            tan = self.forward(cx + s * (ex - cx), cy + s * (ey - cy), e)[:, 1]  # green
            comp = {"left": -tan[:, 0], "right": tan[:, 0], "up": tan[:, 1], "down": -tan[:, 1]}[side]
            fov[side] = float(comp.max())
        return fov

    def render_target_size(self, density: float = 1.0, eye: int | str = "left") -> tuple[int, int]:
        """The SDK's ideal eye-buffer size (CalculateIdealPixelSize): 1182 x 1461 at density 1.0 (0.4.4)."""
        if not (math.isfinite(density) and density > 0):
            raise ValueError(f"pixel density must be a positive finite number, got {density!r}")
        f = self.eye_fov(eye)
        w = math.floor(density * self.px_per_tan * (f["left"] + f["right"]) + 0.5)
        h = math.floor(density * self.px_per_tan * (f["up"] + f["down"]) + 0.5)
        return max(w, 1), max(h, 1)

    def inside_fov(self, tan: F64, eye: int | str) -> NDArray[np.bool_]:
        """True where tan-angles [..., 2] lie inside the DefaultEyeFov rectangle (closed)."""
        f = self.eye_fov(eye)
        tx, ty = tan[..., 0], tan[..., 1]
        inside: NDArray[np.bool_] = (
            (tx >= -f["left"]) & (tx <= f["right"]) & (ty >= -f["down"]) & (ty <= f["up"])
        )
        return inside

    def tan_to_rt_uv(self, tan: F64, eye: int | str) -> F64:
        """Eye-buffer UVs [..., 2] for tan-angles [..., 2]: u right, **v down** (texel row 0 = top = +up)."""
        f = self.eye_fov(eye)
        u = (tan[..., 0] + f["left"]) / (f["left"] + f["right"])
        v = (f["up"] - tan[..., 1]) / (f["up"] + f["down"])
        return np.stack([u, v], axis=-1)

    # --- export for GLSL ----------------------------------------------------------------------------
    def gl_uniforms(self) -> LensUniforms:
        """Every number the GLSL lens model needs (plain floats/ints/lists). Formulas: docs/render.md."""
        m = self.config["model"]
        spec = m[self.model]["chroma"]
        pt = m["panotools"]
        fovs = [self.eye_fov(e) for e in (0, 1)]
        sdk = SdkSpline(m["sdk"]["k"], m["sdk"]["max_r"], self.spline)
        return {
            "u_model": MODEL_IDS[self.model],
            "u_viewport_size": list(self.viewport_size),
            "u_viewport_x0": [self.viewport_x0(0), self.viewport_x0(1)],
            "u_px_per_tan": self.px_per_tan,
            "u_lens_centre_px": [list(self.lens_centre_px(e)) for e in (0, 1)],
            "u_model_centre_px": [list(self.model_centre_px(e)) for e in (0, 1)],
            "u_spline_k": [float(k) for k in m["sdk"]["k"]],
            "u_spline_variant": SPLINE_VARIANTS[self.spline],
            "u_spline_max_r2": float(m["sdk"]["max_r"]) ** 2,
            "u_spline_seg": sdk.segments.tolist(),  # [11][p0, p1, m0, m1]
            "u_chroma_mode": 0 if spec == "relief" else 1,
            "u_ca": list(self.ca),  # R0, R2, B0, B2 (mode 0)
            "u_aberration": [1.0, 1.0, 1.0] if spec == "relief" else [float(v) for v in spec],  # mode 1
            "u_power_p": self.power_p,
            "u_power_r_ref": float(m["power"]["r_ref"]),
            "u_power_tan_ref": float(m["power"]["tan_ref"]),
            "u_pano_abcd": [float(v) for v in pt["abcd"]],
            "u_pano_m_per_unit": float(self.config["lens"]["meters_per_tan_angle_at_centre"]),
            "u_pano_warp_scale_m": float(pt["warp_scale_m"]),
            "u_pano_m_per_tan": float(pt["meters_per_tan_angle"]),
            "u_fov": [[f["left"], f["right"], f["up"], f["down"]] for f in fovs],
        }
