"""Meshes on the GPU: BVH against brute force, watertightness, extreme cases, the AOV/export contract.

Kept quick on llvmpipe: the AOV tests trace the DK2's optics on a half-resolution panel
(``Hmd.at_scale(2)``: each pixel the ray of every second display pixel per axis, a quarter of the
per-pixel work) with foveated sampling (~0.11 M of the 0.5 M rays), which is plenty for hit/miss
statistics; the full-frame comparisons against Embree are in test_embree_mesh.py.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import moderngl
import numpy as np
import pytest
from numpy.typing import NDArray
from riftd.render.meshes import MeshData, box_triangles, generated_mesh, write_glb
from riftd.render.optics import Hmd
from riftd.render.readback import AovArray
from riftd.render.scene import Scene, SceneMesh, parse_scene

pytestmark = pytest.mark.gl
FEW_RAYS: dict[str, Any] = {"mode": "foveated", "fovea_deg": 2.0, "falloff_deg": 2.0}
#: the AOV tests' panel (``Hmd.at_scale``) and sampling: about as many traced rays as FEW_RAYS on the display
AOV_SCALE = 2
AOV_RAYS: dict[str, Any] = {"mode": "foveated", "fovea_deg": 16.0, "falloff_deg": 5.0}
#: AOVs as float64 (ids and triangle indices exactly): one array type for the arithmetic below.
Aovs = dict[str, NDArray[np.float64]]


@pytest.fixture(autouse=True)
def _private_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))


def _scene(
    tmp_path: Path,
    parts: list[NDArray[np.float64]],
    viewer: tuple[float, ...] = (0.0, 0.0, 0.0),
    extra: str = "",
) -> Scene:
    """A flat-shaded scene: each part (triangles) as its own [[mesh]] file."""
    text = f'viewer = {list(viewer)}\n[materials.m]\ntype = "flat"\ncolor = [0.7, 0.7, 0.7]\n{extra}\n'
    for i, tris in enumerate(parts):
        write_glb(tmp_path / f"p{i}.glb", [(f"p{i}", np.asarray(tris), (0.5, 0.5, 0.5))])
        text += f'[[mesh]]\nfile = "p{i}.glb"\nmaterial = "m"\n'
    return parse_scene(text, tmp_path / "s.toml")


def _as_f64(aovs: dict[str, AovArray]) -> Aovs:
    return {k: v.astype(np.float64) for k, v in aovs.items()}


def _aovs(gl_ctx: moderngl.Context, hmd: Hmd, scene: Scene, **settings: str | float) -> Aovs:
    """The world-frame AOVs of ``scene`` with AOV_RAYS on ``hmd``'s half-resolution panel."""
    from riftd.render.raycaster import Raycaster
    from riftd.render.settings import RenderSettings

    rc = Raycaster(gl_ctx, hmd.at_scale(AOV_SCALE), scene, RenderSettings(**{**AOV_RAYS, **settings}))
    try:
        return _as_f64(rc.aovs(("origin", "raydir", "depth", "id", "prim"), frame="world"))
    finally:
        rc.release()


def _traced(a: Aovs) -> NDArray[np.bool_]:
    traced: NDArray[np.bool_] = ~np.isnan(a["origin"][..., 1, 0])  # the green ray (chroma off: the one ray)
    return traced


@pytest.mark.slow
def test_bvh_and_brute_force_agree_on_meshes_and_analytic_objects(
    tmp_path: Path, gl_ctx: moderngl.Context, hmd: Hmd
) -> None:
    rng = np.random.default_rng(4)
    boxes = [box_triangles(c - 0.2, c + 0.2) for c in rng.uniform((-2, -1.5, -6), (2, 1.5, -2), (3, 3))]
    spheres = "".join(
        f'[[spheres]]\ncenter = {list(c)}\nradius = 0.25\nmaterial = "m"\n'
        for c in rng.uniform((-2, -1.5, -6), (2, 1.5, -2), (20, 3)).round(3).tolist()
    )
    blob = generated_mesh(150, radius=0.6).triangles + np.array([0.3, 0.0, -3.5])
    sc = _scene(tmp_path, [*boxes, blob], extra=spheres)
    with_bvh = _aovs(gl_ctx, hmd, sc, bvh="on")
    without = _aovs(gl_ctx, hmd, sc, bvh="off")
    t = _traced(with_bvh)
    assert t.sum() > 100_000
    g, b = with_bvh["prim"][..., 1][t], without["prim"][..., 1][t]
    ids_g, ids_b = with_bvh["id"][..., 1][t], without["id"][..., 1][t]
    assert (
        (g >= 0).mean() > 0.05 and (ids_g >= 0).mean() > 0.2 and (ids_g < 20).any()
    )  # meshes and spheres seen
    assert (ids_g == ids_b).mean() > 0.9999 and (g == b).mean() > 0.9999
    both = (ids_g >= 0) & (ids_b >= 0)
    d_g, d_b = with_bvh["depth"][..., 1][t][both], without["depth"][..., 1][t][both]
    assert np.allclose(d_g, d_b, rtol=1e-6)


