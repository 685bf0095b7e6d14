"""The conventional pipeline's distortion mesh and eye-buffer ray grid."""

from __future__ import annotations

import numpy as np
import pytest
from riftd.render.distortion_mesh import distortion_mesh, rt_texel_tan, warp_reference
from riftd.render.optics import Hmd


@pytest.mark.parametrize("eye", [0, 1])
def test_mesh_shape_and_bounds(hmd: Hmd, eye: int) -> None:
    m = distortion_mesh(hmd, eye)
    assert m.pos_px.shape == (65 * 65, 2) and m.tan.shape == (65 * 65, 3, 2) and m.uv.shape == (65 * 65, 3, 2)
    assert m.indices.shape == (8192, 3) and m.indices.max() == 65 * 65 - 1
    assert m.rt_size == (1182, 1461)
    x0 = 960 * eye
    assert m.pos_px[:, 0].min() >= x0 and m.pos_px[:, 0].max() <= x0 + 960
    assert m.pos_px[:, 1].min() >= 0 and m.pos_px[:, 1].max() <= 1080
    # Every render-target grid point lands on the panel (the doc: the panel's tan image bulges past the FOV).
    assert m.valid.all()
    assert np.isfinite(m.vertex_array()).all() and m.vertex_array().shape == (4225, 8)


def test_mesh_green_uv_reproduces_the_grid(hmd: Hmd) -> None:
    m = distortion_mesh(hmd, 0)
    np.testing.assert_allclose(m.uv[:, 1], m.grid_uv, atol=1e-9)
    # Red is magnified less, blue more: red UVs pull toward the FOV centre, blue UVs push out.
    centre = m.uv[:, 1] - hmd.tan_to_rt_uv(np.zeros(2), 0)
    dr = np.linalg.norm(m.uv[:, 0] - hmd.tan_to_rt_uv(np.zeros(2), 0), axis=-1)
    db = np.linalg.norm(m.uv[:, 2] - hmd.tan_to_rt_uv(np.zeros(2), 0), axis=-1)
    dg = np.linalg.norm(centre, axis=-1)
    far = dg > 0.05
    assert np.all(dr[far] < dg[far]) and np.all(db[far] > dg[far])


def test_right_mesh_mirrors_left(hmd: Hmd) -> None:
    left, right = distortion_mesh(hmd, 0), distortion_mesh(hmd, 1)
    # Mirror: right vertex (i, j) corresponds to left vertex (n - i, j).
    lp = left.pos_px.reshape(65, 65, 2)[:, ::-1]
    rp = right.pos_px.reshape(65, 65, 2)
    np.testing.assert_allclose(rp[..., 0], 1920 - lp[..., 0], atol=1e-6)
    np.testing.assert_allclose(rp[..., 1], lp[..., 1], atol=1e-6)


def test_piecewise_linear_mesh_error_is_small_but_nonzero(hmd: Hmd) -> None:
    """Interpolating UVs across a 64x64 mesh vs the exact per-pixel map: sub-texel, as the SDK intended.

    Measured: median 0.08, max 0.79 texels (at the bottom edge, where the eye buffer is ~4x oversampled).
    """
    m = distortion_mesh(hmd, 0, n=64)
    # Midpoints of the vertical grid edges: linear interpolation of display position and UV.
    p = m.pos_px.reshape(65, 65, 2)
    uv = m.uv[:, 1].reshape(65, 65, 2)
    mid_px = 0.5 * (p[:-1] + p[1:])
    mid_uv = 0.5 * (uv[:-1] + uv[1:])
    exact = hmd.tan_to_rt_uv(hmd.forward(mid_px[..., 0], mid_px[..., 1], 0)[..., 1, :], 0)
    err_texels = np.abs(exact - mid_uv) * np.array(m.rt_size)
    assert 1e-3 < err_texels.max() < 1.0
    assert np.median(err_texels.max(axis=-1)) < 0.2


def test_mesh_density_and_bad_size(hmd: Hmd) -> None:
    assert distortion_mesh(hmd, 0, n=8, density=0.5).rt_size == hmd.render_target_size(0.5)
    with pytest.raises(ValueError, match="mesh size"):
        distortion_mesh(hmd, 0, n=0)


def test_rt_texel_tan_grid(hmd: Hmd) -> None:
    t = rt_texel_tan(hmd, 0)
    assert t.shape == (1461, 1182, 2)
    f = hmd.eye_fov(0)
    assert t[0, 0, 0] > -f["left"] and t[0, 0, 1] < f["up"]  # texel centres lie inside the FOV
    assert t[0, 0, 1] > t[-1, 0, 1]  # row 0 is the top (+up)
    uv = hmd.tan_to_rt_uv(t, 0)
    np.testing.assert_allclose(uv[0, 0], [0.5 / 1182, 0.5 / 1461], atol=1e-12)


def test_warp_reference_samples_bilinearly(hmd: Hmd) -> None:
    w, h = hmd.render_target_size(0.25)
    # An eye image whose value is linear in u: bilinear sampling reproduces it exactly inside the buffer.
    u = (np.arange(w) + 0.5) / w
    img = np.repeat(np.repeat(u[None, :, None], h, axis=0), 3, axis=2)
    out = warp_reference(hmd, 0, img, edge="black")
    uv = hmd.tan_to_rt_uv(hmd.forward_eye(0), 0)
    for c in range(3):
        uc, vc = uv[..., c, 0], uv[..., c, 1]
        shown = hmd.inside_fov(hmd.forward_eye(0)[..., 1, :], 0)  # the SDK draws only the FOV rectangle
        core = (uc > 1 / w) & (uc < 1 - 1 / w) & (vc >= 0) & (vc <= 1) & shown
        np.testing.assert_allclose(out[..., c][core], uc[core], atol=1e-9)
        outside = (
            (uc < 0) | (uc > 1) | (vc < 0) | (vc > 1) | ~hmd.inside_fov(hmd.forward_eye(0)[..., 1, :], 0)
        )
        assert np.all(out[..., c][outside] == 0)
