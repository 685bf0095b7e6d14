"""Small mesh scenes for the scene-bound tests: a known triangle count in one OBJ file."""

from __future__ import annotations

from pathlib import Path

SCENE = """name = "t"
[materials.m]
type = "flat"
color = [1.0, 1.0, 1.0]
[[mesh]]
file = "{file}"
material = "m"
"""


def fan_scene(folder: Path, n: int) -> Path:
    """A scene of one OBJ: a fan of ``n`` triangles on n + 2 vertices (within 3 x a bound of n - 1, so
    the triangle count trips that bound, not the vertex count)."""
    folder.mkdir(parents=True, exist_ok=True)
    verts = "v 0 0 0\n" + "".join(f"v {x} 1 0\n" for x in range(n + 1))
    faces = "".join(f"f 1 {k + 2} {k + 3}\n" for k in range(n))
    (folder / f"fan{n}.obj").write_text(verts + faces)
    scene = folder / f"fan{n}.toml"
    scene.write_text(SCENE.format(file=f"fan{n}.obj"))
    return scene