@pytest.mark.slow
def test_camera_inside_a_closed_mesh_every_ray_hits(
    tmp_path: Path, gl_ctx: moderngl.Context, hmd: Hmd
) -> None:
    """Watertight: rays leave through shared edges and vertices of a closed surface, none slips out."""
    sc = _scene(tmp_path, [generated_mesh(1000, radius=3.0, bumps=0.2).triangles], viewer=(0.0, 0.2, 0.1))
    a = _aovs(gl_ctx, hmd, sc)
    t = ~np.isnan(a["origin"][..., 0])
    assert t.sum() > 3 * 100_000
    assert (a["prim"][t] >= 0).all() and (a["depth"][t] > 0).all()


def test_one_triangle_degenerate_triangles_and_the_hit_point(
    tmp_path: Path, gl_ctx: moderngl.Context, hmd: Hmd
) -> None:
    one = np.array([[[-1.0, -1.0, -2.0], [1.0, -1.0, -2.0], [0.0, 1.0, -2.0]]])
    sliver = np.array([[[-3.0, -3.0, -1.5], [3.0, 3.0, -1.5], [0.0, 0.0, -1.5]]])  # zero area, in front of it
    point = np.array([[[0.1, 0.1, -1.0]] * 3])
    loaded = _scene(tmp_path, [np.concatenate([one, sliver, point])], viewer=(0.0, 0.0, 0.0))
    assert loaded.triangle_count == 1  # a file's zero-area triangles are dropped at load, and counted
    assert loaded.meshes[0].data.skipped == {"zero-area triangles (dropped: never hit)": 2}
    # The shader still meets zero-area triangles (a transform can flatten a sliver in float32): put
    # them back behind the loader, after the real one, and see that none is ever hit.
    m = loaded.meshes[0]
    tris = np.concatenate([m.data.triangles, sliver, point])
    data = MeshData(
        m.data.path,
        tris,
        np.broadcast_to([0.0, 0.0, 1.0], tris.shape).copy(),
        np.zeros(3, np.int32),
        m.data.colors,
    )
    mesh = SceneMesh(m.file, data, np.full(3, m.material[0], np.int32), np.full(3, -1, np.int32))
    sc = dataclasses.replace(loaded, meshes=(mesh,))
    a = _aovs(gl_ctx, hmd, sc, ipd_m=0.0)
    t = _traced(a)
    prim = a["prim"][..., 1][t]
    assert set(np.unique(prim).tolist()) == {-1, 0}  # only the real triangle is ever hit
    hit = prim == 0
    o, d, depth = a["origin"][..., 1, :][t][hit], a["raydir"][..., 1, :][t][hit], a["depth"][..., 1][t][hit]
    p = o + depth[:, None] * d
    assert hit.sum() > 1000 and np.allclose(p[:, 2], -2.0, atol=1e-5)
    assert np.allclose(a["id"][..., 1][t][hit], 0)  # the first (and only analytic-free) object id


@pytest.mark.parametrize(("scale", "offset"), [(1e-6, 0.0), (1.0, 9.9e5)])
def test_tiny_and_huge_coordinates(
    tmp_path: Path, gl_ctx: moderngl.Context, hmd: Hmd, scale: float, offset: float
) -> None:
    """A mesh 1e-6 units across right in front of the eye, or one ~1e6 units from the origin, is seen."""
    tris = generated_mesh(500, radius=1.0).triangles * scale + offset
    eye = np.array([offset, offset, offset + 3.0 * scale])
    sc = _scene(tmp_path, [tris], viewer=tuple(eye.tolist()))
    a = _aovs(gl_ctx, hmd, sc, ipd_m=0.0)
    t = _traced(a)
    hit = a["prim"][..., 1][t] >= 0
    assert 0.1 < hit.mean() < 0.9
    depth = a["depth"][..., 1][t][hit]
    assert (depth > 1.0 * scale).all() and (depth < 4.5 * scale).all()


