"""Reconstruction of the sparse lattices on llvmpipe (shaders/k_reconstruct*.glsl): fields written into
the HDR image at the traced points, the reconstruction passes run alone, the float result read back.
Cubic (Catmull-Rom) is exact for a linear ramp and a bicubic polynomial wherever its 4 x 4 taps lie in
the eye; bilinear only for the ramp; neither reads the other eye. And matched frames on the same small
panel: repeated bit for bit, counted as the analytic reference says."""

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

TAG = 7.0
F32 = NDArray[np.float32]


@pytest.fixture(scope="module")
def rc(gl_ctx: moderngl.Context, hmd: Hmd, flat_scene_toml: str) -> Iterator[Raycaster]:
    # a 384 x 216 panel (the DK2's optics at 1/5 of its pixels): the same passes, 1/25 of the work
    r = Raycaster(gl_ctx, hmd.at_scale(5), parse_scene(flat_scene_toml, "flat.toml"), RenderSettings())
    yield r
    r.release()


def _eye_coords(hmd: Hmd) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Eye-local x, y [h, w] and the spacing-4 lattice (the traced points)."""
    vw, vh = hmd.viewport_size
    x = np.tile(np.arange(2 * vw) % vw, (vh, 1)).astype(np.float64)
    y = np.repeat(np.arange(vh)[:, None], 2 * vw, axis=1).astype(np.float64)
    return x, y, (x % 4 == 0) & (y % 4 == 0)


def _reconstruct(rc: Raycaster, field: F32, method: str) -> F32:
    """``field`` [h, w, 3] given at the lattice points (one per 4x4 block, so both reconstruction levels
    run everywhere), reconstructed by ``method``: [h, w, 4]."""
    settings = RenderSettings(min_spacing=4, chroma="resample", reconstruct=method)
    if rc.settings != settings:
        rc.update_settings(settings)
        rc.render()  # the tier map, the lens tables, the reconstruction image
    direct = rc.direct
    assert direct is not None
    _, _, traced = _eye_coords(rc.hmd)
    hdr = np.zeros((*field.shape[:2], 4), np.float32)
    hdr[..., :3] = field
    hdr[..., 3] = np.where(traced, TAG, 0.0)
    rc.grid.hdr.write(np.ascontiguousarray(hdr).tobytes())
    direct.reconstruct({**direct.lens, "u_frame_tag": int(TAG)})
    h, w = field.shape[:2]
    return np.frombuffer(rc.grid.reconstruction().read(), np.float32).reshape(h, w, 4).copy()


def _interior(hmd: Hmd, margin: int = 16) -> NDArray[np.bool_]:
    """Pixels whose every cubic tap, at both levels, is a lattice point inside the eye."""
    x, y, _ = _eye_coords(hmd)
    vw, vh = hmd.viewport_size
    return (x >= margin) & (x < vw - margin) & (y >= margin) & (y < vh - margin)


def test_cubic_is_exact_for_a_ramp_and_a_bicubic_field_where_bilinear_is_not(rc: Raycaster) -> None:
    x, y, _ = _eye_coords(rc.hmd)
    vw, vh = rc.hmd.viewport_size
    u, v = x / vw, y / vh
    ramp = np.stack([0.1 + 0.5 * u, 0.2 + 0.3 * v, 0.3 + 0.2 * u + 0.2 * v], axis=-1).astype(np.float32)
    cubic = 0.4 + 0.3 * u**3 - 0.2 * u**2 * v + 0.1 * v**3 + 0.2 * u**3 * v**3 + 0.5 * (u - 0.5) ** 2
    field = np.stack([cubic, 1.5 - cubic, 0.5 * cubic], axis=-1).astype(np.float32)
    inner = _interior(rc.hmd)
    for method in ("bilinear", "cubic"):
        out = _reconstruct(rc, ramp, method)
        assert np.all(out[..., 3] == TAG)  # every pixel has a value: no holes
        np.testing.assert_allclose(out[inner][:, :3], ramp[inner], atol=2e-6)
    bil = _reconstruct(rc, field, "bilinear")
    cub = _reconstruct(rc, field, "cubic")
    np.testing.assert_allclose(cub[inner][:, :3], field[inner], atol=2e-6)
    assert np.abs(bil[inner][:, :3] - field[inner]).max() > 1e-5  # bilinear misses the curvature
    # in the eye's last 4 x 4 corner block both axes' cubic taps leave the eye: bilinear's value there
    corner = (x >= vw - 4) & (y >= vh - 4)
    np.testing.assert_allclose(cub[corner][:, :3], bil[corner][:, :3], atol=1e-6)
    assert np.all(cub[..., 3] == TAG) and np.isfinite(cub).all()  # no holes at the border either


def test_reconstruction_never_reads_the_other_eye(rc: Raycaster) -> None:
    x, _, _ = _eye_coords(rc.hmd)
    vw = rc.hmd.viewport_size[0]
    left = np.arange(2 * vw)[None, :].repeat(x.shape[0], axis=0) < vw
    for bright_left in (True, False):
        bright = left if bright_left else ~left
        field = np.where(bright[..., None], 1000.0, 0.25 + 0.0 * x[..., None]).astype(np.float32)
        field = np.broadcast_to(field, (*x.shape, 3)).copy()
        for method in ("bilinear", "cubic"):
            out = _reconstruct(rc, field, method)
            np.testing.assert_allclose(out[~bright][:, :3], 0.25, atol=1e-6)
            np.testing.assert_allclose(out[bright][:, :3], 1000.0, rtol=1e-6)


def test_cubic_overshoot_is_clamped_at_zero(rc: Raycaster) -> None:
    x, _, _ = _eye_coords(rc.hmd)
    step = np.where(x % 96 < 48, 1.0, 0.0)  # a hard edge: Catmull-Rom's negative lobes undershoot
    field = np.repeat(step[..., None], 3, axis=-1).astype(np.float32)
    out = _reconstruct(rc, field, "cubic")
    assert out[..., :3].min() >= 0.0 and out[..., :3].max() > 1.0  # clamped below, overshoots above


def test_matched_frames_repeat_exactly_and_count_what_the_reference_says(rc: Raycaster) -> None:
    """Same settings, same frame (bit for bit), across a mode switch; the GPU's counts are the analytic ones."""
    from riftd.render.raycount import count_rays

    settings = RenderSettings(mode="matched", quality=0.02, reconstruct="cubic", gaze=((0.2, 0.0),) * 2)
    rc.update_settings(settings)
    first = rc.render()
    img = rc.read_image()
    rc.update_settings(RenderSettings(mode="adaptive"))
    rc.render()
    rc.update_settings(settings)
    again = rc.render()
    np.testing.assert_array_equal(rc.read_image(), img)
    expected = count_rays(rc.hmd, "matched", quality=0.02, gaze=settings.gaze)
    for stats in (first, again):
        assert stats.rays["primary_by_tier"] == expected["primary_by_tier"]
        assert stats.pixels_reconstructed == expected["pixels_reconstructed"] and stats.holes == 0
    assert min(expected["primary_by_tier"].values()) > 0  # all four tiers on this small panel
