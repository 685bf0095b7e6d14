"""Hostile mesh files (glTF 2.0, OBJ/MTL): side files that are devices, FIFOs, links or outside the
model's folder; node graphs that explode; accessors that lie; too many triangles; coordinates beyond
float32. Each ends in one line naming the file and the problem, within bounded time and memory: the
loads run as `riftd scene info` in a child under RLIMIT_AS, with a hang guard, or through the daemon's
`config.set`, whose scene check is a killable process."""

from __future__ import annotations

import json
import multiprocessing
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path
from typing import Any

import pytest
from riftd.render.meshes import MeshBudget, MeshError, MeshLimits, load_mesh

from riftd.api import methods
from riftd.daemon import render_process
from riftd.daemon.render_process import RaycastRenderer
from tests.support.wallclock import WaitUntil

from .conftest import (
    DAEMON_RSS_BOUND_BYTES,
    HANG_GUARD_S,
    MakeRaw,
    Serve,
    StandInPipeline,
    StartDaemon,
    bundled_config,
    child_env,
    limit_child,
)

#: Address space for a hostile load's child: ample for numpy, pygltflib and a small model; a load
#: that allocates what a hostile file asks for (GiBs) fails against it instead of swapping.
LOAD_AS_BYTES = 1536 * 1024 * 1024

SCENE = """name = "t"
[materials.m]
type = "flat"
color = [1.0, 1.0, 1.0]
[[mesh]]
file = "{file}"
material = "m"
"""
#: One triangle, float32 positions, in m.bin (36 bytes).
TRIANGLE = b"".join(
    v.to_bytes(4, "little") for v in (0, 0, 0, 0x3F800000, 0, 0, 0, 0x3F800000, 0)
)  # (0,0,0) (1,0,0) (0,1,0)


def _doc(uri: str = "m.bin", length: int = 36) -> dict[str, Any]:
    return {
        "asset": {"version": "2.0"},
        "buffers": [{"uri": uri, "byteLength": length}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": length}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
        "nodes": [{"mesh": 0}],
        "scenes": [{"nodes": [0]}],
        "scene": 0,
    }


def _model(tmp_path: Path, doc: dict[str, Any], name: str = "m.gltf") -> Path:
    folder = tmp_path / "model"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "m.bin").write_bytes(TRIANGLE)
    (folder / name).write_text(json.dumps(doc))
    scene = folder / "s.toml"
    scene.write_text(SCENE.format(file=name))
    return scene


def _info(scene: Path) -> subprocess.CompletedProcess[str]:
    """`riftd scene info` on ``scene`` in a child bounded in memory (RLIMIT_AS) and time."""
    return subprocess.run(
        [sys.executable, "-m", "riftd", "scene", "info", str(scene)],
        capture_output=True,
        text=True,
        timeout=HANG_GUARD_S * 3,
        env=child_env(scene.parent),
        preexec_fn=limit_child(LOAD_AS_BYTES),
        check=False,
    )


def _refused(scene: Path, *expect: str) -> str:
    r = _info(scene)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    for e in expect:
        assert e in lines[0], lines[0]
    return lines[0]


# ------------------------------------------------------------------------------------ side files


@pytest.mark.parametrize(
    ("uri", "expect"),
    [
        ("/dev/zero", "an absolute path"),
        ("/etc/passwd", "an absolute path"),
        ("../../../../etc/passwd", "leaves the model's folder"),
        ("sub/../../m.bin", "leaves the model's folder"),
        ("file:///etc/passwd", "scheme file:"),
        ("http://example.invalid/m.bin", "scheme http:"),
    ],
)
def test_buffer_uri_outside_the_model_folder_is_refused(tmp_path: Path, uri: str, expect: str) -> None:
    _refused(_model(tmp_path, _doc(uri)), "buffer 0", repr(uri), expect)


