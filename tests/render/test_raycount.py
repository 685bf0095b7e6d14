"""Analytic ray counts: the doc's figures, tier geometry, and the invariants the GPU counters must meet."""

from __future__ import annotations

from typing import Any

import moderngl
import numpy as np
import pytest
from riftd.render.optics import Hmd
from riftd.render.raycount import (
    block_eccentricity,
    count_rays,
    fov_mask,
    foveation_radii,
    ray_table,
    sample_tiers,
    tier_map,
)


def test_ray_table_figures(hmd: Hmd) -> None:
    t = ray_table(hmd)
    assert t["conventional"] == {"primary": 2364 * 1461, "primary_rgb": 3_453_804}
    assert t["direct_panel"] == {"primary": 2_073_600, "primary_rgb": 3 * 2_073_600}
    assert t["direct_sdk_fov"]["primary"] == 2 * 915_868
    assert t["direct_sdk_fov"]["primary_rgb"] == 6 * 915_868
    conv = t["conventional"]["primary"]
    assert t["direct_panel"]["primary"] / conv == pytest.approx(0.60, abs=0.005)  # "40 % fewer"
    # The configured defaults keep adaptive and foveated within a 0.35x-conventional ray budget.
    assert t["adaptive"]["primary"] <= 0.35 * conv
    assert t["foveated"]["primary"] <= 0.35 * conv
    # matched at quality 1 (the acuity model as configured) fits the same budget
    assert (
        t["matched"]["primary"] <= 0.35 * conv and t["matched"]["primary_rgb"] == 3 * t["matched"]["primary"]
    )


def test_sdk_fov_pixels_per_eye(hmd: Hmd) -> None:
    for eye in (0, 1):
        assert int(fov_mask(hmd, eye).sum()) == 915_868
    assert 915_868 / (960 * 1080) == pytest.approx(0.883, abs=5e-4)


def test_conventional_scales_with_density(hmd: Hmd) -> None:
    assert count_rays(hmd, "conventional", density=0.5)["render_target"] == list(hmd.render_target_size(0.5))
    c = count_rays(hmd, "conventional", "rgb")
    assert c["primary"] == 3_453_804 and c["primary_by_eye"] == [1182 * 1461] * 2


