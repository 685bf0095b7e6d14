"""DK2 optics: published SDK figures, map round trips, config validation, and extreme settings."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from riftd.render.hmd_config import HmdConfigError, default_config_path
from riftd.render.lens_models import SdkSpline
from riftd.render.optics import Hmd, InverseNotConverged, tan_to_dir

#: A float64 or float32 array (the independent model runs in either).
FArray = NDArray[np.floating[Any]]


def test_default_eye_fov_matches_the_runtime(hmd: Hmd) -> None:
    left = hmd.eye_fov("left")
    assert left["up"] == pytest.approx(1.3292863, abs=5e-8)
    assert left["down"] == pytest.approx(1.3292863, abs=5e-8)
    assert left["left"] == pytest.approx(1.0586574, abs=5e-8)  # outer
    assert left["right"] == pytest.approx(1.0923680, abs=5e-8)  # inner
    right = hmd.eye_fov("right")
    assert right["left"] == pytest.approx(left["right"], abs=1e-12)
    assert right["right"] == pytest.approx(left["left"], abs=1e-12)


def test_spline_05_variant_only_changes_top_and_bottom(hmd: Hmd) -> None:
    f = hmd.replace(spline="0.5").eye_fov(0)
    assert f["up"] == pytest.approx(1.3316032, abs=5e-8)
    assert f["left"] == pytest.approx(1.0586574, abs=5e-8)


def test_render_target_sizes(hmd: Hmd) -> None:
    assert hmd.render_target_size(1.0) == (1182, 1461)
    assert hmd.replace(spline="0.5").render_target_size(1.0) == (1182, 1464)
    w, h = hmd.render_target_size(0.5)
    assert (abs(w - 591) <= 1, abs(h - 731) <= 1) == (True, True)
    assert hmd.render_target_size(1.5)[0] * hmd.render_target_size(1.5)[1] == pytest.approx(3.89e6, rel=0.01)
    for density in (0.1, 3.0):
        w, h = hmd.render_target_size(density)
        assert w >= 1 and h >= 1
    with pytest.raises(ValueError, match="density"):
        hmd.render_target_size(0.0)


def test_lens_centre_is_derived_from_the_panel(hmd: Hmd) -> None:
    x, y = hmd.lens_centre_px("left")
    assert (round(x, 2), y) == (475.27, 540.0)
    xr, yr = hmd.lens_centre_px("right")
    assert (round(xr, 2), yr) == (1444.73, 540.0)
    assert x + xr == pytest.approx(1920.0)
    assert hmd.px_per_tan == pytest.approx(549.618, abs=1e-3)


def test_forward_at_lens_centre_is_exactly_the_axis(hmd: Hmd) -> None:
    for eye in (0, 1):
        cx, cy = hmd.lens_centre_px(eye)
        tan = hmd.forward(cx, cy, eye)
        assert tan.shape == (3, 2)
        assert np.all(tan == 0.0)
        np.testing.assert_array_equal(tan_to_dir(tan), np.tile([0.0, 0.0, -1.0], (3, 1)))


def test_forward_signs_and_mirroring(hmd: Hmd) -> None:
    cx, cy = hmd.lens_centre_px(0)
    up = hmd.forward(cx, cy - 100, 0)[1]  # a row above the centre: smaller row index -> +Y
    assert up[1] > 0 and up[0] == 0
    right = hmd.forward(cx + 100, cy, 0)[1]
    assert right[0] > 0
    # The right eye mirrors x about the panel centre.
    tl = hmd.forward(np.array([10.5, 300.5]), np.array([20.5, 700.5]), 0)
    tr = hmd.forward(1920 - np.array([10.5, 300.5]), np.array([20.5, 700.5]), 1)
    np.testing.assert_allclose(tr[..., 0], -tl[..., 0], atol=1e-12)
    np.testing.assert_allclose(tr[..., 1], tl[..., 1], atol=1e-12)


def test_channels_are_collinear_and_ordered(hmd: Hmd) -> None:
    tan = hmd.forward_eye(0)
    g = tan[:, :, 1]
    for c in (0, 2):
        cross = tan[:, :, c, 0] * g[..., 1] - tan[:, :, c, 1] * g[..., 0]
        assert np.abs(cross).max() < 1e-12
    rg, rr, rb = (np.hypot(tan[:, :, c, 0], tan[:, :, c, 1]) for c in (1, 0, 2))
    nz = rg > 0
    assert np.all(rr[nz] < rg[nz]) and np.all(rb[nz] > rg[nz])


def test_ca_coefficients_at_default_relief(hmd: Hmd) -> None:
    assert hmd.ca == pytest.approx((-0.01234, -0.0165, 0.02059, 0.0165), abs=1e-12)
    assert hmd.replace(eye_relief_m=0.008).ca == pytest.approx((-0.0112, -0.015, 0.0187, 0.015))
    assert hmd.replace(eye_relief_m=0.018).ca == pytest.approx((-0.015, -0.02, 0.025, 0.02))
    # Beyond the calibration ends: clamped (the SDK's choice, the config's out_of_range = "clamp").
    assert hmd.replace(eye_relief_m=0.002).ca == hmd.replace(eye_relief_m=0.008).ca
    assert hmd.replace(eye_relief_m=0.030).ca == hmd.replace(eye_relief_m=0.018).ca


@pytest.mark.parametrize(
    ("r", "red", "blue"),
    [
        (0.1, -0.7, 1.1),
        (0.25, -1.8, 2.9),
        (0.5, -4.1, 6.1),
        (0.75, -6.6, 9.1),
        (0.9, -7.4, 9.8),
        (1.0, -7.9, 10.1),
    ],
)
def test_ca_shift_in_display_pixels(hmd: Hmd, r: float, red: float, blue: float) -> None:
    """The doc's CA table (5.7, 14, 28, 41, 48, 54 deg = display radius 0.1 ... 1.0)."""
    shift = hmd.ca_shift_px(np.array(r))
    assert round(float(shift[0]), 1) == red
    assert round(float(shift[2]), 1) == blue
    assert shift[1] == 0.0