@pytest.mark.slow
def test_cli_aov_npz_and_scene_export_recast(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`riftd render --aov ... --aov-frame world --out F.npz` + `riftd scene export`: o + t d is on the
    exported triangle that `prim` names, for every hit."""
    from riftd.cli.main import main

    _scene(tmp_path, [generated_mesh(300, radius=1.0).triangles + np.array([0.0, 0.0, -3.0])])
    scene = str(tmp_path / "s.toml")
    (tmp_path / "s.toml").write_text(
        'viewer = [0.0, 0.0, 0.0]\n[materials.m]\ntype = "flat"\ncolor = [1, 1, 1]\n[[mesh]]\nfile = "p0.glb"\n'
        'material = "m"\ntranslate = [0.1, 0.0, 0.0]\n'
    )
    out = tmp_path / "rays.npz"
    args = ["render", "--scene", scene, "--mode", "foveated", "--fovea", "2", "--falloff", "2"]
    assert main([*args, "--aov", "origin,raydir,depth,prim", "--aov-frame", "world", "--out", str(out)]) == 0
    assert main(["scene", "export", scene, "--out", str(tmp_path / "tris.npy")]) == 0
    a = np.load(out)
    tris = np.load(tmp_path / "tris.npy")
    assert set(a.files) == {"origin", "raydir", "depth", "prim"} and tris.dtype == np.float32
    assert a["origin"].shape == (1080, 1920, 3, 3) and a["prim"].shape == (1080, 1920, 3)
    assert a["prim"].dtype == np.int32 and (a["prim"] == -2).any()
    hit = a["prim"] >= 0
    assert hit.sum() > 10_000
    p = a["origin"][hit] + a["depth"][hit][:, None] * a["raydir"][hit]
    tri = tris[a["prim"][hit]].astype(np.float64)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert np.abs(((p - tri[:, 0]) * n).sum(1)).max() < 1e-4  # on the named triangle's plane
    assert main([*args, "--aov", "prim,depth", "--out", str(tmp_path / "x.npy")]) == 2
    assert ".npz for several AOVs" in capsys.readouterr().err
    assert main([*args, "--aov", "normals", "--out", str(tmp_path / "x.npz")]) == 2
    assert "unknown AOV 'normals'" in capsys.readouterr().err


@pytest.mark.slow
def test_bundled_mesh_scene_renders_in_every_mode(
    repo_root: Path, gl_ctx: moderngl.Context, hmd: Hmd
) -> None:
    """mesh_room in each mode (each with another chroma; conventional at a small density): an image
    with the furniture in it, and the GPU's ray counts as in any scene."""
    from riftd.render.raycaster import Raycaster
    from riftd.render.scene import load_scene
    from riftd.render.settings import RenderSettings

    sc = load_scene(repo_root / "configs/scenes/mesh_room.toml")
    rc = Raycaster(gl_ctx, hmd, sc, RenderSettings(**FEW_RAYS))
    try:
        cases: list[dict[str, Any]] = [
            {**FEW_RAYS, "chroma": "resample"},
            {**FEW_RAYS, "chroma": "rgb"},
            {"mode": "adaptive", "tiers": (5.0, 10.0), "chroma": "off"},
            {"mode": "conventional", "density": 0.25, "chroma": "rgb"},
        ]
        for settings in cases:
            rc.update_settings(RenderSettings(**settings))
            stats = rc.render()
            img = rc.read_image()
            assert stats.rays["primary"] > 100_000 and stats.rays["shadow"] > 0 and stats.holes == 0
            # the vase (blue, on the table, straight ahead in each eye) is there
            centre = img[590:690, 500:600].reshape(-1, 3).astype(int)
            assert ((centre[:, 2] - centre[:, 0]) > 60).sum() > 50, settings
    finally:
        rc.release()


def _quadrant_texture() -> NDArray[np.uint8]:
    """16 x 16 sRGB: top-left red, top-right green, bottom-left blue, bottom-right white."""
    img = np.zeros((16, 16, 3), np.uint8)
    img[:8, :8] = (255, 0, 0)
    img[:8, 8:] = (0, 255, 0)
    img[8:, :8] = (0, 0, 255)
    img[8:, 8:] = (255, 255, 255)
    return img


QUAD = np.array([[[-1, -1, -2], [1, -1, -2], [1, 1, -2]], [[-1, -1, -2], [1, 1, -2], [-1, 1, -2]]], float)
QUAD_UV = np.array([[[0, 1], [1, 1], [1, 0]], [[0, 1], [1, 0], [0, 0]]], float)  # glTF: v runs down


@pytest.mark.slow
def test_base_colour_texture_lands_where_its_uvs_say(
    tmp_path: Path, gl_ctx: moderngl.Context, hmd: Hmd
) -> None:
    from riftd.render.raycaster import Raycaster
    from riftd.render.settings import RenderSettings

    write_glb(
        tmp_path / "q.glb", [("quad", QUAD, (1.0, 1.0, 1.0))], textures={0: (QUAD_UV, _quadrant_texture())}
    )
    text = 'viewer = [0, 0, 0]\n[[mesh]]\nfile = "q.glb"\n[[lights]]\ntype = "directional"\ndirection = [0, 0, -1]\n'
    sc = parse_scene(text, tmp_path / "s.toml")
    assert "HAS_TEXTURES" in sc.features and len(sc.textures) == 1
    rc = Raycaster(gl_ctx, hmd.at_scale(AOV_SCALE), sc, RenderSettings(**AOV_RAYS, ipd_m=0.0))
    try:
        assert "sampler2DArray" in rc.source()
        a = _as_f64(rc.aovs(("origin", "raydir", "depth", "prim"), frame="world"))
        rc.render()
        img = rc.read_image().astype(int)
    finally:
        rc.release()
    hit = a["prim"][..., 1] >= 0
    p = a["origin"][..., 1, :] + a["depth"][..., 1, None] * a["raydir"][..., 1, :]
    inner = hit & (np.abs(np.abs(p[..., 0]) - 0.5) < 0.3) & (np.abs(np.abs(p[..., 1]) - 0.5) < 0.3)
    for sx, sy, dominant in ((-1, 1, "r"), (1, 1, "g"), (-1, -1, "b"), (1, -1, "w")):
        sel = inner & (np.sign(p[..., 0]) == sx) & (np.sign(p[..., 1]) == sy)
        px = img[sel]
        assert len(px) > 200
        if dominant == "w":
            assert (px.min(axis=1) > 150).mean() > 0.95
        else:
            c = "rgb".index(dominant)
            others = [k for k in range(3) if k != c]
            assert ((px[:, c] > 150) & (px[:, others].max(axis=1) < 60)).mean() > 0.95, dominant


def test_every_trace_variant_compiles_with_meshes_textures_and_bvh(
    tmp_path: Path, gl_ctx: moderngl.Context, hmd: Hmd
) -> None:
    """Compile only (no dispatch): the kernels `riftd bench render` uses (the 4x4-spp reference, rgb,
    sampled, SDK FOV, AOVs, the conventional eye buffers) all build for a textured mesh scene."""
    from riftd.render.gl_shaders import assemble
    from riftd.render.raycaster import Raycaster
    from riftd.render.settings import RenderSettings

    write_glb(
        tmp_path / "q.glb", [("quad", QUAD, (1.0, 1.0, 1.0))], textures={0: (QUAD_UV, _quadrant_texture())}
    )
    text = 'viewer = [0, 0, 0]\n[[mesh]]\nfile = "q.glb"\n[[lights]]\ntype = "point"\nposition = [0, 1, 0]\nshadows = true\n'
    sc = parse_scene(text, tmp_path / "s.toml")
    rc = Raycaster(gl_ctx, hmd, sc, RenderSettings(bvh="on"))
    try:
        base = rc.scene_defines()
        assert {"HAS_TRIANGLES", "HAS_TEXTURES", "HAS_BVH", "HAS_SHADOWS"} <= base.keys()
        variants: list[dict[str, object]] = [
            {"SPP_N": 4, "CHROMA_RGB": None, "DIRECT_OUT": None},
            {"SAMPLED": None, "FOV_SDK": None, "AOV": None, "AOV_WORLD": None},
        ]
        for extra in variants:
            gl_ctx.compute_shader(assemble("k_trace.glsl", {**base, **extra})).release()
        gl_ctx.compute_shader(assemble("k_rect.glsl", base)).release()
    finally:
        rc.release()
