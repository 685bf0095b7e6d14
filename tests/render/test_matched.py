"""Matched mode's tier map (render/matched.py): the acuity model, the pixel solid angle from the lens
Jacobian, and the tiers they choose. The GPU's counts of the mode are in test_raycount.py."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from riftd.render.matched import (
    SS_TIER,
    TIER_RAYS_PER_PX,
    acuity_density,
    block_solid_angle,
    matched_tier_map,
    rays_per_pixel,
    required_spp,
    tiers_for_spp,
)
from riftd.render.optics import Hmd, tan_to_dir
from riftd.render.raycount import block_eccentricity, count_rays


def test_acuity_falls_with_eccentricity_as_the_linear_mar_law() -> None:
    d = acuity_density([0.0, 2.5, 10.0], mar0_arcmin=1.0, e2_deg=2.5)
    # MAR = 1, 2, 5 arcmin: one sample per MAR per axis
    np.testing.assert_allclose(d, [3600.0, 900.0, 144.0])
    with pytest.raises(ValueError, match="e2_deg"):
        acuity_density(1.0, 1.0, 0.0)


def test_required_samples_grow_with_solid_angle_and_fall_with_eccentricity() -> None:
    area = np.array([0.004, 0.008, 0.016])
    n = required_spp(area, 5.0, 1.0, 1.0, 2.5)
    assert np.all(np.diff(n) > 0)
    n_e = required_spp(0.008, np.array([0.0, 5.0, 20.0, 40.0]), 1.0, 1.0, 2.5)
    assert np.all(np.diff(n_e) < 0)
    assert required_spp(0.008, 5.0, 0.5, 1.0, 2.5) == pytest.approx(0.5 * float(n[1]))
    for bad in (0.0, -1.0, math.nan, 1e9):
        with pytest.raises(ValueError, match="quality"):
            required_spp(0.008, 5.0, bad, 1.0, 2.5)


def test_tiers_deliver_the_asked_density() -> None:
    n = np.array([0.01, 1 / 16, 0.07, 0.25, 0.3, 1.0, 1.01, 50.0])
    t = tiers_for_spp(n)
    np.testing.assert_array_equal(t, [2, 2, 1, 1, 0, 0, SS_TIER, SS_TIER])
    got = np.asarray(TIER_RAYS_PER_PX)[t]
    assert np.all((got >= n) | (t == SS_TIER))  # below the cap, every block gets at least what it asks


def test_pixel_solid_angle_is_the_lens_jacobian(hmd: Hmd) -> None:
    area = block_solid_angle(hmd, 0)
    # finite differences of the forward map at a few blocks: the angle subtended by one pixel step
    for by, bx in ((135, 120), (40, 200), (250, 10)):
        px, py = hmd.viewport_x0(0) + 4 * bx + 2.0, 4 * by + 2.0
        h = 0.5
        pts = np.array([[px - h, py], [px + h, py], [px, py - h], [px, py + h]])
        d = tan_to_dir(hmd.forward(pts[:, 0], pts[:, 1], 0)[:, 1, :])
        dx, dy = (d[1] - d[0]) / (2 * h), (d[3] - d[2]) / (2 * h)
        fd = np.degrees(1.0) ** 2 * float(np.linalg.norm(np.cross(dx, dy)))
        assert area[by, bx] == pytest.approx(fd, rel=2e-3)
    centre = float(area[135, 120])
    # the lens magnifies most on its axis: a pixel there subtends the most, at the rim the least
    assert centre == pytest.approx(float(area.max()), rel=0.01) and float(area.min()) < 0.5 * centre
    assert float(block_solid_angle(hmd.at_scale(2), 0)[67, 60]) == pytest.approx(4 * centre, rel=0.05)


def test_tier_map_follows_eccentricity_and_the_gaze(hmd: Hmd) -> None:
    t = matched_tier_map(hmd, 0, 1.0)
    rays = np.asarray(TIER_RAYS_PER_PX)[t]
    ecc = block_eccentricity(hmd, 0)
    assert t[np.unravel_index(np.argmin(ecc), ecc.shape)] == SS_TIER  # the eye out-resolves the centre
    assert rays[ecc > 40].max() < rays[ecc < 5].min()
    gaze = (0.5, 0.0)
    tg = np.asarray(TIER_RAYS_PER_PX)[matched_tier_map(hmd, 0, 1.0, gaze)]
    egaze = block_eccentricity(hmd, 0, gaze)
    assert tg[egaze < 3].min() == 4.0 and rays[egaze < 3].mean() < 4.0  # the 2x2 rays move to the gaze


def test_quality_knob_is_monotone_and_scales_with_the_grid(hmd: Hmd) -> None:
    qs = (0.05, 0.2, 1.0, 4.0)
    rpp = [rays_per_pixel(hmd, q) for q in qs]
    assert all(b > a for a, b in itertools.pairwise(rpp))
    assert rpp[-1] <= 4.0
    vw, vh = hmd.viewport_size
    assert count_rays(hmd, "matched", quality=0.2)["primary"] == pytest.approx(rpp[1] * 2 * vw * vh)
    # a half-resolution grid's pixel subtends 4x the solid angle: it asks more rays per grid pixel
    assert rays_per_pixel(hmd.at_scale(2), 0.2) > rpp[1]
