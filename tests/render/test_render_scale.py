"""Render scale 2 (dynamic resolution): the half-resolution grid sees the display's own rays, its GPU ray
counts equal the analytic ones on that grid, the upscale is the per-eye bilinear map it documents (numpy
reference), the SDK FOV stays exact at the display's resolution; and the tonemap's polynomial stays
within its stated bound of pow()."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import moderngl
import numpy as np
import pytest
from riftd.render import raycount
from riftd.render.gl_shaders import shader_text
from riftd.render.optics import Hmd
from riftd.render.raycaster import Raycaster
from riftd.render.scene import parse_scene
from riftd.render.settings import RenderSettings


def test_the_grid_sees_the_display_points_at_its_pixel_centres(hmd: Hmd) -> None:
    grid = hmd.at_scale(2)
    assert grid.resolution == (960, 540) and grid.viewport_size == (480, 540)
    assert grid.at_scale(1) is grid and hmd.at_scale(1) is hmd
    gx, gy = np.meshgrid(np.arange(0, 960, 7) + 0.5, np.arange(0, 540, 5) + 0.5)
    for eye in (0, 1):
        x = gx[:, : gx.shape[1] // 2] + eye * 480
        y = gy[:, : gx.shape[1] // 2]
        assert np.array_equal(grid.forward(x, y, eye), hmd.forward(2 * x, 2 * y, eye))
    assert grid.eye_fov(0) == hmd.eye_fov(0)  # the FOV rectangle is in tan space: unchanged
    with pytest.raises(ValueError, match="render scale"):
        hmd.at_scale(7)  # 1920 / 14 px per eye is no whole number of 4x4 blocks
    with pytest.raises(ValueError, match="render scale"):
        hmd.at_scale(0)


def test_render_settings_refuse_what_scale_2_cannot_do() -> None:
    with pytest.raises(ValueError, match="scale"):
        RenderSettings(scale=3).validate()
    with pytest.raises(ValueError, match="spp > 1 only at scale 1"):
        RenderSettings(scale=2, spp=2).validate()


@pytest.fixture(scope="module")
def rc(gl_ctx: moderngl.Context, hmd: Hmd, cheap_scene_toml: str) -> Iterator[Raycaster]:
    r = Raycaster(gl_ctx, hmd, parse_scene(cheap_scene_toml, "cheap.toml"), RenderSettings())
    yield r
    r.release()


@pytest.mark.gl
@pytest.mark.parametrize(
    ("mode", "fov", "chroma", "extra"),
    [
        ("full", "panel", "off", {}),
        ("full", "sdk", "rgb", {}),
        ("adaptive", "sdk", "resample", {}),
        ("foveated", "panel", "off", {"gaze": ((0.3, -0.2), (-0.1, 0.25)), "falloff_deg": 5.0}),
    ],
)
def test_gpu_counts_equal_the_analytic_counts_on_the_grid(
    rc: Raycaster, hmd: Hmd, mode: str, fov: str, chroma: str, extra: dict[str, Any]
) -> None:
    rc.update_settings(RenderSettings(mode=mode, fov=fov, chroma=chroma, scale=2, **extra))
    stats = rc.render()
    grid = hmd.at_scale(2)
    expected = raycount.count_rays(
        grid, mode, chroma, fov, falloff_deg=extra.get("falloff_deg"), gaze=extra.get("gaze")
    )
    assert stats.scale == 2
    for key in ("primary", "primary_by_eye", "primary_by_channel"):
        assert stats.rays[key] == expected[key], key
    assert stats.pixels_reconstructed == expected["pixels_reconstructed"]
    assert stats.holes == 0
    assert expected["primary"] * 3 < raycount.count_rays(hmd, mode, chroma, fov)["primary"]


def _upscale_reference(grid_img: np.ndarray, shown: np.ndarray, scale: int) -> np.ndarray:
    """upscale.frag.glsl in numpy: per eye, display pixel q at grid texel coordinate (q + 0.5) / s,
    clamped to the eye's texel centres, bilinear over the shown grid pixels (weights renormalised)."""
    gh, gw2 = shown.shape
    gw = gw2 // 2
    h, w = gh * scale, gw2 * scale
    out = np.zeros((h, w, 3))
    ys = np.clip((np.arange(h) + 0.5) / scale, 0.5, gh - 0.5) - 0.5
    y0 = np.floor(ys).astype(int)
    fy = ys - y0
    y1 = np.minimum(y0 + 1, gh - 1)
    val = grid_img.astype(np.float64) * shown[..., None]
    for eye in (0, 1):
        xs = np.clip((np.arange(w // 2) + 0.5) / scale, 0.5, gw - 0.5) - 0.5
        x0 = np.floor(xs).astype(int)
        fx = xs - x0
        x1 = np.minimum(x0 + 1, gw - 1)
        x0g, x1g = x0 + eye * gw, x1 + eye * gw
        num = np.zeros((h, w // 2, 3))
        den = np.zeros((h, w // 2))
        for yy, wy in ((y0, 1 - fy), (y1, fy)):
            for xx, wx in ((x0g, 1 - fx), (x1g, fx)):
                wgt = wy[:, None] * wx[None, :] * shown[yy][:, xx]
                num += wgt[..., None] * val[yy][:, xx]
                den += wgt
        out[:, eye * (w // 2) : (eye + 1) * (w // 2)] = num / np.maximum(den, 1e-9)[..., None]
    return out


@pytest.mark.gl
@pytest.mark.parametrize("fov", ["panel", "sdk"])
def test_the_upscale_is_the_per_eye_bilinear_map_and_keeps_the_fov_exact(
    rc: Raycaster, hmd: Hmd, fov: str
) -> None:
    rc.update_settings(RenderSettings(mode="full", fov=fov, scale=2))
    stats = rc.render()
    assert stats.holes == 0
    img = rc.read_image().astype(np.float64)
    assert rc.grid.out is not None  # a scaled grid has its own output
    grid_raw = np.frombuffer(rc.grid.out.read(), np.uint8).reshape(540, 960, 4)
    shown = grid_raw[..., 3] > 0  # masked grid pixels carry alpha 0
    if fov == "sdk":
        grid = hmd.at_scale(2)
        mask = np.concatenate([raycount.fov_mask(grid, 0), raycount.fov_mask(grid, 1)], axis=1)
        assert np.array_equal(shown, mask)
    else:
        assert shown.all()
    ref = _upscale_reference(grid_raw[..., :3], shown, 2)
    display = np.concatenate([raycount.fov_mask(hmd, 0), raycount.fov_mask(hmd, 1)], axis=1)
    inside = display if fov == "sdk" else np.ones(display.shape, bool)
    # where any of the 4 grid neighbours is shown: the GPU's filter within 2 LSB (3 at the FOV edge, where
    # dividing by a small 8-bit alpha magnifies its rounding)
    fallback = np.zeros_like(inside)
    if fov == "sdk":
        ref_den = _upscale_reference(np.ones((540, 960, 3)) * 255.0, shown, 2)[..., 0]
        fallback = inside & (ref_den < 1.0)
    use = inside & ~fallback
    assert np.abs(img - ref)[use].max() <= (3.0 if fov == "sdk" else 2.0)
    assert fallback.sum() < 0.002 * inside.sum()  # only a thin edge of the FOV needs the fallback
    if fov == "sdk":
        assert img[~display].max() == 0  # outside the display's own mask: black, at full resolution
        assert (img[display].sum(-1) > 0).mean() > 0.99  # no black rim inside it
    # no bleeding across the centre line: the last left-eye column comes from left-eye texels only
    assert np.abs(img[:, 959] - ref[:, 959])[use[:, 959]].max() <= 3.0


@pytest.mark.gl
def test_scale_2_agrees_with_scale_1_up_to_resolution(rc: Raycaster) -> None:
    rc.update_settings(RenderSettings(mode="full", scale=1))
    rc.render()
    full = rc.read_image().astype(np.float64)
    rc.update_settings(RenderSettings(mode="full", scale=2))
    rc.render()
    half = rc.read_image().astype(np.float64)
    diff = np.abs(full - half).mean(axis=-1)
    assert diff.mean() < 6.0  # the same picture: errors only at edges and on the checker
    assert np.median(diff) < 1.0


def _poly_coefficients() -> list[float]:
    text = shader_text("tonemap.glsl")
    m = re.search(r"t \* \(([-\d.]+) \+ t \* \(([-\d.]+) \+ t \* \(([-\d.]+) \+ t \* ([-\d.]+)\)\)\)", text)
    assert m, "the tonemap polynomial is not where this test reads it"
    return [float(v) for v in m.groups()]


def test_the_tonemap_polynomial_stays_within_its_bound_of_pow() -> None:
    c1, c2, c3, c4 = _poly_coefficients()
    x = np.concatenate([np.linspace(0.0, 1.0, 200_001), np.geomspace(1e-9, 1e-2, 20_001)])
    t = np.sqrt(np.sqrt(x))
    approx = np.clip(t * (c1 + t * (c2 + t * (c3 + t * c4))), 0.0, 1.0)
    err = np.abs(approx - x ** (1 / 2.2)) * 255.0
    assert err.max() <= 0.12
    assert np.all(np.diff(approx[:200_001]) >= -1e-12)  # monotonic: no banding reversal


@pytest.mark.gl
def test_the_gpu_tonemap_matches_pow_within_half_a_step(gl_ctx: moderngl.Context) -> None:
    n = 4096
    src = "\n".join(
        [
            "#version 430",
            shader_text("tonemap.glsl"),
            "layout(local_size_x = 64) in;",
            "layout(std430, binding = 0) buffer In { float xs[]; };",
            "layout(std430, binding = 1) buffer Out { float ys[]; };",
            "void main() { uint i = gl_GlobalInvocationID.x; ys[i] = tonemap(vec3(xs[i])).g; }",
        ]
    )
    prog = gl_ctx.compute_shader(src)
    x = np.concatenate([np.linspace(0, 1, n // 2), np.geomspace(1e-7, 1, n // 2)]).astype(np.float32)
    bi = gl_ctx.buffer(x.tobytes())
    bo = gl_ctx.buffer(reserve=n * 4)
    try:
        bi.bind_to_storage_buffer(0)
        bo.bind_to_storage_buffer(1)
        prog.run(n // 64)
        y = np.frombuffer(bo.read(), np.float32)
    finally:
        bi.release()
        bo.release()
        prog.release()
    assert np.abs(y - x.astype(np.float64) ** (1 / 2.2)).max() * 255.0 < 0.5


@pytest.mark.gl
def test_riftd_render_scale_2_writes_a_display_resolution_png(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flat_scene_toml: str
) -> None:
    import json

    from PIL import Image

    from riftd.cli.main import main

    scene = tmp_path / "flat.toml"
    scene.write_text(flat_scene_toml)
    out = tmp_path / "half.png"
    argv = ["render", "--scene", str(scene), "--scale", "2", "--stats", "--out", str(out)]
    assert main(argv) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["scale"] == 2 and stats["rays"]["primary"] == 960 * 540
    assert Image.open(out).size == (1920, 1080)
    assert main([*argv[:-2], "--aov", "raydir", "--out", str(tmp_path / "a.npy")]) != 0
    assert "scale = 1" in capsys.readouterr().err
