"""DK2 optics in numpy: lens models, display pixel <-> tan-angle maps, FOV and render-target size.

This is the reference implementation: the GLSL raycaster evaluates the same formulas from
``Hmd.gl_uniforms()`` and its tests compare against :meth:`Hmd.raydir`.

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
from typing import Any, NamedTuple

import numpy as np

from riftd.core.tomlschema import TomlError, check_tables, read_toml, satisfies

EYES = ("left", "right")
CHANNELS = ("r", "g", "b")
MODEL_IDS = {"sdk": 0, "power": 1, "panotools": 2}
SPLINE_VARIANTS = {"0.4.4": 0, "0.5": 1}


class HmdConfigError(TomlError):
    """A broken HMD config: ``file:line: key: reason`` (:class:`riftd.core.tomlschema.TomlError`)."""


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


def tan_to_dir(tan: np.ndarray) -> np.ndarray:
    """Unit eye-frame directions (+X right, +Y up, -Z forward) for tan-angles [..., 2] (y up)."""
    tan = np.asarray(tan, dtype=np.float64)
    v = np.concatenate([tan, -np.ones((*tan.shape[:-1], 1))], axis=-1)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)  # norm >= 1: never a division by 0


# ----------------------------------------------------------------------------------------------------
# Radial lens models. Each maps the display radius r (centre-tan units) to the green tan radius T(r)
# and gives dT/dr for the Newton inverse. Vectorised, float64, finite for every r >= 0.


class SdkSpline:
    """LibOVR's Catmull-Rom scale s(r^2) over 11 knots; T(r) = r s(r^2). Linear beyond the last knot."""

    name = "sdk"

    def __init__(self, k: list[float], max_r: float, variant: str):
        self.k = np.asarray(k, dtype=np.float64)
        self.max_r = float(max_r)
        self.variant = variant
        self.segments = self._segments()

    def _segments(self) -> np.ndarray:
        """Hermite (p0, p1, m0, m1) per segment k = 0..10 (the SDK's table, k = 10 is the straight line)."""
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

    def scale(self, r2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """s(r^2) and ds/d(r^2)."""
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
        s = np.where(last, self.k[10] + slope * t, s)
        ds_dt = np.where(last, slope, ds_dt)
        return s, ds_dt * 10.0 / (self.max_r * self.max_r)

    def radius(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = np.asarray(r, dtype=np.float64)
        s, ds = self.scale(r * r)
        return r * s, s + 2.0 * r * r * ds


class PowerModel:
    """The seed's barrel power: T(r) = tan_ref (r / r_ref)^p (about the viewport or the lens centre)."""

    name = "power"

    def __init__(self, p: float, r_ref: float, tan_ref: float, centre: str):
        self.p, self.r_ref, self.tan_ref, self.centre = float(p), float(r_ref), float(tan_ref), centre

    def radius(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = np.maximum(np.asarray(r, dtype=np.float64), 0.0) / self.r_ref
        pos = x > 0
        xs = np.where(pos, x, 1.0)  # keep pow() away from 0 (p < 1 would give inf slopes there)
        t = np.where(pos, self.tan_ref * xs**self.p, 0.0)
        # dT/dr at r = 0 is 0 (p > 1), tan_ref/r_ref (p = 1) or unbounded (p < 1): report a large finite slope.
        slope0 = 0.0 if self.p > 1 else (self.tan_ref / self.r_ref if self.p == 1 else 1e12)
        dt = np.where(pos, self.tan_ref * self.p * xs ** (self.p - 1) / self.r_ref, slope0)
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

    def radius(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
        self.ca = None if ca is None else tuple(float(v) for v in ca)
        self.constant = None if constant is None else tuple(float(v) for v in constant)

    def factors(self, r2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[..., 3] factors and their derivatives d/d(r^2)."""
        r2 = np.asarray(r2, dtype=np.float64)
        one = np.ones_like(r2)
        if self.constant is not None:
            f = np.stack([one * c for c in self.constant], axis=-1)
            return f, np.zeros_like(f)
        if self.ca is None:
            raise ValueError("Chroma needs either CA coefficients or constant scales")
        r0, r2c, b0, b2c = self.ca
        f = np.stack([1 + r0 + r2c * r2, one, 1 + b0 + b2c * r2], axis=-1)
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


# ----------------------------------------------------------------------------------------------------
# Config loading with validation.

_NUM = (int, float)


def _num_list(n: int):
    def check(v):
        return (
            isinstance(v, list)
            and len(v) == n
            and all(isinstance(x, _NUM) and not isinstance(x, bool) for x in v)
        )

    check.__doc__ = f"a list of {n} numbers"
    return check


def _is(kind, what):
    def check(v):
        return isinstance(v, kind) and not isinstance(v, bool)

    check.__doc__ = what
    return check


def _one_of(*names):
    def check(v):
        return v in names

    check.__doc__ = "one of " + ", ".join(repr(n) for n in names)
    return check


def _spec(doc: str, fn):
    """Attach the human-readable expectation used in error messages."""
    fn.__doc__ = doc
    return fn


def _positive(v):
    """a positive number"""
    return isinstance(v, _NUM) and not isinstance(v, bool) and v > 0


def _chroma_spec(v):
    """ "relief" or a list of 3 positive numbers (constant R, G, B scales)"""
    return v == "relief" or (_num_list(3)(v) and all(x > 0 for x in v))


def _ca_table(v):
    """a list of 2 lists of 4 numbers"""
    return isinstance(v, list) and len(v) == 2 and all(_num_list(4)(row) for row in v)


_NUMBER = _is(_NUM, "a number")
_STRING = _is(str, "a string")

SCHEMA: dict[str, Any] = {
    "name": _STRING,
    "panel": {
        "resolution_px": _spec(
            "a list of 2 positive integers",
            lambda v: _num_list(2)(v) and all(isinstance(x, int) and x > 0 for x in v),
        ),
        "size_m": _spec("a list of 2 positive numbers", lambda v: _num_list(2)(v) and all(x > 0 for x in v)),
        "lens_centre_from_top_m": _positive,
        "refresh_hz": _spec("a finite number > 0", lambda v: _NUMBER(v) and 0 < v < math.inf),
        "persistence": _spec("a number in (0, 1]", lambda v: _NUMBER(v) and 0 < v <= 1),
        "vsync_to_first_scanline_s": _spec(
            "a finite number >= 0", lambda v: _NUMBER(v) and 0 <= v < math.inf
        ),
        "first_to_last_scanline_s": _spec("a finite number >= 0", lambda v: _NUMBER(v) and 0 <= v < math.inf),
        "scan_direction": _one_of("right_to_left", "left_to_right"),
        "pentile_offset_px": _num_list(2),
    },
    "presentation": {
        "native_resolution_px": _num_list(2),
        "orientation": _one_of("landscape", "portrait"),
        "orientations": _spec(
            "a list of 'landscape'/'portrait'",
            lambda v: isinstance(v, list) and all(x in ("landscape", "portrait") for x in v),
        ),
        "portrait_rotation_deg": _one_of(90, -90, 270),
    },
    "lens": {
        "separation_m": _positive,
        "diameter_m": _positive,
        "surface_to_midplate_m": _positive,
        "meters_per_tan_angle_at_centre": _positive,
        "model": _one_of(*MODEL_IDS),
    },
    "eye": {"relief_m": _positive, "ipd_m": _positive},
    "chroma": {
        "eye_relief_m": _spec("a list of 2 increasing numbers", lambda v: _num_list(2)(v) and v[1] > v[0]),
        "ca": _ca_table,
        "out_of_range": _one_of("clamp", "extrapolate"),
    },
    "model": {
        "sdk": {
            "spline": _one_of(*SPLINE_VARIANTS),
            "k": _spec("a list of 11 positive numbers", lambda v: _num_list(11)(v) and all(x > 0 for x in v)),
            "max_r": _positive,
            "chroma": _chroma_spec,
        },
        "power": {
            "p": _positive,
            "centre": _one_of("viewport", "lens"),
            "r_ref": _positive,
            "tan_ref": _positive,
            "chroma": _chroma_spec,
        },
        "panotools": {
            "abcd": _num_list(4),
            "warp_scale_m": _positive,
            "meters_per_tan_angle": _positive,
            "chroma": _chroma_spec,
        },
    },
    "sampling": {
        "adaptive_radii_deg": _spec(
            "a list of 2 ascending angles >= 0", lambda v: _num_list(2)(v) and 0 <= v[0] <= v[1]
        ),
        "fovea_deg": _spec("a number >= 0", lambda v: _NUMBER(v) and v >= 0),
        "falloff_deg": _positive,
    },
}


def load_hmd_config(path: str | Path | None = None, *, partial: bool = False) -> dict[str, Any]:
    """The one reader of the HMD description (default: the bundled configs/hmd/dk2.toml), validated
    against ``SCHEMA``. ``partial``: keys may be missing (a file holding only the sections a caller
    reads, e.g. ``[panel]`` for the scan timing); what is there is still checked."""
    path = Path(path) if path is not None else default_config_path()
    data, text = read_toml(path, HmdConfigError)
    check_tables(
        data,
        SCHEMA,
        source=str(path),
        text=text,
        error=HmdConfigError,
        leaf=lambda fn: satisfies(fn, fn.__doc__ or "a valid value"),
        required=not partial,
    )
    return data


def default_config_path() -> Path:
    """The bundled configs/hmd/dk2.toml.

    configs/ sits next to render/ both in the source tree and installed (riftd/configs beside riftd/render),
    so a path relative to this file works in both; importlib.resources cannot resolve the data-only
    riftd.configs namespace under an editable install.
    """
    return Path(__file__).resolve().parents[1] / "configs" / "hmd" / "dk2.toml"


# ----------------------------------------------------------------------------------------------------


class Inverse(NamedTuple):
    """Result of :meth:`Hmd.inverse`: framebuffer pixel coordinates [..., 2] (NaN where ``ok`` is False)."""

    px: np.ndarray
    ok: np.ndarray
    iterations: int


@dataclass(frozen=True)
class Hmd:
    """A loaded, validated HMD description. Construct with :meth:`load`; vary with :meth:`replace`."""

    config: dict = field(repr=False)
    source: str = "<dict>"
    model: str = "sdk"
    spline: str = "0.4.4"
    eye_relief_m: float = 0.011
    power_p: float = 1.08

    # --- construction -------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path | None = None, **overrides) -> Hmd:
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
            from riftd.core.tomlschema import KeyLocator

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
        radii = []
        for e in (0, 1):
            x0 = self.viewport_x0(e)
            d = self.display_offset(np.array([x0, x0 + vw, x0, x0 + vw]), np.array([0, 0, vh, vh]), e)
            radii.append(float(np.hypot(d[:, 0], d[:, 1]).max()))
        return max(radii)

    def replace(self, **changes) -> Hmd:
        """A copy with other settings: model, spline ("0.4.4"|"0.5"), eye_relief_m, power_p."""
        unknown = set(changes) - {"model", "spline", "eye_relief_m", "power_p"}
        if unknown:
            raise TypeError(f"Hmd.replace: unknown settings {sorted(unknown)}")
        if "model" in changes and changes["model"] not in MODEL_IDS:
            raise ValueError(f"lens model must be one of {sorted(MODEL_IDS)}, got {changes['model']!r}")
        if "spline" in changes and changes["spline"] not in SPLINE_VARIANTS:
            raise ValueError(f"spline must be one of {sorted(SPLINE_VARIANTS)}, got {changes['spline']!r}")
        for key in ("eye_relief_m", "power_p"):
            if key in changes and not (math.isfinite(changes[key]) and changes[key] > 0):
                raise ValueError(f"{key} must be a positive finite number, got {changes[key]!r}")
        return replace(self, **changes)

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
    def cache_key(self) -> tuple:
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
        return w / wm, h / hm

    @property
    def px_per_tan(self) -> float:
        """Display pixels per centre-tan unit (549.618 on the DK2): the density at the lens centre."""
        return self.pixels_per_metre[0] * self.config["lens"]["meters_per_tan_angle_at_centre"]

    @property
    def ppd_centre(self) -> float:
        """Display pixels per degree at the lens centre (9.59 on the DK2)."""
        return self.px_per_tan * math.pi / 180.0

    def lens_centre_px(self, eye: int | str) -> tuple[float, float]:
        """Framebuffer position of the lens axis: from panel width, lens separation and pixels per metre."""
        e = eye_index(eye)
        ppm_x, ppm_y = self.pixels_per_metre
        panel_w_m = self.config["panel"]["size_m"][0]
        sep = self.config["lens"]["separation_m"]
        x_m = panel_w_m / 2 - sep / 2 if e == 0 else panel_w_m / 2 + sep / 2
        return x_m * ppm_x, self.config["panel"]["lens_centre_from_top_m"] * ppm_y

    def model_centre_px(self, eye: int | str) -> tuple[float, float]:
        """The centre the active model's radius is measured from (the lens, or the viewport for `power`)."""
        if self.model == "power" and self.config["model"]["power"]["centre"] == "viewport":
            vw, vh = self.viewport_size
            return self.viewport_x0(eye) + vw / 2, vh / 2
        return self.lens_centre_px(eye)

    # --- lens model ---------------------------------------------------------------------------------
    @property
    def lens(self):
        """The active radial model (SdkSpline | PowerModel | PanotoolsModel): T(r), dT/dr."""
        m = self.config["model"]
        if self.model == "sdk":
            return SdkSpline(m["sdk"]["k"], m["sdk"]["max_r"], self.spline)
        if self.model == "power":
            pw = m["power"]
            return PowerModel(self.power_p, pw["r_ref"], pw["tan_ref"], pw["centre"])
        pt = m["panotools"]
        m_per_unit = self.config["lens"]["meters_per_tan_angle_at_centre"]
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
        return Chroma(self.ca, None) if spec == "relief" else Chroma(None, tuple(spec))

    def channel_radius(
        self, r: np.ndarray, channel: int | str | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Tan radius per channel T_c(r) [..., 3] (or one channel) and dT_c/dr, r in centre-tan units."""
        r = np.asarray(r, dtype=np.float64)
        t, dt = self.lens.radius(r)
        f, df = self.chroma.factors(r * r)
        tc = t[..., None] * f
        dtc = dt[..., None] * f + t[..., None] * df * 2.0 * r[..., None]
        if channel is None:
            return tc, dtc
        c = channel_index(channel)
        return tc[..., c], dtc[..., c]

    def ca_shift_px(self, r) -> np.ndarray:
        """Chromatic shift [..., 3] (R, G, B) in display pixels at display radius r (centre-tan units).

        First order: how far a channel's image of a point sits from green's, along the radius,
        ``(T_c(r) - T_g(r)) / T_g'(r) * px_per_tan`` (at 11 mm: about -0.7 / +1.1 px at r = 0.1).
        """
        tc, dtc = self.channel_radius(r)
        g, dg = tc[..., 1:2], dtc[..., 1:2]
        return (tc - g) / np.where(dg > 0, dg, np.inf) * self.px_per_tan

    def local_density(self, r, density: float = 1.0) -> dict[str, np.ndarray]:
        """Sampling density at display radius r (centre-tan units, green, r > 0), in pixels per degree.

        Display: radial ``px_per_tan (1 + T^2) / T'(r)``, tangential ``px_per_tan r / sin(theta)``; a rectilinear
        eye buffer of ``density``: radial ``px_per_tan density sec^2(theta)``, tangential ``... sec(theta)``;
        ``rt_per_display`` is the area ratio (1.00 at the centre, 3.84 at 54 deg on the DK2).
        """
        r = np.maximum(np.asarray(r, dtype=np.float64), 1e-12)  # the limit r -> 0 is finite; 0/0 is not
        t, dt = self.channel_radius(r, "g")
        theta = np.arctan(t)
        k = self.px_per_tan * math.pi / 180.0
        out = {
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
    def display_offset(self, px, py, eye: int | str) -> np.ndarray:
        """Centre-tan offsets d [..., 2] (y up) of framebuffer points from the model centre."""
        cx, cy = self.model_centre_px(eye)
        px, py = np.broadcast_arrays(np.asarray(px, dtype=np.float64), np.asarray(py, dtype=np.float64))
        return np.stack([(px - cx) / self.px_per_tan, (cy - py) / self.px_per_tan], axis=-1)

    def forward(self, px, py, eye: int | str) -> np.ndarray:
        """Tan-angles [..., 3 (R, G, B), 2 (x, y up)] for framebuffer points (pixel centres at +0.5)."""
        d = self.display_offset(px, py, eye)
        r = np.hypot(d[..., 0], d[..., 1])
        safe = np.where(r > 0, r, 1.0)
        unit = np.where((r > 0)[..., None], d / safe[..., None], 0.0)  # unit(0) = 0: tan 0 on the axis
        tc, _ = self.channel_radius(r)
        return unit[..., None, :] * tc[..., :, None]

    def pixel_centres(self, eye: int | str) -> tuple[np.ndarray, np.ndarray]:
        """Framebuffer pixel-centre coordinates (px, py), each [1080, 960], for one eye's viewport."""
        vw, vh = self.viewport_size
        x0 = self.viewport_x0(eye)
        return np.meshgrid(x0 + np.arange(vw) + 0.5, np.arange(vh) + 0.5)

    def forward_eye(self, eye: int | str) -> np.ndarray:
        """Tan-angles for every pixel centre of one eye: [1080, 960, 3, 2]."""
        return self.forward(*self.pixel_centres(eye), eye)

    def raydir(self, eye: int | str | None = None) -> np.ndarray:
        """Unit eye-frame ray directions [1080, 960, 3, 3] for one eye, or [1080, 1920, 3, 3] for both."""
        if eye is None:
            return np.concatenate([self.raydir(0), self.raydir(1)], axis=1)
        return tan_to_dir(self.forward_eye(eye))

    # --- inverse map --------------------------------------------------------------------------------
    def inverse_radius(
        self, t, channel: int | str = "g", r_max: float = 4.0, tol: float = 1e-12, max_iter: int = 100
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """Solve T_c(r) = t for r in [0, r_max]: Newton inside a shrinking bracket, bisection fallback.

        Returns (r, ok, iterations); ok is False where t is negative/non-finite, beyond T_c(r_max), or the
        solve did not reach ``tol`` (then r is NaN).
        """
        t = np.asarray(t, dtype=np.float64)
        valid = np.isfinite(t) & (t >= 0)
        tt = np.where(valid, t, 0.0)
        t_hi, _ = self.channel_radius(np.full(t.shape, r_max), channel)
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
        self, tan, eye: int | str, channel: int | str = "g", strict: bool = False, **solve
    ) -> Inverse:
        """Framebuffer points [..., 2] whose channel ray has the tan-angle ``tan`` [..., 2] (y up).

        Non-convergence is reported, never papered over: ``ok`` is False there and ``px`` NaN; with
        ``strict=True`` it raises InverseNotConverged instead.
        """
        tan = np.asarray(tan, dtype=np.float64)
        t = np.hypot(tan[..., 0], tan[..., 1])
        r, ok, it = self.inverse_radius(t, channel, **solve)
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
        fov = {}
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

    def inside_fov(self, tan: np.ndarray, eye: int | str) -> np.ndarray:
        """True where tan-angles [..., 2] lie inside the DefaultEyeFov rectangle (closed)."""
        f = self.eye_fov(eye)
        tx, ty = tan[..., 0], tan[..., 1]
        return (tx >= -f["left"]) & (tx <= f["right"]) & (ty >= -f["down"]) & (ty <= f["up"])

    def tan_to_rt_uv(self, tan: np.ndarray, eye: int | str) -> np.ndarray:
        """Eye-buffer UVs [..., 2] for tan-angles [..., 2]: u right, **v down** (texel row 0 = top = +up)."""
        f = self.eye_fov(eye)
        u = (tan[..., 0] + f["left"]) / (f["left"] + f["right"])
        v = (f["up"] - tan[..., 1]) / (f["up"] + f["down"])
        return np.stack([u, v], axis=-1)

    # --- export for GLSL ----------------------------------------------------------------------------
    def gl_uniforms(self) -> dict[str, Any]:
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
