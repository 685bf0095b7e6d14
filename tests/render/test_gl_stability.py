"""Numerical stability of the GL side: the GLSL lens model against numpy at extreme settings and points,
and finite output for stiff scenes (near-parallel planes, spheres 1e5 units away) and extreme densities."""

from __future__ import annotations

from collections.abc import Iterator

import moderngl
import numpy as np
import pytest
from numpy.typing import NDArray
from riftd.render.optics import Hmd
from riftd.render.raycaster import Raycaster
from riftd.render.scene import parse_scene
from riftd.render.settings import RenderSettings

pytestmark = pytest.mark.gl

# The plane sits exactly at eye height (horizontal rays are parallel to it, numerator 0), another is
# tilted by 1e-6, a sphere straight ahead is 1e5 units away (the naive quadratic loses it in float32), a
# tiny sphere far off-axis, mirrors bouncing between them, shadowing lights far away.
STIFF = """
viewer = [0.0, 1.6, 0.0]
max_bounces = 1
[materials.mirror]
type = "phong"
color = [0.6, 0.6, 0.6]
specular = 0.5
shininess = 50.0
mirror = 0.5
[materials.floor]
type = "lambert"
color = [0.7, 0.7, 0.7]
checker_color = [0.2, 0.2, 0.2]
checker_scale = 0.5
[[planes]]
normal = [0.0, 1.0, 0.0]
offset = 1.6
material = "floor"
[[planes]]
normal = [0.0, 1e-6, 1.0]
offset = -2e5
material = "mirror"
[[spheres]]
center = [0.0, 1.6, -1e5]
radius = 1000.0
material = "mirror"
[[spheres]]
center = [3e4, 1.6, -1e5]
radius = 1.0
material = "floor"
[[boxes]]
min = [-5e4, -10.0, -1.5e5]
max = [-4e4, 1e4, -1.2e5]
material = "mirror"
[[lights]]
type = "point"
position = [1e6, 1e6, 1e6]
intensity = 1e6
shadows = true
[[lights]]
type = "directional"
direction = [0.0, -1.0, 1e-7]
shadows = true
"""


@pytest.fixture(scope="module")
def rc(gl_ctx: moderngl.Context, hmd: Hmd, flat_scene_toml: str) -> Iterator[Raycaster]:
    r = Raycaster(gl_ctx, hmd, parse_scene(flat_scene_toml, "flat.toml"), RenderSettings())
    yield r
    r.release()


def _probe_points(hmd: Hmd) -> NDArray[np.float64]:
    """Framebuffer points (x, y, eye) [n, 3] where the GLSL lens model is compared with numpy's."""
    pts: list[tuple[float, float, int]] = []
    for e in (0, 1):
        for c in (hmd.lens_centre_px(e), hmd.model_centre_px(e)):
            pts.append((*c, e))  # exactly at the centre: no atan2(0, 0), no pow(0, p)
        x0 = hmd.viewport_x0(e)
        for x, y in [(x0 + 0.5, 0.5), (x0 + 959.5, 1079.5), (x0 - 4000.0, -6000.0), (x0 + 1e4, 1e4)]:
            pts.append((x, y, e))  # panel corners (r^2 > 1: beyond the last knot) and far beyond
    rng = np.random.default_rng(4)
    for e in (0, 1):
        xy = rng.uniform([0, 0], [960, 1080], size=(64, 2)) + np.array([hmd.viewport_x0(e), 0.0])
        pts += [(x, y, e) for x, y in xy]
    return np.array(pts)


@pytest.mark.parametrize(
    "changes",
    [
        {},
        {"spline": "0.5"},
        {"eye_relief_m": 0.004},
        {"eye_relief_m": 0.008},
        {"eye_relief_m": 0.018},
        {"eye_relief_m": 0.03},
        {"model": "power", "power_p": 0.5},
        {"model": "power", "power_p": 1.0},
        {"model": "power", "power_p": 2.0},
        {"model": "panotools"},
    ],
)
def test_glsl_lens_model_matches_numpy(rc: Raycaster, hmd: Hmd, changes: dict[str, str | float]) -> None:
    h = hmd.replace(**changes)
    rc.update_settings(
        RenderSettings(model=h.model, spline=h.spline, eye_relief_m=h.eye_relief_m, power_p=h.power_p)
    )
    pts = _probe_points(h)
    gpu = rc.lens_probe(pts[:, 0], pts[:, 1], pts[:, 2].astype(int))
    ref = np.stack([h.forward(x, y, int(e)) for x, y, e in pts])
    assert np.isfinite(gpu).all()
    scale = np.maximum(np.abs(ref), 1.0)
    assert (np.abs(gpu - ref) / scale).max() < 2e-4
    centre = [0, 1, 6, 7] if h.model != "power" else [1, 7]
    assert (gpu[centre] == 0).all()


def test_extreme_settings_give_finite_aovs(rc: Raycaster, hmd: Hmd) -> None:
    # The steepest model near the centre (p = 0.5) beyond the calibrated eye relief, every channel; the
    # probe test above covers the other models point by point.
    rc.update_settings(
        RenderSettings(mode="full", chroma="rgb", model="power", power_p=0.5, eye_relief_m=0.03)
    )
    rc.render()
    a = rc.aovs(("raydir", "depth"))
    assert not np.isnan(a["raydir"]).any()  # full panel: every pixel traced
    assert np.isfinite(a["depth"]).all()


@pytest.mark.parametrize("density", [0.1, 3.0])
def test_conventional_at_extreme_densities(rc: Raycaster, hmd: Hmd, density: float) -> None:
    rc.update_settings(RenderSettings(mode="conventional", density=density))
    stats = rc.render()
    w, h = hmd.render_target_size(density)
    assert stats.rays["primary"] == 2 * w * h
    assert rc.baseline is not None  # conventional mode
    for tex in rc.baseline.eye_buffers:
        assert np.isfinite(np.frombuffer(tex.read(), np.float16)).all()
    assert rc.read_image().mean() > 20


def test_stiff_scene_stays_finite_and_hits_the_far_sphere(gl_ctx: moderngl.Context, hmd: Hmd) -> None:
    r = Raycaster(gl_ctx, hmd, parse_scene(STIFF, "stiff.toml"), RenderSettings())
    try:
        stats = r.render()
        assert stats.holes == 0 and stats.rays["shadow"] > 0 and stats.rays["reflection"] > 0
        hdr = np.frombuffer(r.grid.hdr.read(), np.float32).reshape(1080, 1920, 4)
        assert np.isfinite(hdr).all()
        a = r.aovs(("depth", "id"))
        assert np.isfinite(a["depth"]).all()
        # The pixel nearest the left lens axis looks straight down -Z at the sphere 1e5 units away.
        cx, cy = hmd.lens_centre_px(0)
        px, py = int(cx), int(cy)
        assert (a["id"][py, px] == 0).all()  # ids: spheres first in file order
        # float64 reference: the same ray (numpy forward map) against the same sphere.
        d = hmd.raydir(0)[py, px, 1]
        o = np.array([-0.032, 0.0, 0.0])  # default eye offset; the viewer height equals the centre's
        f = o - np.array([0.0, 0.0, -1e5])
        b = f @ d
        t = -b - np.sqrt(b * b - (f @ f - 1e6))
        assert abs(t - 99000.0) < 10.0
        assert np.abs(a["depth"][py, px] - t).max() < 0.5
    finally:
        r.release()