def test_tier_map_geometry(hmd: Hmd) -> None:
    radii = (20.0, 35.0)
    tiers = tier_map(hmd, 0, radii)
    assert tiers.shape == (270, 240) and tiers.dtype == np.uint8
    ecc = block_eccentricity(hmd, 0)
    np.testing.assert_array_equal(tiers == 0, ecc < 20.0)
    np.testing.assert_array_equal(tiers == 2, ecc >= 35.0)
    # The block holding the lens centre is full rate; the corners are coarsest.
    cx, cy = hmd.lens_centre_px(0)
    assert tiers[int(cy // 4), int(cx // 4)] == 0
    assert tiers[0, 0] == tiers[-1, -1] == 2
    # Radii are eccentricity: the map is nearly mirror-symmetric between the eyes.
    right = tier_map(hmd, 1, radii)
    assert np.mean(right[:, ::-1] != tiers) < 0.01


def test_eccentricity_matches_angle_of_the_green_ray(hmd: Hmd) -> None:
    ecc = block_eccentricity(hmd, 0)
    tan = hmd.forward(4 * 10 + 2, 4 * 20 + 2, 0)[1]
    assert ecc[20, 10] == pytest.approx(np.degrees(np.arctan(np.hypot(*tan))), abs=1e-9)


def test_sample_lattice_per_tier(hmd: Hmd) -> None:
    t = sample_tiers(hmd, 0, "adaptive", radii_deg=(20.0, 35.0))
    blocks = tier_map(hmd, 0, (20.0, 35.0))
    for tier, per_block in ((0, 16), (1, 4), (2, 1)):
        n_blocks = int((blocks == tier).sum())
        assert int((t == tier).sum()) == n_blocks * per_block
    # Every traced sample is the top-left pixel of its k x k cell.
    ys, xs = np.nonzero(t == 2)
    assert np.all(xs % 4 == 0) and np.all(ys % 4 == 0)
    ys, xs = np.nonzero(t == 1)
    assert np.all(xs % 2 == 0) and np.all(ys % 2 == 0)


def test_counts_obey_channel_and_reconstruction_invariants(hmd: Hmd) -> None:
    for mode in ("full", "adaptive", "foveated"):
        for fov in ("panel", "sdk"):
            off = count_rays(hmd, mode, "off", fov)
            rgb = count_rays(hmd, mode, "rgb", fov)
            assert rgb["primary"] == 3 * off["primary"]
            assert set(rgb["primary_by_channel"]) == {"r", "g", "b"}
            assert sum(off["primary_by_tier"].values()) == off["primary"] == sum(off["primary_by_eye"])
            assert off["pixels_displayed"] - off["pixels_reconstructed"] == off["primary"]


def test_sdk_mask_applies_to_samples(hmd: Hmd) -> None:
    panel = count_rays(hmd, "adaptive", fov="panel")
    sdk = count_rays(hmd, "adaptive", fov="sdk")
    assert sdk["primary"] < panel["primary"]
    assert sdk["pixels_displayed"] == 2 * 915_868


def test_foveation_follows_the_gaze(hmd: Hmd) -> None:
    centred = count_rays(hmd, "foveated")
    # Looking up and outward moves the full-rate region with the gaze, and the count changes.
    gazed = count_rays(hmd, "foveated", gaze=((-0.6, 0.5), (0.6, 0.5)))
    assert gazed["primary"] != centred["primary"]
    t = sample_tiers(hmd, 0, "foveated", gaze=(-0.6, 0.5))
    ys, xs = np.nonzero(t == 0)
    cx, cy = hmd.lens_centre_px(0)
    assert xs.mean() < cx and ys.mean() < cy  # up-left of the lens centre (row 0 is the top)
    assert foveation_radii(20.0, 8.0) == (28.0, 44.0)


def test_more_generous_rings_cost_more_rays(hmd: Hmd) -> None:
    counts = [
        count_rays(hmd, "adaptive", radii_deg=r)["primary"] for r in ((0, 0), (15, 30), (30, 45), (90, 90))
    ]
    assert counts == sorted(counts)
    assert counts[0] == 2 * 240 * 270  # everything 4x4
    assert counts[-1] == 2_073_600  # everything full rate


def test_bad_arguments(hmd: Hmd) -> None:
    with pytest.raises(ValueError, match="ring radii"):
        tier_map(hmd, 0, (35.0, 20.0))
    with pytest.raises(ValueError, match="mode"):
        count_rays(hmd, "stochastic")
    with pytest.raises(ValueError, match="chroma"):
        count_rays(hmd, "full", chroma="rb")
    with pytest.raises(ValueError, match="falloff"):
        foveation_radii(10.0, 0.0)


def test_guard_band_covers_exactly_the_sources_off_the_image(hmd: Hmd) -> None:
    from riftd.render.raycount import GUARD_B, GUARD_R, guard_map, resample_sources

    src = resample_sources(hmd, 0)
    # Red is magnified less than green: its source point moves inward and never leaves the panel.
    g = guard_map(hmd, 0, "panel")
    assert not (g & GUARD_R).any()
    bx, by = src[..., 1, 0], src[..., 1, 1]
    off = (bx < 0.5) | (bx > 959.5) | (by < 0.5) | (by > 1079.5)  # past the outermost texel centres
    blue = (g & GUARD_B) != 0
    assert 35_000 < off.sum() < 45_000  # ~10 px of blue falls off each edge of the traced image
    assert (blue >= off).all()  # every off-image source gets its own ray ...
    assert blue.sum() - off.sum() < 0.02 * off.sum()  # ... plus only the thin safety margin
    # Source points agree with the exact per-pixel inverse map.
    tan = hmd.forward_eye(0)[::97, ::89]
    exact = hmd.inverse(tan[..., 2, :], 0, "g").px
    assert np.abs(exact - src[::97, ::89, 1]).max() < 2e-3
    # With the SDK FOV mask, sources that land on masked texels are guarded too.
    sdk = guard_map(hmd, 0, "sdk")
    assert not (sdk[~fov_mask(hmd, 0)]).any() and (sdk & GUARD_B).sum() > 0


def test_resample_counts_include_the_guard_rays(hmd: Hmd) -> None:
    from riftd.render.raycount import guard_map

    off = count_rays(hmd, "full", "off")
    res = count_rays(hmd, "full", "resample")
    guard = sum(int(np.count_nonzero(guard_map(hmd, e, "panel"))) for e in (0, 1))
    assert res["guard"] == guard and res["primary"] == off["primary"] + guard
    assert res["primary_by_channel"] == {"r": 0, "g": off["primary"], "b": guard}
    assert res["primary_by_tier"]["1x1"] == res["primary"]


@pytest.mark.gl
@pytest.mark.slow
@pytest.mark.parametrize(
    ("settings", "count"),
    [
        # A block centre within ~2e-5 deg of a tier ring: a float32 classification on the GPU would
        # disagree here (by a few blocks' rays); the uploaded float64 tier map cannot.
        (
            {"mode": "foveated", "gaze": ((0.0, 1.3293), (0.0, 1.3293))},
            {"gaze": ((0.0, 1.3293), (0.0, 1.3293))},
        ),
        ({"mode": "adaptive", "model": "panotools"}, {}),
        ({"mode": "full", "chroma": "resample"}, {}),
        ({"mode": "adaptive", "chroma": "resample", "fov": "sdk"}, {}),
        # matched: all four tiers (2x2 rays per pixel at the gaze), the SDK mask, three channels, and the
        # cubic reconstruction (which must count the same pixels and leave no holes at the mask's edge)
        (
            {
                "mode": "matched",
                "chroma": "rgb",
                "fov": "sdk",
                "quality": 0.5,
                "gaze": ((0.1, -0.2),) * 2,
                "reconstruct": "cubic",
            },
            {"quality": 0.5, "gaze": ((0.1, -0.2),) * 2},
        ),
        ({"mode": "matched", "chroma": "resample", "quality": 0.2}, {"quality": 0.2}),
    ],
)
def test_gpu_counts_equal_the_analytic_ones_at_ring_edges(
    gl_ctx: moderngl.Context, hmd: Hmd, flat_scene_toml: str, settings: dict[str, Any], count: dict[str, Any]
) -> None:
    from riftd.render.raycaster import Raycaster
    from riftd.render.scene import parse_scene
    from riftd.render.settings import RenderSettings

    rc = Raycaster(gl_ctx, hmd, parse_scene(flat_scene_toml, "flat.toml"), RenderSettings(**settings))
    try:
        stats = rc.render()
        s = rc.settings
        expected = count_rays(rc.hmd, s.mode, s.chroma, s.fov, **count)
    finally:
        rc.release()
    assert stats.rays["primary"] == expected["primary"]
    assert stats.rays["primary_by_eye"] == expected["primary_by_eye"]
    got_tiers = stats.rays["primary_by_tier"]
    assert got_tiers == {k: v for k, v in expected["primary_by_tier"].items() if k in got_tiers}
    assert stats.rays["primary_by_channel"] == expected["primary_by_channel"]
    assert stats.pixels_reconstructed == expected["pixels_reconstructed"] and stats.holes == 0
