"""The conventional baseline's edge: SDK clamp-to-edge sampling and vignette, no blue rim, the FOV mask."""

from __future__ import annotations

import moderngl
import numpy as np
import pytest
from numpy.typing import NDArray
from riftd.render import raycount
from riftd.render.distortion_mesh import FADE_OUT_BORDER_FRACTION, distortion_mesh, edge_shade, warp_reference
from riftd.render.optics import Hmd


def test_edge_shade_is_the_sdk_fade() -> None:
    centre = edge_shade(np.zeros(2), np.full(2, 0.5))
    assert centre == 1.0
    f = FADE_OUT_BORDER_FRACTION
    # Texture side: linear over the last f of blue's NDC, 0 at and beyond the buffer edge.
    uv = np.array([[1.0, 0.5], [0.5 + (1 - f / 2) / 2, 0.5], [1.2, 0.5], [0.5, -0.1]])
    np.testing.assert_allclose(edge_shade(np.zeros((4, 2)), uv), [0.0, 0.5, 0.0, 0.0], atol=1e-12)
    # Screen side: twice as steep.
    np.testing.assert_allclose(edge_shade(np.array([[1 - f / 4, 0.0]]), np.full((1, 2), 0.5)), [0.5])


def test_mesh_shade_and_margin(hmd: Hmd) -> None:
    m = distortion_mesh(hmd, 0, n=16, margin=1)
    assert m.pos_px.shape == (19 * 19, 2) and m.indices.shape == (2 * 18 * 18, 3)
    assert m.shade.shape == (19 * 19,) and m.shade.min() == 0.0 and m.shade.max() == 1.0
    grid = m.grid_uv.reshape(19, 19, 2)
    assert grid[0, 0, 0] < 0 and grid[-1, -1, 0] > 1  # the ring lies beyond the eye buffer
    assert (m.shade.reshape(19, 19)[[0, -1]] == 0).all()  # and is fully faded
    with pytest.raises(ValueError, match="margin"):
        distortion_mesh(hmd, 0, n=4, margin=5)


def test_warp_reference_edge_modes(hmd: Hmd) -> None:
    w, h = hmd.render_target_size(0.25)
    img = np.full((h, w, 3), 0.5)
    shown = raycount.fov_mask(hmd, 0)
    black = warp_reference(hmd, 0, img, edge="black")
    clamp = warp_reference(hmd, 0, img, edge="clamp")
    sdk = warp_reference(hmd, 0, img, edge="sdk")
    # Clamp-to-edge: a constant buffer stays constant everywhere it is shown, in every channel.
    assert np.allclose(clamp[shown], 0.5) and (clamp[~shown] == 0).all()
    # Black: blue (spreads furthest) is lost in a rim inside the FOV while green is not.
    rim = shown & (black[..., 2] == 0)
    assert rim.sum() > 20_000 and np.allclose(black[..., 1][shown], 0.5)
    # SDK: all three channels scaled by the same shade, in [0, 0.5], 0.5 in the middle.
    assert np.allclose(sdk[..., 0], sdk[..., 2]) and sdk.max() == pytest.approx(0.5)
    assert sdk[540, 480, 1] == pytest.approx(0.5) and (sdk[shown, 1] < 0.5).mean() > 0.03
    with pytest.raises(ValueError, match="edge"):
        warp_reference(hmd, 0, img, edge="wrap")


@pytest.mark.gl
@pytest.mark.slow
def test_gl_baselines_have_no_blue_rim_and_show_the_fov(
    gl_ctx: moderngl.Context, hmd: Hmd, cheap_scene_toml: str
) -> None:
    from riftd.render.raycaster import Raycaster
    from riftd.render.scene import parse_scene
    from riftd.render.settings import RenderSettings

    rc = Raycaster(gl_ctx, hmd, parse_scene(cheap_scene_toml, "cheap.toml"), RenderSettings(chroma="rgb"))
    try:
        rc.render()
        direct = rc.read_image().astype(np.int32)
        fov = np.concatenate([raycount.fov_mask(hmd, 0), raycount.fov_mask(hmd, 1)], axis=1)
        out = {}
        for edge in ("black", "clamp", "sdk"):
            rc.update_settings(RenderSettings(mode="conventional", chroma="rgb", density=0.5, baseline=edge))
            rc.render()
            out[edge] = rc.read_image().astype(np.int32)
    finally:
        rc.release()

    def rim(img: NDArray[np.int32]) -> NDArray[np.bool_]:
        """Green shown, blue gone, where the scene has blue."""
        found: NDArray[np.bool_] = fov & (direct[..., 2] > 20) & (img[..., 2] == 0) & (img[..., 1] > 10)
        return found

    assert rim(out["black"]).sum() > 30_000  # 0 outside the eye buffer: a solid yellow rim
    assert rim(out["clamp"]).sum() == 0 and rim(out["sdk"]).sum() == 0
    # Conventional shows exactly the SDK FOV rectangle (no mesh-chord holes), black outside it.
    lit = out["clamp"].max(axis=-1) > 0
    assert (lit == fov).all()
    # The vignette darkens only the edge: the centre equals clamp, the edge is darker.
    assert (out["sdk"][500:580, 400:560] == out["clamp"][500:580, 400:560]).all()
    assert out["sdk"][fov].sum() < out["clamp"][fov].sum()


def test_one_density_range_for_settings_config_and_cli() -> None:
    from riftd.render.settings import DENSITY_RANGE, RenderSettings

    from riftd.core import paths
    from riftd.daemon.config import Config

    lo, hi = DENSITY_RANGE
    cfg = Config.load(paths.config_file("riftd.toml"))
    for ok in (lo, hi):
        RenderSettings(density=ok).validate()
        cfg.set({"render": {"density": ok}})
    for bad in (lo - 0.01, hi + 0.01):
        with pytest.raises(ValueError, match="density"):
            RenderSettings(density=bad).validate()
        with pytest.raises(ValueError, match="density"):
            cfg.set({"render": {"density": bad}})
    text = paths.config_file("riftd.toml").read_text()
    assert f"{lo:g} .. {hi:g}" in text  # the comment in configs/riftd.toml says the same
