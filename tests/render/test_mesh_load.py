"""Mesh files (glTF 2.0, OBJ) and [[mesh]] scene entries: what loads, and how broken input is refused."""

from __future__ import annotations

import json
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from riftd.render.meshes import MeshError, box_triangles, generated_mesh, load_mesh, write_glb
from riftd.render.scene import SceneError, parse_scene


def _glb(
    tmp_path: Path,
    tris: NDArray[np.float64],
    name: str = "m.glb",
    color: tuple[float, float, float] = (0.2, 0.4, 0.6),
) -> Path:
    path = tmp_path / name
    write_glb(path, [("part", np.asarray(tris), color)])
    return path


def _patch_glb_json(path: Path, edit: Callable[[dict[str, Any]], object]) -> None:
    """Rewrite the JSON chunk of a .glb written by write_glb (tests of broken files)."""
    data = path.read_bytes()
    jlen = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20 : 20 + jlen])
    edit(doc)
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    rest = data[20 + jlen :]
    out = struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(js) + len(rest)) + struct.pack(
        "<II", len(js), 0x4E4F534A
    )
    path.write_bytes(out + js + rest)


def test_glb_round_trip_keeps_triangles_order_and_colour(tmp_path: Path) -> None:
    mesh = generated_mesh(500)
    loaded = load_mesh(_glb(tmp_path, mesh.triangles))
    assert np.array_equal(loaded.triangles, mesh.triangles.astype(np.float32).astype(np.float64))
    assert loaded.colors == ((0.2, 0.4, 0.6),) and set(loaded.color_index.tolist()) == {0}
    assert np.allclose(np.linalg.norm(loaded.normals, axis=-1), 1.0)


def test_gltf_node_transforms_apply_to_vertices_and_normals(tmp_path: Path) -> None:
    path = _glb(tmp_path, box_triangles((0, 0, 0), (1, 1, 1)))
    # translate by (10, 0, 0), rotate 90 deg about z (quaternion x, y, z, w), scale 2
    h = np.sqrt(0.5)
    _patch_glb_json(
        path, lambda d: d["nodes"][0].update(translation=[10, 0, 0], rotation=[0, 0, h, h], scale=[2, 2, 2])
    )
    m = load_mesh(path)
    lo, hi = m.triangles.reshape(-1, 3).min(0), m.triangles.reshape(-1, 3).max(0)
    assert np.allclose(lo, [8, 0, 0], atol=1e-6) and np.allclose(hi, [10, 2, 2], atol=1e-6)


@pytest.mark.parametrize(
    ("edit", "expect"),
    [
        (
            lambda d: d["meshes"][0]["primitives"][0].update(attributes={}),
            "mesh 0, primitive 0: has no POSITION",
        ),
        (lambda d: d["meshes"][0]["primitives"][0].update(indices=99), "accessor 99 does not exist"),
        (lambda d: d["accessors"][1].update(count=10**6), "outside its bufferView"),
        (lambda d: d["nodes"][0].update(mesh=5), "mesh 5 does not exist"),
        (lambda d: d["nodes"][0].update(children=[0]), "makes a cycle"),
        (lambda d: d.update(extensionsRequired=["KHR_draco_mesh_compression"]), "unsupported extension"),
        (
            lambda d: d["materials"][0]["pbrMetallicRoughness"].update(baseColorFactor=[2, 0, 0, 1]),
            "material 0",
        ),
        (lambda d: d["buffers"][0].update(uri="missing.bin"), "cannot read"),
    ],
)
def test_broken_gltf_is_refused_with_where_and_why(
    tmp_path: Path, edit: Callable[[dict[str, Any]], object], expect: str
) -> None:
    path = _glb(tmp_path, box_triangles((0, 0, 0), (1, 1, 1)))
    _patch_glb_json(path, edit)
    with pytest.raises(MeshError) as exc:
        load_mesh(path)
    assert str(path) in str(exc.value) and expect in str(exc.value)


@pytest.mark.parametrize(
    ("edit", "expect"),
    [
        (lambda d: d["accessors"][0].update(count=-1), "accessor 0: count -1 is outside"),
        (lambda d: d["nodes"][0].update(matrix=[1, 0, 0]), "node 0: matrix must be 16 numbers"),
        (lambda d: d["nodes"][0].update(children=[True]), "node 0: children must be an array of integers"),
        (
            lambda d: d["meshes"][0]["primitives"][0]["attributes"].update(POSITION="a"),
            "primitive 0: POSITION must be an integer, got 'a'",
        ),
    ],
)
def test_gltf_fields_of_the_wrong_type_are_refused(
    tmp_path: Path, edit: Callable[[dict[str, Any]], object], expect: str
) -> None:
    """What pygltflib passes on unchecked, the reader checks where it uses it."""
    path = _glb(tmp_path, box_triangles((0, 0, 0), (1, 1, 1)))
    _patch_glb_json(path, edit)
    with pytest.raises(MeshError) as exc:
        load_mesh(path)
    assert str(path) in str(exc.value) and expect in str(exc.value)