def test_ca_angle_at_54_degrees(hmd: Hmd) -> None:
    t, _ = hmd.channel_radius(np.array(1.0))
    deg = np.degrees(np.arctan(t) - np.arctan(t[1]))
    assert round(float(deg[0]), 2) == -0.80 and round(float(deg[2]), 2) == 0.99


@pytest.mark.parametrize(("t", "r"), [(0.5, 0.47694), (1.0, 0.83307), (1.3292863, 0.98250), (1.7, 1.10627)])
def test_inverse_radius_examples(hmd: Hmd, t: float, r: float) -> None:
    got, ok, _ = hmd.inverse_radius(np.array([t]))
    assert ok.all() and got[0] == pytest.approx(r, abs=5e-6)


ROUND_TRIP = [
    {"model": "sdk"},
    {"spline": "0.5"},
    {"model": "power"},
    {"model": "power", "power_p": 0.5},
    {"model": "power", "power_p": 2.0},
    {"model": "panotools"},
    {"eye_relief_m": 0.05},
]


@pytest.mark.parametrize("settings", ROUND_TRIP, ids=lambda s: ",".join(f"{k}={v}" for k, v in s.items()))
@pytest.mark.parametrize("channel", ["r", "g", "b"])
def test_forward_inverse_round_trip(hmd: Hmd, settings: dict[str, str | float], channel: str) -> None:
    h = hmd.replace(**settings)
    rng = np.random.default_rng(1)
    for eye in (0, 1):
        x0 = h.viewport_x0(eye)
        px = x0 + rng.uniform(0, 960, 2000)
        py = rng.uniform(0, 1080, 2000)
        px[0], py[0] = h.model_centre_px(eye)  # the centre itself
        c = "rgb".index(channel)
        tan = h.forward(px, py, eye)[:, c]
        inv = h.inverse(tan, eye, channel)
        assert inv.ok.all()
        np.testing.assert_allclose(inv.px[:, 0], px, atol=1e-6)
        np.testing.assert_allclose(inv.px[:, 1], py, atol=1e-6)


