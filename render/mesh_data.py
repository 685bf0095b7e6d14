"""What a mesh file loads into (``MeshData``), the error every loader raises (``MeshError``), and the
geometry helpers the loaders share.

A file is loaded completely or refused with ``MeshError`` (file, where, why): no partial mesh, no
NaN/Inf vertex (refused with its index). Every file a model pulls in (the model, its buffers, images and
``.mtl`` files) is read through one ``MeshBudget``: the safe-file rule of ``riftd.core.paths`` (a regular
file, opened without following a link and without blocking, checked on the descriptor, size-capped),
side files only inside the model's folder, and one scene's bytes and triangles bounded (``MeshLimits``).
"""

from __future__ import annotations

import errno
import math
import os
import urllib.parse
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np
from numpy.typing import ArrayLike, NDArray

from riftd.core import paths

F64 = NDArray[np.float64]
Rgb = tuple[float, float, float]


class MeshError(ValueError):
    """A mesh file that cannot be used: ``path``, ``where`` (node/mesh/primitive, accessor or line) and why."""

    def __init__(self, path: str | Path, where: str, message: str):
        self.path = str(path)
        self.where = where
        super().__init__(f"{self.path}: {where}: {message}" if where else f"{self.path}: {message}")


#: The largest finite float32: a coordinate beyond it becomes inf on the way to the GPU.
FLOAT32_MAX = float(np.finfo(np.float32).max)
SKIP_DEGENERATE = "zero-area triangles (dropped: never hit)"


@dataclass(frozen=True)
class MeshLimits:
    """What one scene's meshes may cost, checked before anything is allocated. The defaults keep a
    scene, its float64 copies and its BVH within a few GiB (about 1 KiB per triangle at the peak of a
    load and build): twice the largest size ``riftd bench bvh`` generates."""

    max_triangles: int = 2_000_000  # per scene, after zero-area triangles are dropped
    max_bytes: int = 256 << 20  # per scene: every mesh file, buffer, image and .mtl read
    max_depth: int = 64  # glTF node nesting
    max_instances: int = 10_000  # glTF mesh placements (node graph walks)
    #: Where a caller sets the triangle and byte bounds (a config key), named in the error so the
    #: user knows what to raise; "" when the bound is this class's default and nothing sets it.
    triangles_setting: str = ""
    bytes_setting: str = ""

    def named(self, what: str, setting: str) -> str:
        """``what`` followed by the setting that sets it, when there is one."""
        return f"{what}, set by {setting}" if setting else what


class MeshBudget:
    """One scene's reads and triangles against its ``MeshLimits``; the loaders read every file through
    ``read`` and report every primitive through ``take_triangles`` before they allocate for it."""

    def __init__(self, limits: MeshLimits | None = None):
        self.limits = limits or MeshLimits()
        self.bytes_read = 0
        self.triangles = 0
        self.files = 0

    def read(self, path: Path, where_path: Path, where: str, what: str) -> bytes:
        """The bytes of ``path`` under the safe-file rule and what is left of the byte budget; a
        MeshError about ``where_path`` / ``where`` otherwise."""
        left = self.limits.max_bytes - self.bytes_read
        try:
            data = paths.read_regular_file(path, max(left, 0), what)
        except paths.UnsafePathError as exc:
            if exc.errno == errno.ENOENT:
                msg = "no such mesh file" if path == where_path else f"cannot read {what} no such file {path}"
            else:
                msg = f"cannot read {exc.strerror or exc}"
            if "over the limit" in msg or "grew past" in msg:
                lim = self.limits
                total = f"{lim.max_bytes} bytes ({lim.max_bytes / (1 << 20):g} MiB) of mesh files"
                msg += f" (what is left of the scene's {lim.named(total, lim.bytes_setting)})"
            raise MeshError(where_path, where, msg) from None
        self.bytes_read += len(data)
        self.files += 1
        return data

    def take_triangles(self, n: int, path: Path, where: str) -> None:
        """Count ``n`` triangles against the scene's bound (MeshError past it, before they exist)."""
        if n < 0 or self.triangles + n > self.limits.max_triangles:
            raise MeshError(
                path,
                where,
                f"{n} more triangles would take the scene past its bound of "
                f"{self.limits.named(str(self.limits.max_triangles), self.limits.triangles_setting)} "
                f"({self.triangles} so far); simplify the model or raise the bound",
            )
        self.triangles += n