def test_buffer_and_image_that_are_devices_fifos_or_links_are_refused_without_blocking(
    tmp_path: Path,
) -> None:
    scene = _model(tmp_path, _doc())
    folder = scene.parent
    os.mkfifo(folder / "fifo.bin")
    (folder / "zero.bin").symlink_to("/dev/zero")
    (folder / "passwd.bin").symlink_to("/etc/passwd")
    (folder / "inside.bin").symlink_to(folder / "m.bin")  # inside the folder, but a link: refused too
    for name, expect in [
        ("fifo.bin", "a FIFO"),
        ("zero.bin", "out of the model's folder"),
        ("passwd.bin", "out of the model's folder"),
        ("inside.bin", "symbolic link"),
    ]:
        (folder / "m.gltf").write_text(json.dumps(_doc(name)))
        _refused(scene, "buffer 0", expect)
    doc = _doc()
    doc["images"] = [{"uri": "fifo.bin"}]
    doc["textures"] = [{"source": 0}]
    doc["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}]
    doc["accessors"] = [
        *doc["accessors"],
        {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC2"},
    ]
    doc["meshes"] = [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "material": 0}]}]
    (folder / "m.gltf").write_text(json.dumps(doc))
    scene.write_text(SCENE.format(file="m.gltf").replace('material = "m"\n', "") + "[[lights]]\n")
    line = _info(scene).stderr
    assert "a FIFO" in line and "Traceback" not in line, line