def test_inverse_reports_non_convergence(hmd: Hmd) -> None:
    tan = np.array([[0.3, 0.2], [50.0, 0.0], [np.nan, 0.0], [np.inf, 1.0]])
    inv = hmd.inverse(tan, 0)
    assert inv.ok.tolist() == [True, False, False, False]
    assert np.isfinite(inv.px[0]).all() and np.isnan(inv.px[1:]).all()
    with pytest.raises(InverseNotConverged, match="3 of 4"):
        hmd.inverse(tan, 0, strict=True)
    # A starved solver reports instead of returning a half-converged guess.
    starved = hmd.inverse(np.array([[0.9, 0.9]]), 0, max_iter=1)
    assert not starved.ok.any() and np.isnan(starved.px).all()


def test_spline_extrapolates_linearly_beyond_the_last_knot(hmd: Hmd) -> None:
    lens = hmd.lens
    assert isinstance(lens, SdkSpline)
    r2 = np.array([1.0, 1.5, 2.0, 4.0])
    s, ds = lens.scale(r2)
    k = lens.k
    np.testing.assert_allclose(s, k[10] + (k[10] - k[9]) * (10 * r2 - 10), rtol=1e-12)
    np.testing.assert_allclose(ds, 10 * (k[10] - k[9]), rtol=1e-12)
    s0, _ = lens.scale(np.array([0.0]))
    assert s0[0] == 1.0  # pinned at the centre


def test_spline_04_has_the_kink_and_05_is_c1(hmd: Hmd) -> None:
    eps = 1e-7
    for variant, kinked in (("0.4.4", True), ("0.5", False)):
        lens = hmd.replace(spline=variant).lens
        assert isinstance(lens, SdkSpline)
        _, below = lens.scale(np.array([0.9 - eps]))
        _, above = lens.scale(np.array([0.9 + eps]))
        assert bool(abs(below[0] - above[0]) > 1e-3) is kinked


EXTREMES = [
    {"eye_relief_m": 0.008},
    {"eye_relief_m": 0.018},
    {"eye_relief_m": 0.001},
    {"eye_relief_m": 0.05},
    {"model": "power", "power_p": 0.5},
    {"model": "power", "power_p": 2.0},
    {"model": "power", "power_p": 1.0},
    {"model": "panotools"},
    {"spline": "0.5"},
]


@pytest.mark.parametrize("settings", EXTREMES, ids=lambda s: ",".join(f"{k}={v}" for k, v in s.items()))
def test_extreme_settings_stay_finite(hmd: Hmd, settings: dict[str, str | float]) -> None:
    h = hmd.replace(**settings)
    for eye in (0, 1):
        d = h.raydir(eye)
        assert np.isfinite(d).all()
        np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-12)
        cx, cy = h.model_centre_px(eye)
        tan = h.forward(cx, cy, eye)
        assert np.all(tan == 0.0)
        fov = h.eye_fov(eye)
        assert all(math.isfinite(v) and v > 0 for v in fov.values())
        inv = h.inverse(np.zeros(2), eye)
        assert inv.ok and inv.px == pytest.approx([cx, cy])
    for density in (0.1, 3.0):
        assert min(h.render_target_size(density)) >= 1


def test_power_model_centre_and_slope_edges(hmd: Hmd) -> None:
    h = hmd.replace(model="power", power_p=0.5)
    t, dt = h.lens.radius(np.array([0.0, 1e-300, 0.5]))
    assert np.isfinite(t).all() and np.isfinite(dt).all()
    assert t[0] == 0.0


