"""The GL raycaster on llvmpipe: exact GPU ray counts, the raydir AOV against numpy, reconstruction
without holes or seams, the conventional baseline. One Raycaster per module; cheap scenes."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import moderngl
import numpy as np
import pytest
from riftd.render import raycount
from riftd.render.frame_stats import FrameStats
from riftd.render.optics import Hmd
from riftd.render.raycaster import Raycaster
from riftd.render.raycount import ExpectedRays
from riftd.render.scene import parse_scene
from riftd.render.settings import RenderSettings

pytestmark = pytest.mark.gl

# Smooth everywhere (no edges, no checker): reconstruction error shows up only as seams.
SMOOTH = """
[background]
zenith = [0.1, 0.3, 0.9]
horizon = [0.9, 0.7, 0.4]
ground = [0.2, 0.5, 0.2]
[materials.m]
type = "flat"
color = [0.5, 0.5, 0.5]
[[spheres]]
center = [0.0, 0.0, 1000.0]
radius = 1.0
material = "m"
"""


@pytest.fixture(scope="module")
def rc(gl_ctx: moderngl.Context, hmd: Hmd, cheap_scene_toml: str) -> Iterator[Raycaster]:
    r = Raycaster(gl_ctx, hmd, parse_scene(cheap_scene_toml, "cheap.toml"), RenderSettings())
    yield r
    r.release()


def _subset(stats: FrameStats, expected: ExpectedRays) -> None:
    assert stats.rays["primary"] == expected["primary"]
    assert stats.rays["primary_by_eye"] == expected["primary_by_eye"]
    assert stats.rays["primary_by_channel"] == expected["primary_by_channel"]
    got_tiers = stats.rays["primary_by_tier"]
    assert got_tiers == {k: v for k, v in expected["primary_by_tier"].items() if k in got_tiers}
    assert sum(got_tiers.values()) == expected["primary"]
    assert stats.pixels_reconstructed == expected["pixels_reconstructed"]
    assert stats.holes == 0


@pytest.mark.parametrize(
    ("mode", "fov", "chroma", "extra"),
    [
        ("full", "panel", "off", {}),
        ("full", "sdk", "rgb", {}),
        ("adaptive", "panel", "rgb", {}),
        ("adaptive", "sdk", "off", {"tiers": (12.0, 30.0)}),
        ("foveated", "panel", "off", {"gaze": ((0.3, -0.2), (-0.1, 0.25)), "falloff_deg": 5.0}),
    ],
)
def test_gpu_counts_equal_the_analytic_counts(
    rc: Raycaster, hmd: Hmd, mode: str, fov: str, chroma: str, extra: dict[str, Any]
) -> None:
    rc.update_settings(RenderSettings(mode=mode, fov=fov, chroma=chroma, **extra))
    stats = rc.render()
    expected = raycount.count_rays(
        hmd,
        mode,
        chroma,
        fov,
        radii_deg=extra.get("tiers"),
        falloff_deg=extra.get("falloff_deg"),
        gaze=extra.get("gaze"),
    )
    _subset(stats, expected)
    assert stats.rays["shadow"] == 0 and stats.rays["reflection"] == 0
    if mode == "foveated":
        gpu = rc.tier_map()
        for e in (0, 1):
            fovea = hmd.config["sampling"]["fovea_deg"]
            ref = raycount.tier_map(hmd, e, raycount.foveation_radii(fovea, 5.0), extra["gaze"][e])
            assert (gpu[e] == ref).all()


def test_conventional_counts_and_image(rc: Raycaster, hmd: Hmd) -> None:
    rc.update_settings(RenderSettings(mode="full", chroma="rgb"))
    rc.render()
    direct = rc.read_image().astype(np.float64)
    # clamp: SDK sampling without the vignette, which darkens the edge on purpose (tests/render/test_baseline.py)
    rc.update_settings(RenderSettings(mode="conventional", chroma="rgb", density=0.5, baseline="clamp"))
    stats = rc.render()
    _subset(stats, raycount.count_rays(hmd, "conventional", "rgb", density=0.5))
    img = rc.read_image().astype(np.float64)
    fov = np.concatenate([raycount.fov_mask(hmd, 0), raycount.fov_mask(hmd, 1)], axis=1)
    # Same scene, same view: the warped eye buffer agrees with the direct image inside the FOV
    # (edges differ by resampling blur), and the corners outside the eye buffer are black.
    assert np.abs(img - direct)[fov].mean() < 8.0
    assert img[0, 0].max() == 0 and img[-1, -1].max() == 0
    assert img[fov].mean() > 40


def test_raydir_aov_matches_the_numpy_forward_map(rc: Raycaster, hmd: Hmd) -> None:
    rc.update_settings(RenderSettings(mode="adaptive", fov="sdk", chroma="rgb"))
    rc.render()
    aovs = rc.aovs()
    raw = aovs["raydir"]
    assert raw.shape == (1080, 1920, 3, 3) and raw.dtype == np.float32
    gpu = raw.astype(np.float64)
    traced = np.concatenate([raycount.sample_tiers(hmd, e, "adaptive", "sdk") >= 0 for e in (0, 1)], axis=1)
    assert (np.isnan(gpu).all(axis=(2, 3)) == ~traced).all()
    ref = hmd.raydir()[traced]
    g = gpu[traced]
    angle = np.degrees(np.arctan2(np.linalg.norm(np.cross(g, ref), axis=-1), (g * ref).sum(-1)))
    assert angle.max() < 0.01
    assert np.allclose(np.linalg.norm(g, axis=-1), 1.0, atol=1e-5)
    depth, ids = aovs["depth"], aovs["id"]
    assert (np.isnan(depth) == ~traced[..., None]).all()
    assert ((ids == -2) == ~traced[..., None]).all()
    assert set(np.unique(ids[traced])) <= {-1, 0, 1}  # miss, sphere, plane
    assert (depth[ids >= 0] > 0).all()


def test_reconstruction_has_no_seams_or_holes(gl_ctx: moderngl.Context, hmd: Hmd) -> None:
    rc = Raycaster(gl_ctx, hmd, parse_scene(SMOOTH, "smooth.toml"), RenderSettings())
    try:
        for fov in ("panel", "sdk"):
            rc.update_settings(RenderSettings(mode="full", fov=fov))
            rc.render()
            full = rc.read_image().astype(np.int32)
            rc.update_settings(RenderSettings(mode="adaptive", fov=fov, tiers=(10.0, 25.0)))
            stats = rc.render()
            assert stats.holes == 0
            err = np.abs(rc.read_image().astype(np.int32) - full).max(axis=-1)
            tiers = np.concatenate(list(rc.tier_map()), axis=1)
            per_px = np.repeat(np.repeat(tiers, 4, axis=0), 4, axis=1)
            border = np.zeros_like(per_px, bool)
            border[:, 1:] |= per_px[:, 1:] != per_px[:, :-1]
            border[1:, :] |= per_px[1:, :] != per_px[:-1, :]
            assert border.sum() > 1000
            # A smooth image reconstructs to within a few 8-bit steps everywhere, tier borders included.
            assert err.max() <= 4, fov
            assert err[border].mean() <= err[per_px == 2].mean() + 1.0
    finally:
        rc.release()


def test_generic_shader_renders_the_same_image(rc: Raycaster) -> None:
    rc.update_settings(RenderSettings(mode="full"))
    rc.render()
    generated = rc.read_image()
    assert "hit_box" not in rc.source()
    rc.update_settings(RenderSettings(mode="full", shader="all"))
    rc.render()
    assert "hit_box" in rc.source()
    assert np.abs(rc.read_image().astype(int) - generated).max() <= 1


def test_chroma_resample_costs_only_guard_rays_and_matches_rgb(rc: Raycaster, hmd: Hmd) -> None:
    images = {}
    for chroma in ("off", "rgb", "resample"):
        rc.update_settings(RenderSettings(mode="full", chroma=chroma))
        stats = rc.render()
        images[chroma] = rc.read_image().astype(np.int32)
        if chroma == "resample":  # one green ray per pixel, plus blue's own where its source is off-panel
            expected = raycount.count_rays(hmd, "full", "resample", "panel")
            _subset(stats, expected)
            assert expected["guard"] < 0.05 * expected["primary"]
    d_resample = np.abs(images["resample"] - images["rgb"]).mean()
    d_off = np.abs(images["off"] - images["rgb"]).mean()
    assert d_resample < 0.5 * d_off
    # green is traced along the same rays in all three
    assert np.abs(images["resample"][..., 1] - images["rgb"][..., 1]).max() <= 1


def test_rejected_settings_keep_the_previous_ones(rc: Raycaster) -> None:
    rc.update_settings(RenderSettings(mode="adaptive"))
    with pytest.raises(ValueError):
        rc.update_settings(RenderSettings(mode="full", power_p=-1.0, model="power"))
    with pytest.raises(ValueError):
        RenderSettings(mode="sideways").validate()
    assert rc.settings.mode == "adaptive" and rc.hmd.model == "sdk"
    assert rc.render().rays["primary_by_tier"]["4x4"] > 0
