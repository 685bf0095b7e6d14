"""Wavefront OBJ meshes into ``MeshData``: a line format, parsed here so every error names its line.

Faces are fanned into triangles; ``Kd`` of the materials in the ``mtllib`` files gives each ``usemtl``
its base colour. The model and its ``.mtl`` files are read through the scene's ``MeshBudget`` (the
safe-file rule; an ``mtllib`` only inside the model's folder). Texture coordinates are checked but not
kept; what is not drawn is counted in ``MeshData.skipped``: point and line elements, per-vertex colours
(the ``v x y z r g b`` extension), ``.mtl`` texture maps (``map_Kd`` and the other ``map_`` statements)
and ``mtllib`` files that are missing.
"""

from __future__ import annotations

import math
from array import array
from pathlib import Path

import numpy as np
from riftd.render.mesh_data import (
    FLOAT32_MAX,
    MeshBudget,
    MeshData,
    MeshError,
    Rgb,
    face_normals,
    finish,
    side_file,
)

SKIP_MTL = "missing .mtl files"
SKIP_COLOR = "per-vertex colours (v x y z r g b)"
SKIP_MAP = "texture maps in .mtl files (map_Kd, ...)"
SKIP_ELEMENTS = "point/line elements"


def _count(skipped: dict[str, int], what: str) -> None:
    skipped[what] = skipped.get(what, 0) + 1


def _obj_index(token: str, count: int, path: Path, line: int, what: str) -> int:
    try:
        i = int(token)
    except ValueError:
        raise MeshError(path, f"line {line}", f"{what} index {token!r} is not an integer") from None
    j = i - 1 if i > 0 else count + i  # OBJ: 1-based, negative counts back from the last one
    if i == 0 or not 0 <= j < count:
        raise MeshError(path, f"line {line}", f"{what} index {i} is outside the {count} defined so far")
    return j


def _read_mtl(
    model: Path, name: str, line: int, budget: MeshBudget, skipped: dict[str, int]
) -> dict[str, Rgb]:
    colors: dict[str, Rgb] = {}
    path = side_file(model, name, f"line {line}: mtllib")
    if not path.exists():
        _count(skipped, SKIP_MTL)
        return colors
    text = budget.read(path, model, f"line {line}: mtllib", "mtl file").decode("utf-8", errors="replace")
    current = None
    for n, raw in enumerate(text.splitlines(), 1):
        parts = raw.split()
        if not parts:
            continue
        if parts[0] == "newmtl" and len(parts) > 1:
            current = parts[1]
            colors[current] = (1.0, 1.0, 1.0)
        elif parts[0].startswith("map_"):
            _count(skipped, SKIP_MAP)
        elif parts[0] == "Kd" and current is not None:
            try:
                kd = tuple(float(v) for v in parts[1:4])
            except ValueError:
                raise MeshError(path, f"line {n}", f"Kd must be 3 numbers, got {raw.strip()!r}") from None
            if len(kd) != 3 or not all(math.isfinite(v) and 0 <= v <= 1 for v in kd):
                raise MeshError(path, f"line {n}", f"Kd must be 3 numbers in [0, 1], got {raw.strip()!r}")
            colors[current] = (kd[0], kd[1], kd[2])
    return colors


def _xyz(tag: str, parts: list[str], raw: str, path: Path, n: int, count: int) -> tuple[float, ...]:
    """The three coordinates of a ``v`` / ``vn`` line, finite and within float32."""
    try:
        xyz = tuple(float(v) for v in parts[1:4])
    except ValueError:
        raise MeshError(path, f"line {n}", f"{tag} must be numbers, got {raw.strip()!r}") from None
    if len(xyz) != 3:
        raise MeshError(path, f"line {n}", f"{tag} needs 3 coordinates, got {len(xyz)}")
    what = "vertex" if tag == "v" else "normal"
    if not all(math.isfinite(v) for v in xyz):
        raise MeshError(path, f"line {n}", f"{what} {count} is not finite ({list(xyz)})")
    if not all(abs(v) <= FLOAT32_MAX for v in xyz):
        raise MeshError(
            path,
            f"line {n}",
            f"{what} {count} ({list(xyz)}) is beyond the float32 range (+-{FLOAT32_MAX:.4g})",
        )
    return xyz