def test_raydir_shape_and_identity(hmd: Hmd) -> None:
    d = hmd.raydir()
    assert d.shape == (1080, 1920, 3, 3)
    assert (d[..., 2] < 0).all()  # everything looks forward (-Z)


def test_gl_uniforms_are_plain_and_consistent(hmd: Hmd) -> None:
    u = hmd.gl_uniforms()
    assert u["u_model"] == 0 and len(u["u_spline_k"]) == 11 and len(u["u_spline_seg"]) == 11
    assert u["u_lens_centre_px"][0] == pytest.approx([475.2671756, 540.0])
    assert u["u_fov"][0] == pytest.approx([1.0586574, 1.0923680, 1.3292863, 1.3292863], abs=5e-8)
    assert u["u_ca"] == pytest.approx([-0.01234, -0.0165, 0.02059, 0.0165])
    assert hmd.replace(model="panotools").gl_uniforms()["u_chroma_mode"] == 1
    import json

    json.dumps(u)  # plain numbers only


def test_rt_uv_covers_the_fov(hmd: Hmd) -> None:
    f = hmd.eye_fov(0)
    uv = hmd.tan_to_rt_uv(np.array([[-f["left"], f["up"]], [f["right"], -f["down"]], [0.0, 0.0]]), 0)
    np.testing.assert_allclose(uv[0], [0, 0], atol=1e-12)
    np.testing.assert_allclose(uv[1], [1, 1], atol=1e-12)


# --- config validation ------------------------------------------------------------------------------


def _write(tmp_path: Path, old: str, new: str) -> Path:
    text = default_config_path().read_text()
    assert old in text
    p = tmp_path / "hmd.toml"
    p.write_text(text.replace(old, new, 1))
    return p


def test_unknown_key_is_named_with_file_and_line(tmp_path: Path) -> None:
    p = _write(tmp_path, "ipd_m = 0.064", "ipd_m = 0.064\nipd_mm = 64")
    with pytest.raises(HmdConfigError) as err:
        Hmd.load(p)
    msg = str(err.value)
    line = next(i for i, s in enumerate(p.read_text().splitlines(), 1) if s.startswith("ipd_mm"))
    assert f"{p}:{line}: eye.ipd_mm: unknown key" in msg


def test_wrong_type_is_named(tmp_path: Path) -> None:
    p = _write(tmp_path, "max_r = 1.0", 'max_r = "one"')
    with pytest.raises(HmdConfigError, match=r"model\.sdk\.max_r.*positive number"):
        Hmd.load(p)
    p = _write(tmp_path, "k = [1.003, 1.02,", "k = [1.02,")
    with pytest.raises(HmdConfigError, match=r"model\.sdk\.k.*11"):
        Hmd.load(p)


def test_missing_key_and_syntax_error(tmp_path: Path) -> None:
    p = _write(tmp_path, "relief_m = 0.011", "")
    with pytest.raises(HmdConfigError, match=r"eye\.relief_m: missing"):
        Hmd.load(p)
    p = _write(tmp_path, "relief_m = 0.011", "relief_m = = 0.011")
    with pytest.raises(HmdConfigError, match="TOML syntax error"):
        Hmd.load(p)
    with pytest.raises(HmdConfigError, match="cannot read"):
        Hmd.load(tmp_path / "missing.toml")


def test_bad_overrides_are_rejected(hmd: Hmd) -> None:
    with pytest.raises(ValueError, match="lens model"):
        hmd.replace(model="fisheye")
    with pytest.raises(ValueError, match="eye_relief_m"):
        hmd.replace(eye_relief_m=-1.0)
    with pytest.raises(TypeError):
        hmd.replace(colour="red")
    with pytest.raises(ValueError, match="power_p must be a positive finite number, got 'x'"):
        hmd.replace(power_p="x")
    h = hmd.replace(spline="0.5", eye_relief_m=0.012)
    assert (h.model, h.spline, h.eye_relief_m, h.power_p) == ("sdk", "0.5", 0.012, hmd.power_p)


