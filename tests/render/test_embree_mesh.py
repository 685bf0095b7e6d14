"""The GPU's own rays recast with Intel Embree (embreex), an independent ray tracer, against the same
triangles: hit/miss, hit distance and triangle index must agree.

The rays are the `origin` / `raydir` AOVs in world space (per pixel and channel), the triangles
`Scene.triangles()` (what `riftd scene export` writes), so both tracers see bit-identical float32 input.
Agreement targets: hit or miss on >= 99.99 % of traced rays; where both hit, distance within 1e-4
relative; the same triangle wherever Embree's hit is more than 1e-5 (barycentric) from an edge, unless
the GPU's triangle is hit at that very point too (a tie between coincident or touching triangles).
"""

from __future__ import annotations

import numpy as np
import pytest
from riftd.render.meshes import generated_mesh, write_glb
from riftd.render.scene import parse_scene

embree_scene = pytest.importorskip(
    "embreex.rtcore_scene", reason="embreex (Intel Embree bindings) not installed"
)
embree_mesh = pytest.importorskip(
    "embreex.mesh_construction", reason="embreex (Intel Embree bindings) not installed"
)

pytestmark = [pytest.mark.gl, pytest.mark.slow]


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))


def embree_cast(tris: np.ndarray, o: np.ndarray, d: np.ndarray) -> dict[str, np.ndarray]:
    scene = embree_scene.EmbreeScene()
    embree_mesh.TriangleMesh(scene, np.ascontiguousarray(tris, np.float32))
    return scene.run(np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32), output=1)


def _also_hits(tris: np.ndarray, o: np.ndarray, d: np.ndarray, t: np.ndarray) -> np.ndarray:
    """float64: whether each ray meets its triangle (margin 1e-5) at distance t (within 1e-5 relative).

    Where the two tracers name different triangles, this tells a tie (coincident or touching triangles
    both hit at the same point) from a wrong answer.
    """
    tris = tris.astype(np.float64)
    o, d = o.astype(np.float64), d.astype(np.float64)
    e1, e2 = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    p = np.cross(d, e2)
    det = (e1 * p).sum(1)
    ok = np.abs(det) > 1e-30
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o - tris[:, 0]
    u = (s * p).sum(1) * inv
    q = np.cross(s, e1)
    v = (d * q).sum(1) * inv
    tt = (e2 * q).sum(1) * inv
    inside = (u > -1e-5) & (v > -1e-5) & (u + v < 1 + 1e-5)
    return ok & inside & (np.abs(tt - t) <= 1e-5 * np.abs(t))


def compare(scene, aov, channels=(0, 1, 2)) -> dict[str, float]:
    """Agreement figures between the GPU AOVs and Embree over every traced ray of ``channels``."""
    ch = list(channels)
    o = aov["origin"][:, :, ch].reshape(-1, 3)
    traced = ~np.isnan(o[:, 0])
    o = o[traced]
    d = aov["raydir"][:, :, ch].reshape(-1, 3)[traced]
    prim = aov["prim"][:, :, ch].reshape(-1)[traced]
    depth = aov["depth"][:, :, ch].reshape(-1)[traced]
    tris = scene.triangles()
    e = embree_cast(tris, o, d)
    g_hit, e_hit = prim >= 0, e["primID"] >= 0
    both = g_hit & e_hit
    rel = np.abs(depth[both] - e["tfar"][both]) / e["tfar"][both]
    u, v = e["u"][both], e["v"][both]
    clear = np.minimum(np.minimum(u, v), 1.0 - u - v) > 1e-5
    same = prim[both] == e["primID"][both]
    differ = np.flatnonzero(~same)
    ob, db, tb, pb = o[both][differ], d[both][differ], e["tfar"][both][differ], prim[both][differ]
    tie = np.zeros(len(same), bool)
    tie[differ] = _also_hits(tris[pb], ob, db, tb)
    return {
        "ties": float(tie.sum()),
        "rays": float(traced.sum()),
        "hits": float(both.sum()),
        "agree": float((g_hit == e_hit).mean()),
        "depth_ok": float((rel <= 1e-4).mean()),
        "depth_ok_same": float((rel[same] <= 1e-4).mean()),
        "prim_clear_equal": float((same | tie)[clear].mean()),
    }


def _render_aovs(gl_ctx, hmd, scene, **settings):
    from riftd.render.raycaster import Raycaster, RenderSettings

    rc = Raycaster(gl_ctx, hmd, scene, RenderSettings(**settings))
    try:
        return rc.aovs(("origin", "raydir", "depth", "prim"), frame="world")
    finally:
        rc.release()


def _assert_agrees(stats, min_hits):
    assert stats["hits"] >= min_hits, stats
    assert stats["agree"] >= 0.9999, stats
    assert stats["depth_ok"] >= 0.9999 and stats["depth_ok_same"] == 1.0, stats
    assert stats["prim_clear_equal"] == 1.0, stats


def test_bundled_mesh_scene_agrees_with_embree(repo_root, gl_ctx, hmd, tmp_path):
    """The bundled furniture (58k triangles) from the mesh_room viewpoint, every pixel, chroma rgb.

    The room's analytic walls and floor are left out: Embree sees triangles only.
    """
    model = repo_root / "configs/scenes/models/furniture.glb"
    text = f'viewer = [0.0, 1.3, 0.0]\n[materials.m]\ntype = "flat"\ncolor = [1, 1, 1]\n[[mesh]]\nfile = "{model}"\nmaterial = "m"\n'
    scene = parse_scene(text, tmp_path / "s.toml")
    aov = _render_aovs(gl_ctx, hmd, scene, chroma="rgb")
    _assert_agrees(compare(scene, aov), min_hits=500_000)


@pytest.mark.parametrize(
    ("label", "scale", "offset", "viewer"),
    [
        ("100k triangles", 1.0, (0.0, 0.0, -2.5), (0.0, 0.0, 0.0)),
        ("camera inside", 2.0, (0.0, 0.0, 0.0), (0.1, 0.2, 0.0)),
        # float32 spacing is 0.0625 here: a 100 m mesh keeps its triangles metres wide
        ("1e6 m from the origin", 100.0, (9.9e5, 9.9e5, 9.9e5 - 250.0), (9.9e5, 9.9e5, 9.9e5)),
        ("1e-6 m across", 1e-6, (0.0, 0.0, -2.5e-6), (0.0, 0.0, 0.0)),
    ],
)
def test_generated_mesh_agrees_with_embree(gl_ctx, hmd, tmp_path, label, scale, offset, viewer):
    tris = generated_mesh(100_000, radius=1.0, bumps=0.2, seed=7).triangles * scale + np.array(offset)
    write_glb(tmp_path / "g.glb", [("g", tris, (1.0, 1.0, 1.0))])
    text = f'viewer = {list(viewer)}\n[materials.m]\ntype = "flat"\ncolor = [1, 1, 1]\n[[mesh]]\nfile = "g.glb"\nmaterial = "m"\n'
    scene = parse_scene(text, tmp_path / "s.toml")
    aov = _render_aovs(gl_ctx, hmd, scene, ipd_m=0.0)  # chroma off: the three channels hold one ray
    stats = compare(scene, aov, channels=(1,))
    _assert_agrees(stats, min_hits=200_000)