def side_file(model: Path, uri: str, where: str) -> Path:
    """The file a model names (a glTF ``uri``, an OBJ ``mtllib``): a relative path inside the model's
    folder. An absolute path, a scheme (``file:``, ``http:``; ``data:`` is decoded by the caller), a
    path that climbs out of the folder (``..``, or a link on the way) is refused with MeshError."""
    if "\x00" in uri:
        raise MeshError(model, where, f"refusing {uri!r}: it holds a NUL byte")
    scheme = urllib.parse.urlsplit(uri).scheme
    if scheme:
        raise MeshError(
            model, where, f"refusing {uri!r}: scheme {scheme}: (only data: URIs and relative paths are read)"
        )
    rel = urllib.parse.unquote(uri)
    if PurePosixPath(rel).is_absolute() or rel.startswith("~"):
        raise MeshError(model, where, f"refusing {uri!r}: an absolute path (give it relative to the model)")
    norm = os.path.normpath(rel)
    if norm == ".." or norm.startswith("../"):
        raise MeshError(model, where, f"refusing {uri!r}: it leaves the model's folder")
    folder = model.parent
    file = folder / norm
    real_folder, real_file = os.path.realpath(folder), os.path.realpath(file)
    if os.path.commonpath([real_folder, real_file]) != real_folder:
        raise MeshError(model, where, f"refusing {uri!r}: a link takes it out of the model's folder")
    return file


def check_range(path: str | Path, where: str, what: str, a: F64) -> None:
    """MeshError naming the first row of ``a`` [N, k] beyond the float32 range (or not finite)."""
    bad = ~(np.abs(a) <= FLOAT32_MAX).all(axis=-1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise MeshError(
            path,
            where,
            f"{what} {i} ({a[i].tolist()}) is beyond the float32 range (+-{FLOAT32_MAX:.4g}); "
            f"{int(bad.sum())} in all",
        )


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
    instances: int = 1  # placements of the file's meshes (glTF nodes that name a mesh)

    @property
    def degenerate(self) -> int:
        """Zero-area triangles left (a loaded file has none: ``finish`` drops them; a transform that
        flattens a sliver in float64 can make one)."""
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
    check_range(mesh.path, "transform", "vertex (after the transform)", tris.reshape(-1, 3))
    nrm = unit_or(mesh.normals @ np.linalg.inv(lin), face_normals(tris)[:, None, :])
    return MeshData(
        mesh.path,
        tris,
        nrm,
        mesh.color_index,
        mesh.colors,
        dict(mesh.skipped),
        mesh.textures,
        mesh.uvs,
        mesh.instances,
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
    instances: int = 1,
) -> MeshData:
    """The loaded mesh: zero-area triangles dropped (counted in ``skipped``: no ray ever hits one),
    face normals where the file gives none (or a zero one), the skipped counts that are not zero,
    textures and coordinates only when some material has a texture."""
    check_range(path, "", "vertex", tris.reshape(-1, 3))
    area2 = np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    keep = area2 > 0.0
    skipped = dict(skipped)
    cidx = np.asarray(color_index, np.int32)
    if not keep.all():
        skipped[SKIP_DEGENERATE] = skipped.get(SKIP_DEGENERATE, 0) + int(np.count_nonzero(~keep))
        tris, cidx = tris[keep], cidx[keep]
        nrm = None if nrm is None else nrm[keep]
        uvs = None if uvs is None else uvs[keep]
    if len(tris) == 0:
        raise MeshError(path, "", "has no triangles of non-zero area")
    fn = face_normals(tris)[:, None, :].repeat(3, axis=1)
    normals = fn if nrm is None else unit_or(nrm, fn)
    textured = any(t is not None for t in textures)
    return MeshData(
        str(path),
        tris,
        normals,
        cidx,
        tuple(colors),
        {k: v for k, v in skipped.items() if v},
        tuple(textures) if textured else (),
        uvs if textured else None,
        instances,
    )


def srgb_to_linear(rgb8: NDArray[np.uint8]) -> NDArray[np.float32]:
    """8-bit sRGB to linear float32 (IEC 61966-2-1 transfer function)."""
    c = rgb8.astype(np.float32) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)