# --- an independent re-implementation, straight from the SDK's NDC formulation --------------------


def _sdk_ndc_raydir(
    px: FArray,
    py: FArray,
    eye: NDArray[np.int_],
    k: list[float],
    ca: tuple[float, float, float, float],
    dtype: type[np.floating[Any]] = np.float64,
) -> FArray:
    """LibOVR 0.4.4's path, written independently of render.optics: viewport NDC (y down), LensCenter,
    TanEyeAngleScale, per-segment Catmull-Rom by explicit cases, SDK tan (y down), then flip y."""
    f = dtype
    w_m, h_m, sep, f_m = 0.12576, 0.07074, 0.0635, 0.036
    vp_x = np.where(eye == 0, 0.0, 960.0).astype(f)
    ndc_x = (-1 + 2 * (px - vp_x) / 960).astype(f)
    ndc_y = (-1 + 2 * py / 1080).astype(f)
    lens_ndc = f(2 * ((w_m / 2 - sep / 2) / (w_m / 2)) - 1)  # left eye; the right eye mirrors
    lc = np.where(eye == 0, lens_ndc, -lens_ndc).astype(f)
    dx = (ndc_x - lc) * f(0.25 * w_m / f_m)
    dy = ndc_y * f(0.5 * h_m / f_m)
    r2 = dx * dx + dy * dy
    u = r2 * f(10.0)
    kk = np.clip(np.floor(u), 0, 10).astype(int)
    t = (u - kk).astype(f)
    K = np.asarray(k, dtype=f)
    kp = np.concatenate([K, [K[10] + (K[10] - K[9])] * 2]).astype(f)  # room for k+2 indexing
    p0 = np.where(kk == 0, f(1.0), kp[kk])
    p1 = kp[np.minimum(kk + 1, 11)]
    m0 = np.select(
        [kk == 0, kk == 9, kk == 10],
        [K[1] - K[0], 0.5 * (K[10] - K[9]), K[10] - K[9]],
        0.5 * (kp[np.minimum(kk + 1, 12)] - kp[np.maximum(kk - 1, 0)]),
    )
    m1 = np.select(
        [kk == 0, kk >= 9], [0.5 * (K[2] - K[0]), K[10] - K[9]], 0.5 * (kp[np.minimum(kk + 2, 12)] - kp[kk])
    )
    h00, h10, h01, h11 = 2 * t**3 - 3 * t**2 + 1, t**3 - 2 * t**2 + t, -2 * t**3 + 3 * t**2, t**3 - t**2
    s = np.where(kk == 10, K[10] + (K[10] - K[9]) * t, h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1).astype(f)
    out = []
    for scale in (1 + ca[0] + ca[1] * r2, np.ones_like(r2), 1 + ca[2] + ca[3] * r2):
        tx, ty_down = dx * s * scale, dy * s * scale
        v = np.stack([tx, -ty_down, -np.ones_like(tx)], axis=-1).astype(f)
        out.append(v / np.linalg.norm(v, axis=-1, keepdims=True))
    return np.stack(out, axis=-2)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_raydir_matches_an_independent_sdk_implementation(hmd: Hmd, dtype: type[np.floating[Any]]) -> None:
    """Every 5th pixel of both eyes; float32 shows the margin a GPU has against the 0.01 deg target."""
    d = hmd.raydir()[::5, ::5]
    py, px = np.mgrid[0:1080:5, 0:1920:5].astype(np.float64) + 0.5
    eye = (px >= 960).astype(int)
    ref = _sdk_ndc_raydir(
        px.astype(dtype), py.astype(dtype), eye, hmd.config["model"]["sdk"]["k"], hmd.ca, dtype
    )
    ref = ref.astype(np.float64)
    err_deg = np.degrees(np.arctan2(np.linalg.norm(np.cross(d, ref), axis=-1), np.sum(d * ref, axis=-1)))
    limit = 1e-9 if dtype is np.float64 else 1e-4  # measured: 3e-14 and 1.3e-5 deg
    assert err_deg.max() < limit, err_deg.max()


