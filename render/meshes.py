"""Triangle meshes from files: glTF 2.0 (.glb, .gltf + .bin or data URIs) and Wavefront OBJ.

``load_mesh`` picks the loader by suffix: render/gltf_reader.py (glTF, through pygltflib) or
render/obj_reader.py (OBJ). A file is loaded completely or refused with ``MeshError`` (file, where,
why): no partial mesh, no NaN/Inf vertex (refused with its index). What a file loads into, and the
geometry both loaders share, is render/mesh_data.py; meshes made in code (the scalable test sphere,
the bundled furniture model) and the .glb writer are render/mesh_gen.py. This module is the mesh API
the rest of riftd imports.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from riftd.render.gltf_reader import read_gltf_mesh
from riftd.render.mesh_data import (
    F64,
    MeshBudget,
    MeshData,
    MeshError,
    MeshLimits,
    face_normals,
    srgb_to_linear,
)
from riftd.render.mesh_gen import (
    box_triangles,
    furniture_parts,
    generated_mesh,
    lathe_triangles,
    torus_knot_triangles,
    write_glb,
)
from riftd.render.obj_reader import read_obj_mesh

__all__ = [
    "MeshBudget",
    "MeshData",
    "MeshError",
    "MeshLimits",
    "box_triangles",
    "face_normals",
    "fit_matrix",
    "furniture_parts",
    "generated_mesh",
    "lathe_triangles",
    "load_mesh",
    "srgb_to_linear",
    "torus_knot_triangles",
    "write_glb",
]


def load_mesh(path: str | Path, budget: MeshBudget | None = None) -> MeshData:
    """Load a .glb / .gltf / .obj file completely or raise MeshError. ``budget``: one scene's bound on
    the bytes read and the triangles made (MeshLimits' defaults when None); every file, the model
    included, is read under the safe-file rule (riftd.core.paths.read_regular_file)."""
    path = Path(path)
    budget = budget or MeshBudget()
    suffix = path.suffix.lower()
    if suffix in (".glb", ".gltf"):
        return read_gltf_mesh(path, budget)
    if suffix == ".obj":
        return read_obj_mesh(path, budget)
    raise MeshError(
        path, "", f"unsupported mesh format {suffix or '(no suffix)'!r} (use .glb, .gltf or .obj)"
    )


def fit_matrix(data: MeshData, rotate: NDArray[np.float64], size: float, centre: NDArray[np.float64]) -> F64:
    """The 4x4 transform that rotates ``data`` by ``rotate`` (4x4), scales it uniformly so the largest
    side of its rotated bounding box is ``size`` and moves that box's centre to ``centre``: the
    ``fit`` placement of a ``[[mesh]]`` entry (MeshError for a model with no extent)."""
    pts = data.triangles.reshape(-1, 3) @ rotate[:3, :3].T
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    extent = float((hi - lo).max())
    if not (math.isfinite(extent) and extent > 0.0):
        raise MeshError(
            data.path, "fit", f"the model has no extent to fit (bounding box {lo.tolist()}..{hi.tolist()})"
        )
    s = size / extent
    m = np.diag([s, s, s, 1.0]) @ rotate
    m[:3, 3] = centre - s * (lo + hi) / 2.0
    return m