def _png_header(width: int, height: int) -> bytes:
    """A PNG that declares ``width`` x ``height`` pixels (and holds none): a decompression bomb's head."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b"")
    )


def test_an_image_declaring_gigapixels_is_refused_before_decoding(tmp_path: Path) -> None:
    doc = _doc()
    doc["images"] = [{"uri": "big.png"}]
    doc["textures"] = [{"source": 0}]
    doc["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}]
    doc["accessors"].append({"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC2"})
    doc["meshes"] = [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "material": 0}]}]
    folder = _model(tmp_path, doc).parent
    (folder / "big.png").write_bytes(_png_header(5_000, 5_000))
    with pytest.raises(MeshError, match="image 0: is 5000x5000, over the limit of 16777216 pixels"):
        load_mesh(folder / "m.gltf")
    (folder / "big.png").write_bytes(_png_header(40_000, 40_000))  # past Pillow's own bomb check
    with pytest.raises(MeshError, match=r"image 0: not a readable image .*decompression bomb"):
        load_mesh(folder / "m.gltf")


def test_model_file_that_is_a_link_fifo_or_oversize_is_refused(tmp_path: Path) -> None:
    scene = _model(tmp_path, _doc())
    folder = scene.parent
    (folder / "link.gltf").symlink_to(folder / "m.gltf")
    scene.write_text(SCENE.format(file="link.gltf"))
    _refused(scene, "symbolic link")
    os.mkfifo(folder / "fifo.obj")
    scene.write_text(SCENE.format(file="fifo.obj"))
    _refused(scene, "a FIFO")
    with open(folder / "big.glb", "wb") as f:
        f.truncate(MeshLimits().max_bytes + 1)  # sparse: no disk used
    scene.write_text(SCENE.format(file="big.glb"))
    _refused(scene, "over the limit", "mesh files")


def test_obj_mtllib_fifo_or_outside_is_refused_and_a_missing_one_is_counted(tmp_path: Path) -> None:
    folder = tmp_path / "model"
    folder.mkdir()
    os.mkfifo(folder / "fifo.mtl")
    obj = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    scene = folder / "s.toml"
    scene.write_text(SCENE.format(file="m.obj"))
    for lib, expect in [
        ("fifo.mtl", "a FIFO"),
        ("../../x.mtl", "leaves the model's folder"),
        ("/etc/passwd", "absolute"),
    ]:
        (folder / "m.obj").write_text(f"mtllib {lib}\n{obj}")
        _refused(scene, "mtllib", expect)
    (folder / "m.obj").write_text(f"mtllib missing.mtl\n{obj}")
    m = load_mesh(folder / "m.obj")
    assert m.skipped == {"missing .mtl files": 1}


# ----------------------------------------------------------------------------------- node graphs


def test_a_long_node_chain_is_refused_by_depth_in_linear_time(tmp_path: Path) -> None:
    doc = _doc()
    n = 100_000
    doc["nodes"] = [{"children": [i + 1]} for i in range(n - 1)] + [{"mesh": 0}]
    _refused(_model(tmp_path, doc), "nested 65 deep", f"bound of {MeshLimits().max_depth}")


def test_a_node_dag_is_refused_before_it_expands(tmp_path: Path) -> None:
    doc = _doc()
    doc["nodes"] = [{"children": [i + 1, i + 1], "mesh": 0} for i in range(39)] + [{"mesh": 0}]
    _refused(_model(tmp_path, doc), "second parent")


def test_mesh_instances_are_bounded(tmp_path: Path) -> None:
    doc = _doc()
    n = MeshLimits().max_instances + 1
    doc["nodes"] = [{"mesh": 0} for _ in range(n)]
    doc["scenes"] = [{"nodes": list(range(n))}]
    _refused(_model(tmp_path, doc), f"more than {MeshLimits().max_instances} meshes")


# ------------------------------------------------------------------------------------- accessors


@pytest.mark.parametrize(
    ("edit", "expect"),
    [
        ({"count": -3}, "count -3 is outside"),
        ({"byteOffset": -12}, "byteOffset must be >= 0"),
        ({"count": 3_000_000_000, "bufferView": None}, "count 3000000000 is outside"),
    ],
)
def test_lying_accessors_are_refused_before_allocating(
    tmp_path: Path, edit: dict[str, object], expect: str
) -> None:
    doc = _doc()
    acc = doc["accessors"][0]
    for k, v in edit.items():
        if v is None:
            acc.pop(k)
        else:
            acc[k] = v
    _refused(_model(tmp_path, doc), "accessor 0", expect)


def test_a_negative_buffer_view_offset_is_refused(tmp_path: Path) -> None:
    doc = _doc()
    doc["bufferViews"][0]["byteOffset"] = -36
    _refused(_model(tmp_path, doc), "bufferView 0", "outside its buffer")


# ------------------------------------------------------------------------------------------ size


def test_ten_million_triangles_are_refused_with_the_bound(tmp_path: Path) -> None:
    """10 M zero-area triangles (a 120 MB .bin, sparse here): refused before any is made."""
    n = 10_000_000
    doc = _doc(length=n * 36)
    doc["accessors"][0]["count"] = 3 * n
    scene = _model(tmp_path, doc)
    with open(scene.parent / "m.bin", "wb") as f:
        f.truncate(n * 36)
    _refused(scene, "accessor 0", "3 x the scene's triangle bound")
    # each accessor within its bound, but 101 placements of one triangle: the scene's bound is named
    doc = _doc()
    doc["nodes"] = [{"mesh": 0} for _ in range(101)]
    doc["scenes"] = [{"nodes": list(range(101))}]
    (scene.parent / "m.gltf").write_text(json.dumps(doc))
    (scene.parent / "m.bin").write_bytes(TRIANGLE)
    with pytest.raises(MeshError, match="take the scene past its bound of 100"):
        load_mesh(scene.parent / "m.gltf", MeshBudget(MeshLimits(max_triangles=100)))


def test_obj_coordinates_beyond_float32_are_refused_before_and_after_transforms(tmp_path: Path) -> None:
    folder = tmp_path / "model"
    folder.mkdir()
    scene = folder / "s.toml"
    (folder / "m.obj").write_text("v 1e308 1e308 -1e308\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    scene.write_text(SCENE.format(file="m.obj"))
    _refused(scene, "line 1", "beyond the float32 range")
    (folder / "m.obj").write_text("v 1e33 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    scene.write_text(SCENE.format(file="m.obj") + "scale = 1e7\n")
    _refused(scene, "beyond the float32 range")


# ------------------------------------------------------------------------- through the daemon's API


def test_scene_check_stops_before_the_api_gives_up() -> None:
    assert render_process.SCENE_CHECK_TIMEOUT_S < methods.CONFIG_SET_TIMEOUT_S


def test_a_timed_out_scene_check_is_killed(tmp_path: Path) -> None:
    """A check that runs past its time is a killed process, not a thread still reading."""
    with pytest.raises(Exception, match=r"took over 0\.01 s; stopped"):
        render_process.check_scene("mesh_room", bundled_config(), timeout_s=0.01)
    assert not [p for p in multiprocessing.active_children() if p.name == "riftd-scene-check"]


def test_config_set_hostile_mesh_scene_is_one_line_and_the_api_goes_on(
    served: Serve, raw: MakeRaw, tmp_path: Path
) -> None:
    scene = _model(tmp_path, _doc("/dev/zero"))
    _, path, _ = served(pipeline=StandInPipeline(render_check=RaycastRenderer.check_scene))
    c = raw(path, timeout=HANG_GUARD_S)
    err = c.request("config.set", {"render.scene": str(scene)})["error"]
    assert isinstance(err, dict) and err["code"] == -32602, err
    assert "absolute path" in str(err["message"]) and "\n" not in str(err["message"])
    version = c.request("version")["result"]
    assert isinstance(version, dict) and version["protocol"] == 1
    assert not [p for p in multiprocessing.active_children() if p.name == "riftd-scene-check"]


CHEAP = """
[render]
density = 0.1
mode = "conventional"
chroma = "off"
fps = 10
governor = false
"""


@pytest.mark.slow
@pytest.mark.realtime
def test_hostile_mesh_scenes_against_the_daemon_keep_memory_and_tracking(
    wait_until: WaitUntil, daemon: StartDaemon, raw: MakeRaw, tmp_path: Path
) -> None:
    """Through a real daemon (RLIMIT_AS): each hostile model is one -32602 line, the daemon's memory
    stays bounded (the loads ran, and ended, in the check's own process), no check process is left,
    and the sensor path goes on."""
    cfg = tmp_path / "riftd.toml"
    cfg.write_text(CHEAP)
    d = daemon("replay", "--serve", "--loop", "--render", "--config", str(cfg))
    c = raw(d.socket, timeout=HANG_GUARD_S * 3)
    scenes = []
    for k, (uri, edit) in enumerate(
        [("/dev/zero", {}), ("fifo.bin", {}), ("m.bin", {"count": 3_000_000_000, "bufferView": None})]
    ):
        doc = _doc(uri)
        for key, v in edit.items():
            if v is None:
                doc["accessors"][0].pop(key)
            else:
                doc["accessors"][0][key] = v
        scene = _model(tmp_path / f"case{k}", doc)
        if uri == "fifo.bin":
            os.mkfifo(scene.parent / "fifo.bin")
        scenes.append(scene)

    def samples() -> int:
        st = c.request("status")["result"]
        assert isinstance(st, dict)
        n = st["samples"]
        assert isinstance(n, int)
        return n

    before = samples()
    for scene in scenes:
        err = c.request("config.set", {"render.scene": str(scene)})["error"]
        assert isinstance(err, dict) and err["code"] == -32602, err
        assert "model/m.gltf" in str(err["message"]) and "\n" not in str(err["message"])
    wait_until(lambda: samples() > before + 1000, "tracking to go on", 60)
    assert d.peak_rss() < DAEMON_RSS_BOUND_BYTES
    kids = Path(f"/proc/{d.proc.pid}/task/{d.proc.pid}/children").read_text().split()
    names = [Path(f"/proc/{k}/cmdline").read_bytes() for k in kids if Path(f"/proc/{k}").exists()]
    assert len(names) <= 2, names  # the render process (and multiprocessing's resource tracker) only
    assert "Traceback" not in d.stderr()