def test_error_line_points_into_the_right_table(tmp_path: Path) -> None:
    """`chroma` exists in three model tables: the error names the panotools one's line."""
    text = default_config_path().read_text()
    p = tmp_path / "hmd.toml"
    p.write_text(text.replace("chroma = [0.985, 1.0, 1.015]", "chroma = [0.985, 1.0]"))
    line = next(
        i for i, s in enumerate(p.read_text().splitlines(), 1) if s.startswith("chroma = [0.985, 1.0]")
    )
    with pytest.raises(HmdConfigError, match=rf":{line}: model\.panotools\.chroma: must be"):
        Hmd.load(p)
    p.write_text(text + "\n[model.fisheye]\nk = 1\n")
    with pytest.raises(HmdConfigError, match=r"model\.fisheye: unknown key"):
        Hmd.load(p)


def test_model_comparison_against_the_sdk(hmd: Hmd) -> None:
    """Green-ray angle to the SDK model inside the SDK FOV (every 8th pixel; docs/render.md figures)."""
    from riftd.render.raycount import fov_mask

    m = fov_mask(hmd, 0)[::8, ::8]
    ref = hmd.raydir(0)[::8, ::8, 1]

    def worst(**settings: str | float) -> float:
        d = hmd.replace(**settings).raydir(0)[::8, ::8, 1]
        e = np.degrees(np.arctan2(np.linalg.norm(np.cross(ref, d), axis=-1), np.sum(ref * d, axis=-1)))
        return float(e[m].max())

    assert 0.05 < worst(spline="0.5") < 0.1  # the variants differ only beyond r^2 = 0.9
    assert 0.5 < worst(model="panotools") < 1.0  # OpenHMD's hand-measured fit: within a degree
    assert worst(model="power", power_p=1.08) > 4.0  # the power law misses by degrees


def test_sampling_density_table(hmd: Hmd) -> None:
    """The doc's section 3.4 table: display vs render-target ppd and the oversampling ratio."""
    d = hmd.local_density(np.array([0.0, 0.25, 0.5, 0.75, 0.9, 1.0]))
    np.testing.assert_allclose(d["eccentricity_deg"], [0, 14.2, 27.8, 40.7, 48.5, 54.1], atol=0.05)
    np.testing.assert_allclose(d["display_radial"], [9.59, 9.83, 10.45, 10.72, 10.17, 10.02], atol=0.005)
    np.testing.assert_allclose(d["display_tangential"], [9.59, 9.77, 10.29, 11.03, 11.53, 11.85], atol=0.005)
    np.testing.assert_allclose(d["rt_radial"], [9.59, 10.21, 12.25, 16.70, 21.84, 27.86], atol=0.005)
    np.testing.assert_allclose(d["rt_tangential"], [9.59, 9.90, 10.84, 12.66, 14.47, 16.35], atol=0.005)
    np.testing.assert_allclose(d["rt_per_display"], [1.00, 1.05, 1.24, 1.79, 2.70, 3.84], atol=0.005)


def test_fov_in_degrees(hmd: Hmd) -> None:
    f = hmd.eye_fov(0)
    horizontal = math.degrees(math.atan(f["left"]) + math.atan(f["right"]))
    vertical = math.degrees(math.atan(f["up"]) + math.atan(f["down"]))
    assert (round(horizontal, 1), round(vertical, 1)) == (94.2, 106.1)


def test_hmd_is_hashable_by_settings(hmd: Hmd) -> None:
    assert hash(hmd) == hash(Hmd.load()) and hmd == Hmd.load()
    assert hmd.replace(model="power") != hmd
    assert len({hmd, Hmd.load(), hmd.replace(spline="0.5")}) == 2


