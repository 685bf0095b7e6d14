"""The GPU's own rays recast with Intel Embree (embreex), an independent ray tracer, against the same
triangles: hit/miss, hit distance and triangle index must agree.

The rays are the `origin` / `raydir` AOVs in world space (per pixel and channel), the triangles
`Scene.triangles()` (what `riftd scene export` writes), so both tracers see bit-identical float32 input.
Agreement targets: hit or miss on >= 99.99 % of traced rays; where both hit, distance within 1e-4
relative; the same triangle wherever Embree's hit is more than 1e-5 (barycentric) from an edge, unless
the GPU's triangle is hit at that very point too (a tie between coincident or touching triangles).

The panel is the DK2's at half its resolution per axis (``Hmd.at_scale(2)``: the same optics, each
pixel the ray of every second display pixel), a quarter of the rays: the tracer's cost on llvmpipe.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import moderngl
import numpy as np
import pytest
from numpy.typing import NDArray
from riftd.render.meshes import generated_mesh, write_glb
from riftd.render.optics import Hmd
from riftd.render.readback import AovArray
from riftd.render.scene import Scene, parse_scene
from riftd.render.settings import RenderSettings

F32 = NDArray[np.float32]


embree_scene = pytest.importorskip(
    "embreex.rtcore_scene", reason="embreex (Intel Embree bindings) not installed"
)
embree_mesh = pytest.importorskip(
    "embreex.mesh_construction", reason="embreex (Intel Embree bindings) not installed"
)

pytestmark = [pytest.mark.gl, pytest.mark.slow]
#: rays per display ray: the panel at half resolution per axis (``Hmd.at_scale(2)``)
SCALE = 2


@pytest.fixture(scope="module")
def half_hmd(hmd: Hmd) -> Hmd:
    return hmd.at_scale(SCALE)


@pytest.fixture(autouse=True)
def _private_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))


def as_f32(a: AovArray) -> NDArray[np.float32]:
    assert a.dtype == np.float32
    return a.astype(np.float32, copy=False)


def as_i32(a: AovArray) -> NDArray[np.int32]:
    assert a.dtype == np.int32
    return a.astype(np.int32, copy=False)


class EmbreeHits(NamedTuple):
    """Embree's first hit per ray: the triangle (-1 on a miss), the distance and the barycentrics."""

    prim: NDArray[np.int32]
    tfar: F32
    u: F32
    v: F32


def embree_cast(tris: F32, o: F32, d: F32) -> EmbreeHits:
    """Embree's first hits of rays [n, 3] against triangles [N, 3, 3]: embreex has no type
    information, so it is reached only here."""
    scene = embree_scene.EmbreeScene()
    embree_mesh.TriangleMesh(scene, np.ascontiguousarray(tris, np.float32))
    out = scene.run(np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32), output=1)
    return EmbreeHits(
        np.asarray(out["primID"], np.int32),
        np.asarray(out["tfar"], np.float32),
        np.asarray(out["u"], np.float32),
        np.asarray(out["v"], np.float32),
    )


def _also_hits(tris: F32, o: F32, d: F32, t: NDArray[np.float32]) -> NDArray[np.bool_]:
    """float64: whether each ray meets its triangle (margin 1e-5) at distance t (within 1e-5 relative).

    Where the two tracers name different triangles, this tells a tie (coincident or touching triangles
    both hit at the same point) from a wrong answer.
    """
    tri = tris.astype(np.float64)
    o64, d64 = o.astype(np.float64), d.astype(np.float64)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d64, e2)
    det = (e1 * p).sum(1)
    ok = np.abs(det) > 1e-30
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o64 - tri[:, 0]
    u = (s * p).sum(1) * inv
    q = np.cross(s, e1)
    v = (d64 * q).sum(1) * inv
    tt = (e2 * q).sum(1) * inv
    inside = (u > -1e-5) & (v > -1e-5) & (u + v < 1 + 1e-5)
    hit: NDArray[np.bool_] = ok & inside & (np.abs(tt - t) <= 1e-5 * np.abs(t))
    return hit