def test_out_of_range_index_names_the_primitive(tmp_path: Path) -> None:
    path = _glb(tmp_path, box_triangles((0, 0, 0), (1, 1, 1)))
    _patch_glb_json(path, lambda d: d["accessors"][0].update(count=3))  # 8 vertices cut to 3
    with pytest.raises(
        MeshError, match=r"node 0, mesh 0, primitive 0: index \d+ is \d+, outside the 3 vertices"
    ):
        load_mesh(path)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_vertex_is_refused_with_its_index(tmp_path: Path, bad: float) -> None:
    tris = box_triangles((0, 0, 0), (1, 1, 1))
    path = _glb(tmp_path, tris)
    verts = np.unique(tris.astype(np.float32).reshape(-1, 3), axis=0)
    data = bytearray(path.read_bytes())
    jlen = struct.unpack_from("<I", data, 12)[0]
    bin_start = 20 + jlen + 8
    struct.pack_into("<f", data, bin_start + 5 * 12 + 4, bad)  # vertex 5, y
    path.write_bytes(bytes(data))
    assert len(verts) == 8
    with pytest.raises(MeshError, match=r"primitive 0: vertex 5 is not finite"):
        load_mesh(path)


def test_truncated_and_foreign_files_are_refused(tmp_path: Path) -> None:
    path = _glb(tmp_path, box_triangles((0, 0, 0), (1, 1, 1)))
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(MeshError, match=r"m\.glb"):
        load_mesh(path)
    (tmp_path / "x.stl").write_text("solid x")
    with pytest.raises(MeshError, match="unsupported mesh format"):
        load_mesh(tmp_path / "x.stl")
    with pytest.raises(MeshError, match="no such mesh file"):
        load_mesh(tmp_path / "nothing.obj")


OBJ = """# a unit quad and a triangle, with normals and a material
mtllib m.mtl
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vn 0 0 1
usemtl red
f 1//1 2//1 3//1 4//1
f -4 -2 -1
"""


def test_obj_fan_triangulates_and_reads_mtl_colours(tmp_path: Path) -> None:
    (tmp_path / "m.mtl").write_text("newmtl red\nKd 0.9 0.1 0.1\n")
    (tmp_path / "m.obj").write_text(OBJ)
    m = load_mesh(tmp_path / "m.obj")
    assert m.triangles.shape == (3, 3, 3)
    assert np.array_equal(m.triangles[1], [[0, 0, 0], [1, 1, 0], [0, 1, 0]])
    assert m.colors[m.color_index[0]] == (0.9, 0.1, 0.1)
    assert np.allclose(m.normals[0], [0, 0, 1])


@pytest.mark.parametrize(
    ("line", "expect"),
    [
        ("f 1 2 9", "line 11: vertex index 9 is outside the 4 defined so far"),
        ("v 0 nan 0", "line 11: vertex 4 is not finite"),
        ("f 1 2", "line 11: a face needs at least 3 vertices"),
        ("v 1 2", "line 11: v needs 3 coordinates"),
        ("f 1/x/1 2 3", "line 11: texture coordinate index 'x'"),
    ],
)
def test_broken_obj_names_the_line(tmp_path: Path, line: str, expect: str) -> None:
    (tmp_path / "m.obj").write_text(OBJ + line + "\n")
    with pytest.raises(MeshError) as exc:
        load_mesh(tmp_path / "m.obj")
    assert expect in str(exc.value)


def _scene(mesh_lines: str) -> str:
    return f"""[materials.grey]
type = "flat"
color = [0.5, 0.5, 0.5]

[[mesh]]
{mesh_lines}
"""


def test_mesh_entry_transforms_and_exports_in_prim_order(tmp_path: Path) -> None:
    _glb(tmp_path, box_triangles((0, 0, 0), (1, 1, 1)), "a.glb")
    _glb(tmp_path, generated_mesh(100).triangles, "b.glb")
    text = _scene(
        'file = "a.glb"\ntranslate = [0, 0, -5]\nscale = 2\nrotate_deg = [0, 90, 0]\nmaterial = "grey"'
    )
    text += '\n[[mesh]]\nfile = "b.glb"\n\n[[lights]]\ntype = "directional"\ndirection = [0, -1, 0]\n'
    sc = parse_scene(text, tmp_path / "s.toml")
    tris = sc.triangles()
    assert tris.dtype == np.float32 and tris.shape == (12 + len(sc.meshes[1].material), 3, 3)
    lo, hi = tris[:12].reshape(-1, 3).min(0), tris[:12].reshape(-1, 3).max(0)
    # scale 2, then 90 deg about y takes +x to -z, then translate
    assert np.allclose(lo, [0, 0, -7], atol=1e-5) and np.allclose(hi, [2, 2, -5], atol=1e-5)
    assert sc.materials[sc.meshes[0].material[0]].name == "grey"
    own = sc.materials[sc.meshes[1].material[0]]
    assert own.type == "lambert" and own.color == pytest.approx((0.2, 0.4, 0.6))
    assert "HAS_TRIANGLES" in sc.features


