"""Triangle meshes from files: glTF 2.0 (.glb, .gltf + .bin or data URIs) and Wavefront OBJ.

``load_mesh`` picks the loader by suffix: render/gltf_reader.py (glTF, through pygltflib) or
render/obj_reader.py (OBJ). A file is loaded completely or refused with ``MeshError`` (file, where,
why): no partial mesh, no NaN/Inf vertex (refused with its index). What a file loads into, and the
geometry both loaders share, is render/mesh_data.py; meshes made in code (the scalable test sphere,
the bundled furniture model) and the .glb writer are render/mesh_gen.py. This module is the mesh API
the rest of riftd imports.
"""

from __future__ import annotations

from pathlib import Path

from riftd.render.gltf_reader import read_gltf_mesh
from riftd.render.mesh_data import MeshData, MeshError, face_normals, srgb_to_linear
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
    "MeshData",
    "MeshError",
    "box_triangles",
    "face_normals",
    "furniture_parts",
    "generated_mesh",
    "lathe_triangles",
    "load_mesh",
    "srgb_to_linear",
    "torus_knot_triangles",
    "write_glb",
]


def load_mesh(path: str | Path) -> MeshData:
    """Load a .glb / .gltf / .obj file completely or raise MeshError."""
    path = Path(path)
    if not path.is_file():
        raise MeshError(path, "", "no such mesh file")
    suffix = path.suffix.lower()
    if suffix in (".glb", ".gltf"):
        return read_gltf_mesh(path)
    if suffix == ".obj":
        return read_obj_mesh(path)
    raise MeshError(
        path, "", f"unsupported mesh format {suffix or '(no suffix)'!r} (use .glb, .gltf or .obj)"
    )
