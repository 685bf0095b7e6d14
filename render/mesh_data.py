"""What a mesh file loads into (``MeshData``), the error every loader raises (``MeshError``), and the
geometry helpers the loaders share.

A file is loaded completely or refused with ``MeshError`` (file, where, why): no partial mesh, no
NaN/Inf vertex (refused with its index).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]
Rgb = tuple[float, float, float]


class MeshError(ValueError):
    """A mesh file that cannot be used: ``path``, ``where`` (node/mesh/primitive, accessor or line) and why."""

    def __init__(self, path: str | Path, where: str, message: str):
        self.path = str(path)
        self.where = where
        super().__init__(f"{self.path}: {where}: {message}" if where else f"{self.path}: {message}")


@dataclass(frozen=True)
class MeshData:
    """One file's triangles after its own node transforms (the scene's transform is applied later).

    ``triangles`` float64 [N, 3, 3] (triangle, vertex, xyz); ``normals`` float64 [N, 3, 3] unit per-vertex
    normals; ``color_index`` int32 [N] into ``colors`` (linear rgb base colours, one per file material).
    ``textures`` (aligned with ``colors``): a linear rgb float32 [H, W, 3] base colour texture, or None;
    ``uvs`` float64 [N, 3, 2] texture coordinates (None: the file has none).
    """

    path: str
    triangles: F64
    normals: F64
    color_index: NDArray[np.int32]
    colors: tuple[Rgb, ...]
    skipped: dict[str, int] = field(default_factory=dict)
    textures: tuple[NDArray[np.float32] | None, ...] = ()
    uvs: F64 | None = None

    @property
    def degenerate(self) -> int:
        """Zero-area triangles (kept: the intersection test never reports a hit on them)."""
        e1 = self.triangles[:, 1] - self.triangles[:, 0]
        e2 = self.triangles[:, 2] - self.triangles[:, 0]
        return int(np.count_nonzero(np.linalg.norm(np.cross(e1, e2), axis=1) == 0.0))

    def transformed(self, matrix: ArrayLike) -> MeshData:
        """The same mesh under a 4x4 affine transform (normals by the inverse transpose)."""
        return apply_transform(self, np.asarray(matrix, dtype=np.float64))


def face_normals(tris: F64) -> F64:
    """Unit face normals [N, 3] of triangles [N, 3, 3]; (0, 0, 0) for zero-area ones (no direction to give)."""
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    out: F64 = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
    return out


def unit_or(v: F64, fallback: F64) -> F64:
    """``v`` [..., 3] normalised, ``fallback`` (broadcast) where it has no length or is not finite."""
    length = np.linalg.norm(v, axis=-1, keepdims=True)
    ok = np.isfinite(length) & (length > 1e-30)
    out: F64 = np.where(ok, v / np.where(ok, length, 1.0), fallback)
    return out


def apply_transform(mesh: MeshData, m: F64) -> MeshData:
    """``mesh`` under the 4x4 affine ``m``; MeshError for a singular one."""
    lin, t = m[:3, :3], m[:3, 3]
    tris = mesh.triangles @ lin.T + t
    det = float(np.linalg.det(lin))
    if not math.isfinite(det) or abs(det) < 1e-300:
        raise MeshError(mesh.path, "transform", "is singular (a zero scale flattens the mesh)")
    nrm = unit_or(mesh.normals @ np.linalg.inv(lin), face_normals(tris)[:, None, :])
    return MeshData(
        mesh.path, tris, nrm, mesh.color_index, mesh.colors, dict(mesh.skipped), mesh.textures, mesh.uvs
    )


def check_finite(path: Path, where: str, what: str, a: F64) -> None:
    """MeshError naming the first row of ``a`` [N, k] with a NaN or Inf."""
    bad = ~np.isfinite(a).all(axis=-1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise MeshError(path, where, f"{what} {i} is not finite ({a[i].tolist()}); {int(bad.sum())} in all")


def finish(
    path: Path,
    tris: F64,
    nrm: F64 | None,
    color_index: ArrayLike,
    colors: Iterable[Rgb],
    skipped: Mapping[str, int],
    textures: tuple[NDArray[np.float32] | None, ...] = (),
    uvs: F64 | None = None,
) -> MeshData:
    """The loaded mesh: face normals where the file gives none (or a zero one), the skipped counts that
    are not zero, textures and coordinates only when some material has a texture."""
    fn = face_normals(tris)[:, None, :].repeat(3, axis=1)
    normals = fn if nrm is None else unit_or(nrm, fn)
    textured = any(t is not None for t in textures)
    return MeshData(
        str(path),
        tris,
        normals,
        np.asarray(color_index, np.int32),
        tuple(colors),
        {k: v for k, v in skipped.items() if v},
        tuple(textures) if textured else (),
        uvs if textured else None,
    )


def srgb_to_linear(rgb8: NDArray[np.uint8]) -> NDArray[np.float32]:
    """8-bit sRGB to linear float32 (IEC 61966-2-1 transfer function)."""
    c = rgb8.astype(np.float32) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)
