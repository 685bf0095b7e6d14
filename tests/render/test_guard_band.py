"""Chroma resample at the panel edge: the guard band traces blue's own ray where its source is off-image."""

from __future__ import annotations

import moderngl
import numpy as np
import pytest
from numpy.typing import NDArray
from riftd.render import raycount
from riftd.render.optics import Hmd

pytestmark = [pytest.mark.gl, pytest.mark.slow]


def test_resample_blue_in_the_edge_band_is_as_good_as_per_channel_rays(
    gl_ctx: moderngl.Context, hmd: Hmd, cheap_scene_toml: str
) -> None:
    from riftd.render.raycaster import Raycaster
    from riftd.render.scene import parse_scene
    from riftd.render.settings import RenderSettings

    rc = Raycaster(gl_ctx, hmd, parse_scene(cheap_scene_toml, "cheap.toml"), RenderSettings())
    images = {}
    try:
        for key, s in (
            ("ref", RenderSettings(chroma="rgb", spp=2)),
            ("rgb", RenderSettings(chroma="rgb")),
            ("resample", RenderSettings(chroma="resample")),
            ("off", RenderSettings(chroma="off")),
            ("rgb_sdk", RenderSettings(chroma="rgb", fov="sdk")),
            ("resample_sdk", RenderSettings(chroma="resample", fov="sdk")),
        ):
            rc.update_settings(s)
            rc.render()
            images[key] = rc.read_image().astype(np.float64)
    finally:
        rc.release()
    vw, vh = hmd.viewport_size
    x = np.arange(2 * vw) % vw
    y = np.arange(vh)
    edge_dist = np.minimum.outer(np.minimum(y, vh - 1 - y), np.minimum(x, vw - 1 - x))
    band = edge_dist < 12
    fov = np.concatenate([raycount.fov_mask(hmd, 0), raycount.fov_mask(hmd, 1)], axis=1)

    def blue_mae(key: str, where: NDArray[np.bool_]) -> float:
        return float(np.abs(images[key][..., 2] - images["ref"][..., 2])[where].mean())

    # Panel edge band: within 10 % of exact per-channel rays; uncorrected CA is far worse.
    assert blue_mae("resample", band) <= 1.1 * blue_mae("rgb", band)
    assert blue_mae("off", band) > 2 * blue_mae("rgb", band)
    # SDK FOV: blue whose source lands on masked texels is traced too, not left uncorrected.
    rim = band | (fov & ~np.roll(fov, 12, axis=0)) | (fov & ~np.roll(fov, -12, axis=0))
    assert blue_mae("resample_sdk", rim & fov) <= 1.1 * blue_mae("rgb_sdk", rim & fov)
