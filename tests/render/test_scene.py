"""Scene files: bundled scenes load, invalid ones fail naming file, line and key; generated GLSL per scene."""

from __future__ import annotations

from pathlib import Path

import pytest
from riftd.render.gl_shaders import ShaderSourceError, _expand, assemble
from riftd.render.scene import SceneError, load_scene, parse_scene

MINIMAL = """
name = "t"
[materials.m]
type = "lambert"
color = [0.5, 0.5, 0.5]

[[spheres]]
center = [0.0, 1.0, -3.0]
radius = 1.0
material = "m"

[[lights]]
type = "directional"
direction = [0.0, -1.0, 0.0]
"""


@pytest.mark.parametrize("name", ["spheres", "room", "gallery"])
def test_bundled_scenes_load(repo_root: Path, name: str) -> None:
    scene = load_scene(repo_root / "configs" / "scenes" / f"{name}.toml")
    assert scene.name == name
    assert scene.spheres or scene.planes or scene.boxes


def test_feature_flags_follow_the_scene(repo_root: Path) -> None:
    simple = load_scene(repo_root / "configs/scenes/spheres.toml").features
    assert not simple & {"HAS_BOXES", "HAS_SHADOWS", "HAS_MIRRORS", "HAS_PHONG", "HAS_POINT_LIGHTS"}
    demanding = load_scene(repo_root / "configs/scenes/gallery.toml")
    assert {"HAS_BOXES", "HAS_SHADOWS", "HAS_MIRRORS", "HAS_PHONG"} <= demanding.features
    assert len(demanding.spheres) + len(demanding.boxes) + len(demanding.planes) >= 40
    assert demanding.max_bounces >= 2


def test_generated_shader_has_no_code_for_unused_features(repo_root: Path) -> None:
    scene = load_scene(repo_root / "configs/scenes/spheres.toml")
    src = assemble("k_trace.glsl", {**dict.fromkeys(scene.features), "MAX_BOUNCES": 0})
    for absent in ("hit_box", "scene_occluded", "g_reflection_rays += ", "pow(rv"):
        assert absent not in src
    full = assemble(
        "k_trace.glsl",
        {**dict.fromkeys(load_scene(repo_root / "configs/scenes/gallery.toml").features), "MAX_BOUNCES": 3},
    )
    for present in ("hit_box", "scene_occluded", "g_reflection_rays += ", "pow(rv"):
        assert present in full
    assert len(src) < len(full)


def test_preprocessor_nesting_and_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    import riftd.render.gl_shaders as gs

    files = {
        "a.glsl": "#ifdef X\nx\n#ifndef Y\nnoty\n#else\ny\n#endif\n#else\nnotx\n#endif\n#if FOO > 1\nglsl\n#endif\n",
        "bad.glsl": "#ifdef X\nx\n",
        "cyc.glsl": '#include "cyc.glsl"\n',
    }
    monkeypatch.setattr(gs, "shader_text", lambda name: files[name])
    out: list[str] = []
    _expand("a.glsl", {"X": None}, out, ())
    assert out == ["x", "noty", "#if FOO > 1", "glsl", "#endif"]
    out = []
    _expand("a.glsl", {"Y": None}, out, ())
    assert out[0] == "notx"
    with pytest.raises(ShaderSourceError):
        _expand("bad.glsl", {}, [], ())
    with pytest.raises(ShaderSourceError):
        _expand("cyc.glsl", {}, [], ())


def _error(text: str) -> SceneError:
    with pytest.raises(SceneError) as info:
        parse_scene(text, "bad.toml")
    return info.value


def test_minimal_scene_parses() -> None:
    s = parse_scene(MINIMAL)
    assert s.spheres[0].radius == 1.0 and s.lights[0].vector == (0.0, -1.0, 0.0)


@pytest.mark.parametrize(
    ("old", "new", "line", "key", "words"),
    [
        ("radius = 1.0", "radius = 1.0\nradiuss = 2.0", 10, "spheres[0].radiuss", "unknown key"),
        ("radius = 1.0", "radius = -1.0", 9, "spheres[0].radius", "(0.0"),
        ("radius = 1.0", 'radius = "big"', 9, "spheres[0].radius", "must be a number"),
        ('type = "lambert"', 'type = "velvet"', 4, "materials.m.type", "one of"),
        ('material = "m"', 'material = "nope"', 10, "spheres[0].material", "unknown material"),
        ("color = [0.5, 0.5, 0.5]", "color = [0.5, 0.5]", 5, "materials.m.color", "3 numbers"),
        ("direction = [0.0, -1.0, 0.0]", "direction = [0.0, 0.0, 0.0]", 14, "lights[0].direction", "zero"),
        (
            'type = "directional"',
            'type = "directional"\nshadows = "yes"',
            14,
            "lights[0].shadows",
            "true or false",
        ),
        ('name = "t"', 'name = "t"\nmax_bounces = 99', 3, "max_bounces", "[0, 8]"),
    ],
)
def test_invalid_scenes_name_file_line_and_key(old: str, new: str, line: int, key: str, words: str) -> None:
    assert old in MINIMAL
    err = _error(MINIMAL.replace(old, new, 1))
    assert err.path == "bad.toml"
    assert err.key == key
    assert err.line == line, str(err)
    assert words in str(err) and "bad.toml" in str(err)


def test_lit_material_without_lights_is_an_error() -> None:
    text = MINIMAL.split("[[lights]]")[0]
    err = _error(text)
    assert err.key == "lights" and "no [[lights]]" in str(err)
    flat = text.replace('type = "lambert"', 'type = "flat"')
    assert parse_scene(flat).features == {"HAS_SPHERES"}  # unlit: no lights needed, no lighting code


def test_box_and_plane_validation() -> None:
    base = MINIMAL + '\n[[boxes]]\nmin = [0.0, 0.0, 0.0]\nmax = [1.0, -1.0, 1.0]\nmaterial = "m"\n'
    assert _error(base).key == "boxes[0].max"
    plane = MINIMAL + '\n[[planes]]\nnormal = [0.0, 0.0, 0.0]\nmaterial = "m"\n'
    err = _error(plane)
    assert err.key == "planes[0].normal" and err.line == 17


def test_syntax_errors_and_missing_files(tmp_path: Path) -> None:
    err = _error('name = "t"\n[materials.m\n')
    assert err.line == 2 and "TOML" in str(err)
    with pytest.raises(SceneError, match="no such scene file"):
        load_scene(tmp_path / "missing.toml")
    assert _error("[[spheres]]\ncenter = [0,0,0]\nradius = 1\n").key == "spheres[0].material"