@pytest.mark.parametrize(
    ("lines", "key", "msg"),
    [
        ('material = "grey"', "mesh[0].file", "missing"),
        ('file = "nope.glb"', "mesh[0].file", "no such mesh file"),
        ('file = "a.glb"\nscale = 0', "mesh[0].scale", "must not be zero"),
        ('file = "a.glb"\nmaterial = "gold"', "mesh[0].material", "unknown material"),
        ('file = "a.glb"\nspin = 3', "mesh[0].spin", "unknown key"),
    ],
)
def test_bad_mesh_entries_name_file_line_and_key(tmp_path: Path, lines: str, key: str, msg: str) -> None:
    _glb(tmp_path, box_triangles((0, 0, 0), (1, 1, 1)), "a.glb")
    with pytest.raises(SceneError) as exc:
        parse_scene(_scene(lines), tmp_path / "s.toml")
    text = str(exc.value)
    assert f"{tmp_path / 's.toml'}:" in text and key in text and msg in text
    assert exc.value.line is not None and exc.value.line >= 5


def test_a_broken_mesh_file_error_carries_the_mesh_location(tmp_path: Path) -> None:
    path = _glb(tmp_path, box_triangles((0, 0, 0), (1, 1, 1)), "a.glb")
    _patch_glb_json(path, lambda d: d["meshes"][0]["primitives"][0].update(indices=42))
    with pytest.raises(SceneError, match=r"s.toml:6: mesh\[0\].file: .*a.glb: node 0, mesh 0, primitive 0"):
        parse_scene(_scene('file = "a.glb"'), tmp_path / "s.toml")


def test_scenes_without_meshes_generate_no_triangle_or_bvh_code(repo_root: Path) -> None:
    from riftd.render.gl_shaders import assemble
    from riftd.render.scene import load_scene

    for name in ("spheres", "room"):
        sc = load_scene(repo_root / f"configs/scenes/{name}.toml")
        src = assemble("k_trace.glsl", {**dict.fromkeys(sc.features), "MAX_BOUNCES": 0})
        assert "hit_tri" not in src and "bvh_closest" not in src and "TriBuf" not in src
    mesh = load_scene(repo_root / "configs/scenes/mesh_room.toml")
    src = assemble("k_trace.glsl", {**dict.fromkeys(mesh.features | {"HAS_BVH"}), "MAX_BOUNCES": 0})
    assert "hit_tri" in src and "bvh_closest" in src and "bvh_any" in src  # shadows: any-hit traversal
    assert "sampler" not in src  # no texture sampling in a scene without textures


def test_bundled_model_is_the_generator_output(repo_root: Path) -> None:
    """configs/scenes/models/furniture.glb is reproducible from riftd.render.meshes.furniture_parts."""
    from riftd.render.meshes import furniture_parts

    m = load_mesh(repo_root / "configs/scenes/models/furniture.glb")
    want = np.concatenate([t for _, t, _ in furniture_parts()])
    area = np.linalg.norm(np.cross(want[:, 1] - want[:, 0], want[:, 2] - want[:, 0]), axis=1)
    assert np.array_equal(m.triangles.astype(np.float32), want[area > 0].astype(np.float32))
    assert (repo_root / "configs/scenes/models/furniture.glb").stat().st_size < 5e6
    # the lathe and sphere poles: zero-area triangles, dropped at load and counted
    assert m.skipped["zero-area triangles (dropped: never hit)"] == int((area == 0).sum()) == 192
    assert m.degenerate == 0


def test_textures_load_linear_and_broken_images_are_refused(tmp_path: Path) -> None:
    tris = box_triangles((0, 0, 0), (1, 1, 1))[:2]
    uv = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], float)
    img = np.full((4, 4, 3), 128, np.uint8)
    path = tmp_path / "t.glb"
    write_glb(path, [("t", tris, (1.0, 1.0, 1.0))], textures={0: (uv, img)})
    m = load_mesh(path)
    tex = m.textures[0]
    assert tex is not None and m.uvs is not None
    assert tex.shape == (4, 4, 3) and np.allclose(tex, 0.2158605, atol=1e-5)  # sRGB 128
    assert m.uvs.shape == (2, 3, 2) and set(np.unique(m.uvs).tolist()) == {0.0, 1.0}
    _patch_glb_json(path, lambda d: d["images"][0].update(bufferView=1))  # points at the index data
    with pytest.raises(MeshError, match=r"image 0: not a readable image"):
        load_mesh(path)