@pytest.mark.gl
def test_cli_raydir_aov_matches_the_independent_sdk_model(tmp_path: Path, hmd: Hmd) -> None:
    """End to end: `riftd render --aov raydir` (GLSL, identity pose) against
    the independent SDK re-implementation above, within 0.01 deg on every traced pixel and channel.
    Measured on llvmpipe: max 1.9e-5 deg, median 3.6e-6 deg over 1,831,736 pixels x 3 channels."""
    import subprocess
    import sys

    out = tmp_path / "raydir.npy"
    cmd = [
        sys.executable,
        "-m",
        "riftd",
        "render",
        "--scene",
        "spheres",
        "--aov",
        "raydir",
        "--chroma",
        "rgb",
        "--fov",
        "sdk",
        "--out",
        str(out),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    gpu = np.load(out).astype(np.float64)
    assert gpu.shape == (1080, 1920, 3, 3)
    py, px = np.mgrid[0:1080, 0:1920].astype(np.float64) + 0.5
    ref = _sdk_ndc_raydir(px, py, (px >= 960).astype(int), hmd.config["model"]["sdk"]["k"], hmd.ca)
    inside = np.concatenate(
        [
            hmd.inside_fov(ref_tan, e)
            for e, ref_tan in ((0, hmd.forward_eye(0)[..., 1, :]), (1, hmd.forward_eye(1)[..., 1, :]))
        ],
        axis=1,
    )
    traced = ~np.isnan(gpu).any(axis=(2, 3))
    assert (traced == inside).all()
    g, r = gpu[traced], ref[traced]
    err = np.degrees(np.arctan2(np.linalg.norm(np.cross(g, r), axis=-1), np.sum(g * r, axis=-1)))
    assert err.max() < 0.01, err.max()


def _extrapolating(hmd: Hmd) -> Hmd:
    import copy
    import dataclasses

    cfg = copy.deepcopy(hmd.config)
    cfg["chroma"]["out_of_range"] = "extrapolate"
    return dataclasses.replace(hmd, config=cfg)


def test_extrapolated_eye_relief_that_breaks_a_channel_is_rejected(hmd: Hmd) -> None:
    ext = _extrapolating(hmd)
    # A little beyond the calibrated 8-18 mm stays usable: every channel positive and increasing.
    for relief in (0.005, 0.03):
        t, dt = ext.replace(eye_relief_m=relief).channel_radius(np.linspace(0, ext.panel_radius_max(), 500))
        assert (t[1:] > 0).all() and (dt > 0).all()
    # At 1 m the line runs away: red's factor turns negative inside the panel, rays would point backwards.
    with pytest.raises(ValueError, match=r"extrapolat.*R channel"):
        ext.replace(eye_relief_m=1.0)
    # The clamp rule (the SDK's, the default) never extrapolates, so any relief is fine there.
    assert hmd.replace(eye_relief_m=1.0).ca == hmd.replace(eye_relief_m=0.018).ca


def test_extrapolated_eye_relief_in_a_config_file_names_the_file(tmp_path: Path) -> None:
    text = default_config_path().read_text()
    text = text.replace('out_of_range = "clamp"', 'out_of_range = "extrapolate"')
    text = text.replace("relief_m = 0.011 ", "relief_m = 1.0 ")
    assert 'out_of_range = "extrapolate"' in text and "relief_m = 1.0 " in text
    path = tmp_path / "far.toml"
    path.write_text(text)
    with pytest.raises(HmdConfigError, match=r"far\.toml:[0-9]+: eye\.relief_m: eye relief"):
        Hmd.load(path)


def test_panel_radius_reaches_the_far_corner(hmd: Hmd) -> None:
    r = hmd.panel_radius_max()
    d = hmd.display_offset(960.0, 1080.0, 0)  # the left eye's inner corner (its lens sits 4.7 px outward)
    assert r == pytest.approx(float(np.hypot(*d)), rel=1e-12) and 1.2 < r < 1.5