def compare(
    scene: Scene, aov: dict[str, AovArray], channels: tuple[int, ...] = (0, 1, 2)
) -> dict[str, float]:
    """Agreement figures between the GPU AOVs and Embree over every traced ray of ``channels``."""
    ch = list(channels)
    o = as_f32(aov["origin"])[:, :, ch].reshape(-1, 3)
    traced = ~np.isnan(o[:, 0])
    o = o[traced]
    d = as_f32(aov["raydir"])[:, :, ch].reshape(-1, 3)[traced]
    prim = as_i32(aov["prim"])[:, :, ch].reshape(-1)[traced]
    depth = as_f32(aov["depth"])[:, :, ch].reshape(-1)[traced]
    tris = scene.triangles()
    e = embree_cast(tris, o, d)
    g_hit, e_hit = prim >= 0, e.prim >= 0
    both = g_hit & e_hit
    rel = np.abs(depth[both] - e.tfar[both]) / e.tfar[both]
    u, v = e.u[both], e.v[both]
    clear = np.minimum(np.minimum(u, v), 1.0 - u - v) > 1e-5
    same = prim[both] == e.prim[both]
    differ = np.flatnonzero(~same)
    ob, db, tb, pb = o[both][differ], d[both][differ], e.tfar[both][differ], prim[both][differ]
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


def _render_aovs(
    gl_ctx: moderngl.Context, hmd: Hmd, scene: Scene, settings: RenderSettings
) -> dict[str, AovArray]:
    from riftd.render.raycaster import Raycaster

    rc = Raycaster(gl_ctx, hmd, scene, settings)
    try:
        return rc.aovs(("origin", "raydir", "depth", "prim"), frame="world")
    finally:
        rc.release()


def _assert_agrees(stats: dict[str, float], min_hits: int) -> None:
    assert stats["hits"] >= min_hits, stats
    assert stats["agree"] >= 0.9999, stats
    assert stats["depth_ok"] >= 0.9999 and stats["depth_ok_same"] == 1.0, stats
    assert stats["prim_clear_equal"] == 1.0, stats


def test_bundled_mesh_scene_agrees_with_embree(
    repo_root: Path, gl_ctx: moderngl.Context, half_hmd: Hmd, tmp_path: Path
) -> None:
    """The bundled furniture (58k triangles) from the mesh_room viewpoint, every pixel, chroma rgb.

    The room's analytic walls and floor are left out: Embree sees triangles only.
    """
    model = repo_root / "configs/scenes/models/furniture.glb"
    text = f'viewer = [0.0, 1.3, 0.0]\n[materials.m]\ntype = "flat"\ncolor = [1, 1, 1]\n[[mesh]]\nfile = "{model}"\nmaterial = "m"\n'
    scene = parse_scene(text, tmp_path / "s.toml")
    aov = _render_aovs(gl_ctx, half_hmd, scene, RenderSettings(chroma="rgb"))
    _assert_agrees(compare(scene, aov), min_hits=500_000 // SCALE**2)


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
def test_generated_mesh_agrees_with_embree(
    gl_ctx: moderngl.Context,
    half_hmd: Hmd,
    tmp_path: Path,
    label: str,
    scale: float,
    offset: tuple[float, float, float],
    viewer: tuple[float, float, float],
) -> None:
    tris = generated_mesh(100_000, radius=1.0, bumps=0.2, seed=7).triangles * scale + np.array(offset)
    write_glb(tmp_path / "g.glb", [("g", tris, (1.0, 1.0, 1.0))])
    text = f'viewer = {list(viewer)}\n[materials.m]\ntype = "flat"\ncolor = [1, 1, 1]\n[[mesh]]\nfile = "g.glb"\nmaterial = "m"\n'
    scene = parse_scene(text, tmp_path / "s.toml")
    aov = _render_aovs(
        gl_ctx, half_hmd, scene, RenderSettings(ipd_m=0.0)
    )  # chroma off: the three channels hold one ray
    stats = compare(scene, aov, channels=(1,))
    _assert_agrees(stats, min_hits=200_000 // SCALE**2)