def test_what_a_loader_skips_is_counted_and_logged(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    (tmp_path / "m.mtl").write_text("newmtl red\nKd 0.9 0.1 0.1\nmap_Kd red.png\n")
    obj = "mtllib m.mtl\nmtllib gone.mtl\nusemtl red\nv 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 0 1 0 0 0 1\nf 1 2 3\n"
    (tmp_path / "m.obj").write_text(obj)
    m = load_mesh(tmp_path / "m.obj")
    assert m.skipped == {
        "missing .mtl files": 1,
        "per-vertex colours (v x y z r g b)": 3,
        "texture maps in .mtl files (map_Kd, ...)": 1,
    }
    path = _glb(tmp_path, box_triangles((0, 0, 0), (1, 1, 1)))
    _patch_glb_json(path, lambda d: d["meshes"][0]["primitives"][0]["attributes"].update(COLOR_0=0))
    assert load_mesh(path).skipped == {"per-vertex colours (COLOR_0; the material's colour used)": 1}
    (tmp_path / "s.toml").write_text(_scene('file = "m.obj"\nmaterial = "grey"'))
    with caplog.at_level("WARNING", logger="riftd.render.scene"):
        parse_scene((tmp_path / "s.toml").read_text(), tmp_path / "s.toml")
    (line,) = [r.getMessage() for r in caplog.records]
    assert "mesh[0] m.obj: skipped 1 missing .mtl files; 3 per-vertex colours" in line


def test_fit_places_a_model_of_any_units_in_view(tmp_path: Path) -> None:
    """fit = 2: a model authored in millimetres, 5000 units across, becomes 2 m on its largest side,
    centred FIT_DISTANCE x 2 m in front of the viewer (or at translate)."""
    from riftd.render.scene import FIT_DISTANCE

    _glb(tmp_path, box_triangles((1000, 0, 0), (6000, 500, 2000)))
    text = "viewer = [0.0, 1.6, 0.0]\n" + _scene('file = "m.glb"\nmaterial = "grey"\nfit = 2.0')
    m = parse_scene(text, tmp_path / "s.toml").meshes[0].data.triangles.reshape(-1, 3)
    lo, hi = m.min(0), m.max(0)
    assert np.isclose((hi - lo).max(), 2.0)
    assert np.allclose((lo + hi) / 2, [0.0, 1.6, -2.0 * FIT_DISTANCE])
    at = parse_scene(
        _scene(
            'file = "m.glb"\nmaterial = "grey"\nfit = 1.0\ntranslate = [5, 0, 0]\nrotate_deg = [0, 90, 0]'
        ),
        tmp_path / "s.toml",
    )
    p = at.meshes[0].data.triangles.reshape(-1, 3)
    assert np.isclose((p.max(0) - p.min(0)).max(), 1.0) and np.allclose((p.max(0) + p.min(0)) / 2, [5, 0, 0])
    assert np.isclose(p[:, 2].max() - p[:, 2].min(), 1.0)  # rotated first: the long x side now along z
    with pytest.raises(SceneError, match="give fit or scale, not both"):
        parse_scene(_scene('file = "m.glb"\nmaterial = "grey"\nfit = 1.0\nscale = 2.0'), tmp_path / "s.toml")
    with pytest.raises(SceneError, match=r"fit: must be in \(0.0"):
        parse_scene(_scene('file = "m.glb"\nmaterial = "grey"\nfit = 0.0'), tmp_path / "s.toml")


def test_scene_info_reports_meshes_skips_and_the_bvh(tmp_path: Path) -> None:
    import subprocess
    import sys

    (tmp_path / "m.obj").write_text("mtllib gone.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 2 2\nf 1 2 3\nf 1 1 4\n")
    (tmp_path / "s.toml").write_text(_scene('file = "m.obj"\nmaterial = "grey"'))
    r = subprocess.run(
        [sys.executable, "-m", "riftd", "scene", "info", str(tmp_path / "s.toml")],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    out = r.stdout
    assert "mesh[0] m.obj: 1 triangles, 1 instances" in out
    assert "skipped: 1 missing .mtl files" in out and "skipped: 1 zero-area triangles" in out
    assert "bounds [0, 0, 0] .. [1, 1, 0]" in out
    assert "BVH: 1 primitives, 1 nodes, 36 bytes, built in" in out