def read_obj_mesh(path: Path, budget: MeshBudget | None = None) -> MeshData:
    """Load an .obj file (and its .mtl colours) completely or raise MeshError; every file it reads and
    every triangle it makes counts against ``budget`` (one scene's)."""
    budget = budget or MeshBudget()
    try:
        text = budget.read(path, path, "", "mesh file").decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MeshError(path, "", f"cannot read: {exc}") from None
    max_vertices = 3 * budget.limits.max_triangles
    verts, normals = array("d"), array("d")  # flat xyz: 24 bytes a vertex, not a tuple's 100
    n_tex = 0
    faces, face_nrm = array("q"), array("q")  # 3 a triangle; normals -1: none given
    face_col = array("i")
    mtl: dict[str, Rgb] = {}
    skipped: dict[str, int] = {}
    colors: list[Rgb] = [(1.0, 1.0, 1.0)]
    color_of: dict[str, int] = {}
    current = 0
    for n, raw in enumerate(text.splitlines(), 1):
        parts = raw.split("#", 1)[0].split()
        if not parts:
            continue
        tag = parts[0]
        if tag in ("v", "vn"):
            target = verts if tag == "v" else normals
            if len(target) // 3 >= max_vertices:
                bound = budget.limits.named("3 x the triangle bound", budget.limits.triangles_setting)
                raise MeshError(path, f"line {n}", f"more than {max_vertices} {tag} lines ({bound})")
            target.extend(_xyz(tag, parts, raw, path, n, len(target) // 3))
            if tag == "v" and len(parts) >= 7:
                _count(skipped, SKIP_COLOR)
        elif tag == "vt":
            n_tex += 1
        elif tag == "f":
            if len(parts) < 4:
                raise MeshError(path, f"line {n}", f"a face needs at least 3 vertices, got {len(parts) - 1}")
            budget.take_triangles(len(parts) - 3, path, f"line {n}")
            vi, ni = [], []
            for tok in parts[1:]:
                fields = tok.split("/")
                vi.append(_obj_index(fields[0], len(verts) // 3, path, n, "vertex"))
                if len(fields) > 1 and fields[1]:
                    _obj_index(fields[1], n_tex, path, n, "texture coordinate")
                has_n = len(fields) > 2 and fields[2]
                ni.append(_obj_index(fields[2], len(normals) // 3, path, n, "normal") if has_n else -1)
            for k in range(1, len(vi) - 1):  # fan: exact for the convex polygons OBJ exporters write
                faces.extend((vi[0], vi[k], vi[k + 1]))
                face_nrm.extend((ni[0], ni[k], ni[k + 1]))
                face_col.append(current)
        elif tag == "mtllib" and len(parts) > 1:
            mtl.update(_read_mtl(path, " ".join(parts[1:]), n, budget, skipped))
        elif tag == "usemtl" and len(parts) > 1:
            name = parts[1]
            if name not in color_of:
                color_of[name] = len(colors)
                colors.append(mtl.get(name, (1.0, 1.0, 1.0)))
            current = color_of[name]
        elif tag in ("l", "p"):
            _count(skipped, SKIP_ELEMENTS)
    if not faces:
        raise MeshError(path, "", "has no faces")
    v = np.frombuffer(verts, dtype=np.float64).reshape(-1, 3)
    f = np.frombuffer(faces, dtype=np.int64).reshape(-1, 3)
    tris = v[f]
    nrm = None
    if normals:
        fn = face_normals(tris)[:, None, :].repeat(3, axis=1)
        fi = np.frombuffer(face_nrm, dtype=np.int64).reshape(-1, 3)
        vn = np.frombuffer(normals, dtype=np.float64).reshape(-1, 3)
        nrm = np.where((fi >= 0)[..., None], vn[np.maximum(fi, 0)], fn)
    return finish(path, tris, nrm, np.frombuffer(face_col, dtype=np.int32), colors, skipped)
