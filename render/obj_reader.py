"""Wavefront OBJ meshes into ``MeshData``: a line format, parsed here so every error names its line.

Faces are fanned into triangles; ``Kd`` of the materials in the ``mtllib`` files gives each ``usemtl``
its base colour. Texture coordinates are checked but not kept; point and line elements are counted in
``MeshData.skipped``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from riftd.render.mesh_data import MeshData, MeshError, Rgb, face_normals, finish


def _obj_index(token: str, count: int, path: Path, line: int, what: str) -> int:
    try:
        i = int(token)
    except ValueError:
        raise MeshError(path, f"line {line}", f"{what} index {token!r} is not an integer") from None
    j = i - 1 if i > 0 else count + i  # OBJ: 1-based, negative counts back from the last one
    if i == 0 or not 0 <= j < count:
        raise MeshError(path, f"line {line}", f"{what} index {i} is outside the {count} defined so far")
    return j


def _read_mtl(path: Path, skipped: dict[str, int]) -> dict[str, Rgb]:
    colors: dict[str, Rgb] = {}
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        skipped["missing .mtl files"] = skipped.get("missing .mtl files", 0) + 1
        return colors
    name = None
    for n, raw in enumerate(text.splitlines(), 1):
        parts = raw.split()
        if not parts:
            continue
        if parts[0] == "newmtl" and len(parts) > 1:
            name = parts[1]
            colors[name] = (1.0, 1.0, 1.0)
        elif parts[0] == "Kd" and name is not None:
            try:
                kd = tuple(float(v) for v in parts[1:4])
            except ValueError:
                raise MeshError(path, f"line {n}", f"Kd must be 3 numbers, got {raw.strip()!r}") from None
            if len(kd) != 3 or not all(math.isfinite(v) and 0 <= v <= 1 for v in kd):
                raise MeshError(path, f"line {n}", f"Kd must be 3 numbers in [0, 1], got {raw.strip()!r}")
            colors[name] = (kd[0], kd[1], kd[2])
    return colors


def read_obj_mesh(path: Path) -> MeshData:
    """Load an .obj file (and its .mtl colours) completely or raise MeshError."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MeshError(path, "", f"cannot read: {exc}") from None
    verts: list[Rgb] = []
    normals: list[Rgb] = []
    n_tex = 0
    faces: list[tuple[int, int, int]] = []
    face_nrm: list[tuple[int, int, int]] = []  # -1: no normal given
    face_col: list[int] = []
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
            try:
                xyz = tuple(float(v) for v in parts[1:4])
            except ValueError:
                raise MeshError(path, f"line {n}", f"{tag} must be numbers, got {raw.strip()!r}") from None
            if len(xyz) != 3:
                raise MeshError(path, f"line {n}", f"{tag} needs 3 coordinates, got {len(xyz)}")
            if not all(math.isfinite(v) for v in xyz):
                what = "vertex" if tag == "v" else "normal"
                count = len(verts) if tag == "v" else len(normals)
                raise MeshError(path, f"line {n}", f"{what} {count} is not finite ({list(xyz)})")
            (verts if tag == "v" else normals).append((xyz[0], xyz[1], xyz[2]))
        elif tag == "vt":
            n_tex += 1
        elif tag == "f":
            if len(parts) < 4:
                raise MeshError(path, f"line {n}", f"a face needs at least 3 vertices, got {len(parts) - 1}")
            vi, ni = [], []
            for tok in parts[1:]:
                fields = tok.split("/")
                vi.append(_obj_index(fields[0], len(verts), path, n, "vertex"))
                if len(fields) > 1 and fields[1]:
                    _obj_index(fields[1], n_tex, path, n, "texture coordinate")
                has_n = len(fields) > 2 and fields[2]
                ni.append(_obj_index(fields[2], len(normals), path, n, "normal") if has_n else -1)
            for k in range(1, len(vi) - 1):  # fan: exact for the convex polygons OBJ exporters write
                faces.append((vi[0], vi[k], vi[k + 1]))
                face_nrm.append((ni[0], ni[k], ni[k + 1]))
                face_col.append(current)
        elif tag == "mtllib" and len(parts) > 1:
            mtl.update(_read_mtl(path.parent / " ".join(parts[1:]), skipped))
        elif tag == "usemtl" and len(parts) > 1:
            name = parts[1]
            if name not in color_of:
                color_of[name] = len(colors)
                colors.append(mtl.get(name, (1.0, 1.0, 1.0)))
            current = color_of[name]
        elif tag in ("l", "p"):
            skipped["point/line elements"] = skipped.get("point/line elements", 0) + 1
    if not faces:
        raise MeshError(path, "", "has no faces")
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    tris = v[f]
    fn = face_normals(tris)[:, None, :].repeat(3, axis=1)
    nrm = None
    if normals:
        fi = np.asarray(face_nrm, dtype=np.int64)
        vn = np.asarray(normals, dtype=np.float64)
        nrm = np.where((fi >= 0)[..., None], vn[np.maximum(fi, 0)], fn)
    return finish(path, tris, nrm, face_col, colors, skipped)
