"""Meshes made in code: the scalable test sphere, boxes, lathes and knots, the bundled furniture model
(configs/scenes/models/furniture.glb), and a glTF 2.0 binary writer for triangle soups.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from io import BytesIO
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from PIL import Image
from riftd.render import gltf_file
from riftd.render.mesh_data import F64, MeshData, Rgb, finish

from riftd.core.contracts import JsonObject


def generated_mesh(n_triangles: int, radius: float = 1.0, bumps: float = 0.15, seed: int = 0) -> MeshData:
    """A closed bumpy sphere of about ``n_triangles`` triangles (a latitude/longitude grid, 2 per quad).

    The benchmark's and the tests' scalable mesh: no file needed, deterministic for a seed.
    """
    rows = max(2, round(math.sqrt(n_triangles / 4)))
    cols = max(3, round(n_triangles / (2 * rows)))
    rng = np.random.default_rng(seed)
    k = rng.integers(2, 9, size=(3, 2))
    th = np.linspace(0.0, math.pi, rows + 1)[:, None]
    ph = np.linspace(0.0, 2 * math.pi, cols + 1)[None, :]
    r = radius * (
        1.0
        + bumps * (np.sin(k[0, 0] * th) * np.cos(k[0, 1] * ph) + 0.5 * np.sin(k[1, 0] * th + k[1, 1] * ph))
    )
    p = np.stack([r * np.sin(th) * np.cos(ph), r * np.cos(th), r * np.sin(th) * np.sin(ph)], axis=-1)
    a, b = p[:-1, :-1], p[:-1, 1:]
    c, d = p[1:, :-1], p[1:, 1:]
    tris = np.concatenate(
        [np.stack([a, c, b], -2).reshape(-1, 3, 3), np.stack([b, c, d], -2).reshape(-1, 3, 3)]
    )
    return finish(
        Path(f"<generated {len(tris)} triangles>"),
        tris,
        None,
        np.zeros(len(tris), np.int32),
        [(0.8, 0.8, 0.8)],
        {},
    )


#: A part of a written model: (name, triangles float [N, 3, 3], linear base colour).
Part = tuple[str, F64, Rgb]
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963  # glTF 2.0 spec 3.6.1.1 bufferView.target
_FLOAT, _UNSIGNED_INT = 5126, 5125


class _GlbBuilder:
    """The JSON document and binary chunk of a .glb under construction (buffer 0 is the chunk)."""

    def __init__(self, n_parts: int) -> None:
        self.blob = bytearray()
        self.views: list[JsonObject] = []
        self.accessors: list[JsonObject] = []
        self.images: list[JsonObject] = []
        self.textures: list[JsonObject] = []
        self.n_parts = n_parts

    def view(self, data: bytes, target: int | None) -> int:
        """A bufferView of ``data``, 4-byte aligned in the chunk."""
        while len(self.blob) % 4:
            self.blob.append(0)
        v: JsonObject = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": len(data)}
        if target is not None:
            v["target"] = target
        self.views.append(v)
        self.blob.extend(data)
        return len(self.views) - 1

    def accessor(
        self, array: NDArray[np.float32] | NDArray[np.uint32], target: int, kind: str, ctype: int
    ) -> int:
        acc: JsonObject = {
            "bufferView": self.view(np.ascontiguousarray(array).tobytes(), target),
            "componentType": ctype,
            "count": len(array),
            "type": kind,
        }
        if kind == "VEC3":  # positions: the spec requires their bounds
            acc["min"] = array.min(axis=0).tolist()
            acc["max"] = array.max(axis=0).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def texture(self, image: NDArray[np.uint8]) -> int:
        """A base colour texture from an sRGB uint8 image [H, W, 3], stored as PNG."""
        png = BytesIO()
        Image.fromarray(np.asarray(image, np.uint8)).save(png, format="PNG")
        self.images.append({"bufferView": self.view(png.getvalue(), None), "mimeType": "image/png"})
        self.textures.append({"source": len(self.images) - 1})
        return len(self.textures) - 1

    def document(self, meshes: list[JsonObject], materials: list[JsonObject]) -> JsonObject:
        doc: JsonObject = {
            "asset": {"version": "2.0", "generator": "riftd.render.meshes"},
            "scene": 0,
            "scenes": [{"nodes": list(range(self.n_parts))}],
            "nodes": [{"name": m["name"], "mesh": i} for i, m in enumerate(meshes)],
            "meshes": meshes,
            "materials": materials,
            "accessors": self.accessors,
            "bufferViews": self.views,
            "buffers": [{"byteLength": len(self.blob)}],
        }
        if self.images:
            doc["images"], doc["textures"] = self.images, self.textures
        return doc


def write_glb(
    path: str | Path,
    parts: Sequence[tuple[str, ArrayLike, Rgb]],
    textures: dict[int, tuple[ArrayLike, NDArray[np.uint8]]] | None = None,
) -> None:
    """Write triangle soups ``(name, triangles [N, 3, 3], base colour)`` as one glTF 2.0 binary file.

    Each part becomes a mesh with one indexed primitive (shared vertices merged) and its own material.
    ``textures``: part index -> (uvs [N, 3, 2], sRGB uint8 image [H, W, 3]) for a base colour texture.
    """
    glb = _GlbBuilder(len(parts))
    meshes: list[JsonObject] = []
    materials: list[JsonObject] = []
    for i, (name, tris, color) in enumerate(parts):
        tex = (textures or {}).get(i)
        flat = np.asarray(tris, np.float32).reshape(-1, 3)
        if tex is not None:
            flat = np.concatenate([flat, np.asarray(tex[0], np.float32).reshape(-1, 2)], axis=1)
        verts, inverse = np.unique(flat, axis=0, return_inverse=True)
        attrs: JsonObject = {
            "POSITION": glb.accessor(np.ascontiguousarray(verts[:, :3]), _ARRAY_BUFFER, "VEC3", _FLOAT)
        }
        ind = glb.accessor(
            inverse.reshape(-1).astype(np.uint32), _ELEMENT_ARRAY_BUFFER, "SCALAR", _UNSIGNED_INT
        )
        pbr: JsonObject = {"baseColorFactor": [*color, 1.0]}
        if tex is not None:
            attrs["TEXCOORD_0"] = glb.accessor(
                np.ascontiguousarray(verts[:, 3:]), _ARRAY_BUFFER, "VEC2", _FLOAT
            )
            pbr["baseColorTexture"] = {"index": glb.texture(tex[1])}
        materials.append({"name": name, "pbrMetallicRoughness": pbr})
        meshes.append({"name": name, "primitives": [{"attributes": attrs, "indices": ind, "material": i}]})
    gltf_file.write_glb(Path(path), glb.document(meshes, materials), bytes(glb.blob))


def _grid_tris(p: F64) -> F64:
    """Two triangles per cell of a [rows + 1, cols + 1, 3] point grid."""
    a, b, c, d = p[:-1, :-1], p[:-1, 1:], p[1:, :-1], p[1:, 1:]
    return np.concatenate(
        [np.stack([a, c, b], -2).reshape(-1, 3, 3), np.stack([b, c, d], -2).reshape(-1, 3, 3)]
    )


def box_triangles(lo: ArrayLike, hi: ArrayLike) -> F64:
    """The 12 triangles [12, 3, 3] of an axis-aligned box."""
    lo_a, hi_a = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    c = np.array([[(hi_a if (i >> k) & 1 else lo_a)[k] for k in range(3)] for i in range(8)])
    quads = [(0, 2, 6, 4), (1, 5, 7, 3), (0, 4, 5, 1), (2, 3, 7, 6), (0, 1, 3, 2), (4, 6, 7, 5)]
    return np.array([[c[q[0]], c[q[i]], c[q[i + 1]]] for q in quads for i in (1, 2)])


def lathe_triangles(profile: F64, segments: int, centre: ArrayLike) -> F64:
    """A surface of revolution about the vertical through ``centre``: ``profile`` [k, 2] of (radius, height)."""
    ph = np.linspace(0.0, 2 * math.pi, segments + 1)[None, :]
    r, y = profile[:, 0:1], profile[:, 1:2]
    p = np.stack([r * np.cos(ph), np.broadcast_to(y, (len(profile), segments + 1)), r * np.sin(ph)], -1)
    return _grid_tris(p) + np.asarray(centre, np.float64)


def torus_knot_triangles(
    p: int, q: int, size: float, tube: float, n_along: int, n_around: int, centre: ArrayLike
) -> F64:
    """A tube around the (p, q) torus knot (Frenet frame; the knot's curvature never vanishes)."""
    t = np.linspace(0.0, 2 * math.pi, n_along + 1)

    def curve(t: F64) -> F64:
        rr = 2.0 + np.cos(q * t)
        pts: F64 = size / 3.0 * np.stack([rr * np.cos(p * t), np.sin(q * t), rr * np.sin(p * t)], -1)
        return pts

    h = 1e-4
    c = curve(t)
    d1 = (curve(t + h) - curve(t - h)) / (2 * h)
    d2 = (curve(t + h) - 2 * c + curve(t - h)) / (h * h)
    tang = d1 / np.linalg.norm(d1, axis=1, keepdims=True)
    nrm = d2 - (d2 * tang).sum(1, keepdims=True) * tang
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    bin_ = np.cross(tang, nrm)
    a = np.linspace(0.0, 2 * math.pi, n_around + 1)[None, :, None]
    pts = c[:, None, :] + tube * (np.cos(a) * nrm[:, None, :] + np.sin(a) * bin_[:, None, :])
    return _grid_tris(pts) + np.asarray(centre, np.float64)


def furniture_parts() -> list[Part]:
    """The bundled mesh scene's model (configs/scenes/models/furniture.glb): a table with a vase, two
    chairs, a torus knot on a plinth and a bumpy sculpture. Metres, y up, the viewer at the origin."""
    parts: list[Part] = []
    wood = (0.55, 0.36, 0.2)
    top = box_triangles((-0.7, 0.72, -2.5), (0.7, 0.77, -1.6))
    legs = [
        box_triangles((x - 0.03, 0.0, z - 0.03), (x + 0.03, 0.72, z + 0.03))
        for x in (-0.62, 0.62)
        for z in (-2.42, -1.68)
    ]
    parts.append(("table", np.concatenate([top, *legs]), wood))
    for name, x, facing in (("chair left", -1.15, 1.0), ("chair right", 1.15, -1.0)):
        seat = box_triangles((x - 0.22, 0.44, -2.27), (x + 0.22, 0.48, -1.83))
        bx = x - facing * 0.2
        back = box_triangles((bx - 0.02, 0.48, -2.27), (bx + 0.02, 0.95, -1.83))
        chair_legs = [
            box_triangles((x + dx - 0.02, 0.0, z - 0.02), (x + dx + 0.02, 0.44, z + 0.02))
            for dx in (-0.19, 0.19)
            for z in (-2.24, -1.86)
        ]
        parts.append((name, np.concatenate([seat, back, *chair_legs]), (0.3, 0.32, 0.4)))
    yy = np.linspace(0.0, 1.0, 48)
    radius = 0.06 + 0.05 * np.sin(math.pi * yy * 1.3) ** 2 - 0.025 * yy
    profile = np.stack([np.r_[0.0, radius, 0.0], np.r_[0.0, 0.3 * yy, 0.3]], 1)
    parts.append(("vase", lathe_triangles(profile, 96, (0.25, 0.77, -2.05)), (0.15, 0.45, 0.7)))
    parts.append(("plinth", box_triangles((-2.2, 0.0, -3.2), (-1.6, 0.8, -2.6)), (0.8, 0.78, 0.74)))
    parts.append(
        ("knot", torus_knot_triangles(2, 3, 0.45, 0.06, 600, 24, (-1.9, 1.2, -2.9)), (0.85, 0.6, 0.15))
    )
    blob = generated_mesh(20000, radius=0.35, bumps=0.12, seed=3).triangles + np.array([1.8, 0.42, -2.9])
    parts.append(("sculpture", blob, (0.7, 0.25, 0.25)))
    return parts
