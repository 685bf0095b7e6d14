"""Scenes for the raycaster: TOML files (configs/scenes/*.toml) parsed and validated in full.

A scene holds spheres, planes, axis-aligned boxes and triangle meshes (``[[mesh]]``: glTF 2.0 or OBJ
files, render/meshes.py; see docs/render-meshes.md), named materials (flat colour, Lambert, Phong,
optional checker, optional mirror reflection), directional and point lights (optionally casting hard
shadows) and a background gradient. Validation is strict and happens before anything is returned, so the
renderer never starts with a half-parsed scene: unknown keys, wrong types, negative radii, a lit material
without lights, ... raise SceneError naming the file, the line and the key.

The scene also reports which shader features it needs (``Scene.features``): the GLSL is assembled
from those, so a scene without boxes, shadows or mirrors compiles no code for them.
"""

from __future__ import annotations

import errno
import logging
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NoReturn, TypeVar

import numpy as np
from numpy.typing import NDArray
from riftd.render.mesh_data import SKIP_DEGENERATE
from riftd.render.meshes import MeshBudget, MeshData, MeshError, MeshLimits, fit_matrix, load_mesh

from riftd.core import paths
from riftd.core.tomlschema import KeyLocator, KeyPath, TomlError, dotted, parse_toml

MATERIAL_TYPES = ("flat", "lambert", "phong")
LIGHT_TYPES = ("directional", "point")
MAX_BOUNCES_LIMIT = 8
# Objects per kind: buffers are small and loops are per ray; beyond this a BVH would be needed.
MAX_OBJECTS = 256

log = logging.getLogger("riftd.render.scene")

Vec3 = tuple[float, float, float]
_T = TypeVar("_T")


class SceneError(TomlError):
    """A scene file that cannot be used: ``path``, ``line`` (1-based, 0 if unknown) and ``key`` say where
    (``file:line: key: reason``, :class:`riftd.core.tomlschema.TomlError`)."""

    def __init__(self, path: str | Path, line: int, key: str, message: str):
        super().__init__(str(path), line, key, message)
        self.path = str(path)


@dataclass(frozen=True)
class Material:
    name: str
    type: str  # flat | lambert | phong
    color: tuple[float, float, float]
    checker_color: tuple[float, float, float] | None = None
    checker_scale: float = 1.0
    specular: float = 0.0
    shininess: float = 32.0
    mirror: float = 0.0


@dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]
    radius: float
    material: int


@dataclass(frozen=True)
class Plane:
    normal: tuple[float, float, float]  # unit length after validation
    offset: float  # plane: dot(normal, p) == offset
    material: int


@dataclass(frozen=True)
class Box:
    min: tuple[float, float, float]
    max: tuple[float, float, float]
    material: int


@dataclass(frozen=True)
class SceneMesh:
    """One ``[[mesh]]``: the file's triangles after its node transforms and the scene's transform.

    ``material`` int32 [N]: each triangle's index into ``Scene.materials`` (the scene material named in
    the entry, or one lambert material per base colour of the file); ``texture`` int32 [N]: the
    triangle's base colour texture in ``Scene.textures`` (-1: none), multiplied into the material colour.
    """

    file: str
    data: MeshData
    material: NDArray[np.int32]
    texture: NDArray[np.int32]


@dataclass(frozen=True)
class Light:
    type: str  # directional | point
    vector: tuple[float, float, float]  # directional: unit direction the light travels; point: position
    color: tuple[float, float, float]  # colour x intensity
    shadows: bool = False


@dataclass(frozen=True)
class Scene:
    name: str
    path: str
    materials: tuple[Material, ...]
    spheres: tuple[Sphere, ...] = ()
    planes: tuple[Plane, ...] = ()
    boxes: tuple[Box, ...] = ()
    meshes: tuple[SceneMesh, ...] = ()
    textures: tuple[
        NDArray[np.float32], ...
    ] = ()  # linear rgb float32 [H, W, 3] base colour textures of meshes
    lights: tuple[Light, ...] = ()
    ambient: tuple[float, float, float] = (0.05, 0.05, 0.05)
    sky_zenith: tuple[float, float, float] = (0.25, 0.4, 0.75)
    sky_horizon: tuple[float, float, float] = (0.8, 0.85, 0.9)
    sky_ground: tuple[float, float, float] = (0.3, 0.28, 0.25)
    viewer: tuple[float, float, float] = (0.0, 1.6, 0.0)
    max_bounces: int = 0
    description: str = ""
    extra: dict[str, object] = field(default_factory=dict)

    @property
    def features(self) -> frozenset[str]:
        """Shader feature flags this scene needs (names of GLSL #defines)."""
        used = {s.material for s in self.spheres} | {p.material for p in self.planes}
        used |= {b.material for b in self.boxes}
        for m in self.meshes:
            used.update(int(i) for i in np.unique(m.material))
        mats = [self.materials[i] for i in sorted(used)]
        f: set[str] = set()
        if self.meshes:
            f.add("HAS_TRIANGLES")
        if self.textures:
            f.add("HAS_TEXTURES")
        if self.spheres:
            f.add("HAS_SPHERES")
        if self.planes:
            f.add("HAS_PLANES")
        if self.boxes:
            f.add("HAS_BOXES")
        if any(m.type != "flat" for m in mats):
            f.add("HAS_LIGHTING")
            if any(light.type == "directional" for light in self.lights):
                f.add("HAS_DIR_LIGHTS")
            if any(light.type == "point" for light in self.lights):
                f.add("HAS_POINT_LIGHTS")
            if any(light.shadows for light in self.lights):
                f.add("HAS_SHADOWS")
        if any(m.type == "phong" and m.specular > 0 for m in mats):
            f.add("HAS_PHONG")
        if any(m.checker_color is not None for m in mats):
            f.add("HAS_CHECKER")
        if self.max_bounces > 0 and any(m.mirror > 0 for m in mats):
            f.add("HAS_MIRRORS")
        return frozenset(f)

    def buffers(self) -> dict[str, NDArray[np.float32]]:
        """Object, material and light data packed for std430 SSBOs (vec4-aligned float32 rows)."""

        def rows(items: Sequence[_T], fn: Callable[[_T], list[float]], width: int) -> NDArray[np.float32]:
            a = np.zeros((max(len(items), 1), width), np.float32)  # >= 1 row: empty SSBOs are not allowed
            for i, it in enumerate(items):
                a[i] = fn(it)
            return a

        spheres = rows(self.spheres, lambda s: [*s.center, s.radius, s.material, 0.0, 0.0, 0.0], 8)
        planes = rows(self.planes, lambda p: [*p.normal, p.offset, p.material, 0.0, 0.0, 0.0], 8)
        boxes = rows(self.boxes, lambda b: [*b.min, b.material, *b.max, 0.0], 8)
        type_code = {t: float(i) for i, t in enumerate(MATERIAL_TYPES)}

        def mat_row(m: Material) -> list[float]:
            checker = m.checker_color if m.checker_color is not None else m.color
            return [
                *m.color,
                type_code[m.type],
                *checker,
                m.checker_scale if m.checker_color else 0.0,
                m.specular,
                m.shininess,
                m.mirror,
                0.0,
            ]

        materials = rows(self.materials, mat_row, 12)
        lights = rows(
            self.lights,
            lambda li: [*li.vector, float(LIGHT_TYPES.index(li.type)), *li.color, 1.0 if li.shadows else 0.0],
            8,
        )
        return {
            "spheres": spheres,
            "planes": planes,
            "boxes": boxes,
            "materials": materials,
            "lights": lights,
        }

    @property
    def triangle_count(self) -> int:
        return sum(len(m.material) for m in self.meshes)

    def triangles(self) -> NDArray[np.float32]:
        """All mesh triangles in world space, float32 [N, 3 vertices, 3], in the order the ``prim`` AOV indexes."""
        if not self.meshes:
            return np.zeros((0, 3, 3), np.float32)
        return np.concatenate([m.data.triangles for m in self.meshes]).astype(np.float32)


# ---------------------------------------------------------------------------------------------- parsing

_TOP_KEYS = {
    "name",
    "description",
    "max_bounces",
    "ambient",
    "viewer",
    "background",
    "materials",
    "spheres",
    "planes",
    "boxes",
    "mesh",
    "lights",
}
_MATERIAL_KEYS = {"type", "color", "checker_color", "checker_scale", "specular", "shininess", "mirror"}
_BACKGROUND_KEYS = {"zenith", "horizon", "ground"}
_SPHERE_KEYS = {"center", "radius", "material"}
_PLANE_KEYS = {"normal", "offset", "material"}
_BOX_KEYS = {"min", "max", "material"}
_MESH_KEYS = {"file", "material", "translate", "rotate_deg", "scale", "fit"}
#: Where ``fit`` puts a model without ``translate``: this many times its size in front of the viewer
#: (about 37 degrees across, well inside the DK2's field of view).
FIT_DISTANCE = 1.5
_LIGHT_KEYS = {"type", "direction", "position", "color", "intensity", "shadows"}


#: What a lit-or-not check and the materials' indices need while parsing: name -> index.
_Index = dict[str, int]


class _Parser:
    def __init__(self, path: Path, text: str, limits: MeshLimits | None = None):
        self.path = path
        self.loc = KeyLocator(text)
        self.budget = MeshBudget(limits)  # one for the whole scene: its meshes share the bounds

    # ------------------------------------------------------------------------------- values
    def fail(self, keypath: KeyPath, message: str) -> NoReturn:
        raise SceneError(self.path, self.loc.line(keypath), dotted(keypath), message)

    def table(self, value: object, keypath: KeyPath, allowed: set[str]) -> dict[str, object]:
        if not isinstance(value, dict):
            self.fail(keypath, f"must be a table, got {type(value).__name__}")
        for k in value:
            if k not in allowed:
                self.fail((*keypath, k), f"unknown key (allowed: {', '.join(sorted(allowed))})")
        return value

    def number(
        self,
        value: object,
        keypath: KeyPath,
        lo: float = -math.inf,
        hi: float = math.inf,
        lo_open: bool = False,
    ) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(keypath, f"must be a number, got {type(value).__name__} {value!r}")
        v = float(value)
        if not math.isfinite(v):
            self.fail(keypath, f"must be finite, got {v}")
        if v < lo or v > hi or (lo_open and v <= lo):
            rng = f"{'(' if lo_open else '['}{lo}, {hi}]"
            self.fail(keypath, f"must be in {rng}, got {v}")
        return v

    def integer(self, value: object, keypath: KeyPath, lo: int, hi: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(keypath, f"must be an integer, got {type(value).__name__} {value!r}")
        if not lo <= value <= hi:
            self.fail(keypath, f"must be in [{lo}, {hi}], got {value}")
        return int(value)

    def vec3(self, value: object, keypath: KeyPath, lo: float = -math.inf, hi: float = math.inf) -> Vec3:
        if not isinstance(value, list) or len(value) != 3:
            self.fail(keypath, f"must be an array of 3 numbers, got {value!r}")
        x, y, z = (self.number(v, (*keypath, i), lo, hi) for i, v in enumerate(value))
        return x, y, z

    def color(self, value: object, keypath: KeyPath) -> Vec3:
        return self.vec3(value, keypath, 0.0, 1e4)

    def boolean(self, value: object, keypath: KeyPath) -> bool:
        if not isinstance(value, bool):
            self.fail(keypath, f"must be true or false, got {value!r}")
        return value

    def string(self, value: object, keypath: KeyPath, choices: Sequence[str] | None = None) -> str:
        if not isinstance(value, str):
            self.fail(keypath, f"must be a string, got {type(value).__name__} {value!r}")
        if choices and value not in choices:
            self.fail(keypath, f"must be one of {', '.join(choices)}, got {value!r}")
        return value

    def array_of_tables(
        self, doc: dict[str, object], name: str, allowed: set[str]
    ) -> Iterator[tuple[KeyPath, dict[str, object]]]:
        """The entries of ``[[name]]`` with their key paths, each checked to be a table of ``allowed``
        keys as it is reached (so errors come in file order)."""
        items = doc.get(name, [])
        if not isinstance(items, list):
            self.fail((name,), "must be an array of tables ([[" + name + "]])")
        if len(items) > MAX_OBJECTS:
            self.fail((name,), f"at most {MAX_OBJECTS} entries, got {len(items)}")
        for i, item in enumerate(items):
            yield (name, i), self.table(item, (name, i), allowed)

    def required(self, obj: dict[str, object], kp: KeyPath, key: str) -> object:
        if key not in obj:
            self.fail((*kp, key), "missing")
        return obj[key]

    def material_ref(self, obj: dict[str, object], kp: KeyPath, index: _Index) -> int:
        if "material" not in obj:
            self.fail((*kp, "material"), "missing (the name of a [materials.NAME] table)")
        ref = self.string(obj["material"], (*kp, "material"))
        if ref not in index:
            known = ", ".join(index) or "none defined"
            self.fail((*kp, "material"), f"unknown material {ref!r} (known: {known})")
        return index[ref]

    # ----------------------------------------------------------------------------- sections
    def parse(self, doc: object) -> Scene:
        top = self.table(doc, (), _TOP_KEYS)
        name = self.string(top.get("name", self.path.stem), ("name",))
        description = self.string(top.get("description", ""), ("description",))
        max_bounces = self.integer(top.get("max_bounces", 0), ("max_bounces",), 0, MAX_BOUNCES_LIMIT)
        ambient = self.ambient(top)
        viewer = self.vec3(top.get("viewer", [0.0, 1.6, 0.0]), ("viewer",), -1e6, 1e6)
        bg = self.table(top.get("background", {}), ("background",), _BACKGROUND_KEYS)
        zenith = self.color(bg.get("zenith", [0.25, 0.4, 0.75]), ("background", "zenith"))
        horizon = self.color(bg.get("horizon", [0.8, 0.85, 0.9]), ("background", "horizon"))
        ground = self.color(bg.get("ground", [0.3, 0.28, 0.25]), ("background", "ground"))
        materials, index = self.materials(top)
        spheres, planes, boxes = self.spheres(top, index), self.planes(top, index), self.boxes(top, index)
        textures: list[NDArray[np.float32]] = []
        meshes = self.meshes(top, materials, index, textures, viewer)
        lights = self.lights(top)
        if not (spheres or planes or boxes or meshes):
            self.fail(("spheres",), "the scene has no objects (spheres, planes, boxes or meshes)")
        used = {s.material for s in spheres} | {p.material for p in planes} | {b.material for b in boxes}
        for m in meshes:
            used.update(int(i) for i in np.unique(m.material))
        used_lit = sorted({materials[i].name for i in used if materials[i].type != "flat"})
        if used_lit and not lights:
            self.fail(
                ("lights",),
                f"materials {', '.join(used_lit)} are lit (lambert/phong) but the scene has no [[lights]]",
            )
        return Scene(
            name=name,
            path=str(self.path),
            materials=tuple(materials),
            spheres=tuple(spheres),
            planes=tuple(planes),
            boxes=tuple(boxes),
            meshes=tuple(meshes),
            textures=tuple(textures),
            lights=tuple(lights),
            ambient=ambient,
            sky_zenith=zenith,
            sky_horizon=horizon,
            sky_ground=ground,
            viewer=viewer,
            max_bounces=max_bounces,
            description=description,
        )

    def ambient(self, top: dict[str, object]) -> Vec3:
        raw = top.get("ambient", 0.05)
        if isinstance(raw, list):
            return self.color(raw, ("ambient",))
        a = self.number(raw, ("ambient",), 0.0, 1e4)
        return (a, a, a)

    def materials(self, top: dict[str, object]) -> tuple[list[Material], _Index]:
        raw = top.get("materials", {})
        mats_doc = self.table(raw, ("materials",), set(raw) if isinstance(raw, dict) else set())
        materials: list[Material] = []
        index: _Index = {}
        for mname, m_raw in mats_doc.items():
            kp: KeyPath = ("materials", mname)
            m = self.table(m_raw, kp, _MATERIAL_KEYS)
            mtype = self.string(m.get("type", "lambert"), (*kp, "type"), MATERIAL_TYPES)
            if "color" not in m:
                self.fail((*kp, "color"), "missing (an array of 3 numbers)")
            checker = m.get("checker_color")
            mat = Material(
                name=mname,
                type=mtype,
                color=self.color(m["color"], (*kp, "color")),
                checker_color=None if checker is None else self.color(checker, (*kp, "checker_color")),
                checker_scale=self.number(
                    m.get("checker_scale", 1.0), (*kp, "checker_scale"), 0.0, 1e6, lo_open=True
                ),
                specular=self.number(m.get("specular", 0.0), (*kp, "specular"), 0.0, 1e3),
                shininess=self.number(m.get("shininess", 32.0), (*kp, "shininess"), 1.0, 1e4),
                mirror=self.number(m.get("mirror", 0.0), (*kp, "mirror"), 0.0, 1.0),
            )
            if mat.type != "phong" and "specular" in m:
                self.fail((*kp, "specular"), f"only phong materials have a specular term (type is {mtype!r})")
            index[mname] = len(materials)
            materials.append(mat)
        return materials, index

    def spheres(self, top: dict[str, object], index: _Index) -> list[Sphere]:
        out: list[Sphere] = []
        for kp, s in self.array_of_tables(top, "spheres", _SPHERE_KEYS):
            center = self.vec3(self.required(s, kp, "center"), (*kp, "center"), -1e7, 1e7)
            radius = self.number(self.required(s, kp, "radius"), (*kp, "radius"), 0.0, 1e7, lo_open=True)
            out.append(Sphere(center, radius, self.material_ref(s, kp, index)))
        return out

    def planes(self, top: dict[str, object], index: _Index) -> list[Plane]:
        out: list[Plane] = []
        for kp, p in self.array_of_tables(top, "planes", _PLANE_KEYS):
            n = np.array(self.vec3(self.required(p, kp, "normal"), (*kp, "normal"), -1e6, 1e6), np.float64)
            norm = float(np.linalg.norm(n))
            if norm < 1e-9:
                self.fail((*kp, "normal"), "must not be the zero vector")
            offset = self.number(p.get("offset", 0.0), (*kp, "offset"), -1e7, 1e7)
            unit = n / norm
            out.append(
                Plane(
                    (float(unit[0]), float(unit[1]), float(unit[2])), offset, self.material_ref(p, kp, index)
                )
            )
        return out

    def boxes(self, top: dict[str, object], index: _Index) -> list[Box]:
        out: list[Box] = []
        for kp, b in self.array_of_tables(top, "boxes", _BOX_KEYS):
            lo = self.vec3(self.required(b, kp, "min"), (*kp, "min"), -1e7, 1e7)
            hi = self.vec3(self.required(b, kp, "max"), (*kp, "max"), -1e7, 1e7)
            if not all(h > low for low, h in zip(lo, hi, strict=True)):
                self.fail((*kp, "max"), f"must be greater than min in every axis (min {lo}, max {hi})")
            out.append(Box(lo, hi, self.material_ref(b, kp, index)))
        return out

    def lights(self, top: dict[str, object]) -> list[Light]:
        out: list[Light] = []
        for kp, li in self.array_of_tables(top, "lights", _LIGHT_KEYS):
            ltype = self.string(self.required(li, kp, "type"), (*kp, "type"), LIGHT_TYPES)
            if ltype == "directional":
                if "position" in li:
                    self.fail((*kp, "position"), "a directional light has a direction, not a position")
                d = np.array(self.vec3(self.required(li, kp, "direction"), (*kp, "direction"), -1e6, 1e6))
                norm = float(np.linalg.norm(d))
                if norm < 1e-9:
                    self.fail((*kp, "direction"), "must not be the zero vector")
                vector = (float(d[0] / norm), float(d[1] / norm), float(d[2] / norm))
            else:
                if "direction" in li:
                    self.fail((*kp, "direction"), "a point light has a position, not a direction")
                vector = self.vec3(self.required(li, kp, "position"), (*kp, "position"), -1e7, 1e7)
            color = self.color(li.get("color", [1.0, 1.0, 1.0]), (*kp, "color"))
            intensity = self.number(li.get("intensity", 1.0), (*kp, "intensity"), 0.0, 1e6)
            shadows = self.boolean(li.get("shadows", False), (*kp, "shadows"))
            radiance = (color[0] * intensity, color[1] * intensity, color[2] * intensity)
            out.append(Light(ltype, vector, radiance, shadows))
        return out

    def meshes(
        self,
        top: dict[str, object],
        materials: list[Material],
        index: _Index,
        textures: list[NDArray[np.float32]],
        viewer: Vec3,
    ) -> list[SceneMesh]:
        """``[[mesh]]`` entries: files resolved next to the scene file, loaded, transformed, validated.
        What a loader skipped (a missing .mtl, per-vertex colours, a texture) is logged, one line a mesh."""
        out: list[SceneMesh] = []
        for i, (kp, m) in enumerate(self.array_of_tables(top, "mesh", _MESH_KEYS)):
            if "file" not in m:
                self.fail((*kp, "file"), "missing (a .glb, .gltf or .obj path, relative to the scene file)")
            rel = self.string(m["file"], (*kp, "file"))
            file = (self.path.parent / rel) if not Path(rel).is_absolute() else Path(rel)
            transform = self.mesh_transform(m, kp)
            try:
                data = load_mesh(file, self.budget)
            except MeshError as exc:
                self.fail((*kp, "file"), f"cannot use the mesh: {exc}")
            if "fit" in m:
                transform = self.fit(m, kp, data, viewer)
            try:
                data = data.transformed(transform)
            except MeshError as exc:
                self.fail((*kp, "fit" if "fit" in m else "scale"), f"cannot place the mesh: {exc}")
            lost = {k: n for k, n in data.skipped.items() if k != SKIP_DEGENERATE}  # those: never seen
            if lost:
                what = "; ".join(f"{n} {k}" for k, n in sorted(lost.items()))
                log.warning("%s: mesh[%d] %s: skipped %s", self.path, i, rel, what)
            if "material" in m:
                tri_mat = np.full(len(data.color_index), self.material_ref(m, kp, index), np.int32)
                tri_tex = np.full(len(data.color_index), -1, np.int32)
            else:  # the file's own base colours (and textures), each a lambert material
                slots, layers = [], []
                for k, col in enumerate(data.colors):
                    slots.append(len(materials))
                    materials.append(Material(name=f"mesh[{i}].color[{k}]", type="lambert", color=col))
                    tex = data.textures[k] if k < len(data.textures) else None
                    layers.append(-1 if tex is None else len(textures))
                    if tex is not None:
                        textures.append(tex)
                tri_mat = np.asarray(slots, np.int32)[data.color_index]
                tri_tex = np.asarray(layers, np.int32)[data.color_index]
            out.append(SceneMesh(str(file), data, tri_mat, tri_tex))
        return out

    def fit(self, m: dict[str, object], kp: KeyPath, data: MeshData, viewer: Vec3) -> NDArray[np.float64]:
        """``fit = SIZE``: the model (rotated by ``rotate_deg``) scaled to SIZE metres on its largest side,
        centred at ``translate`` (default: FIT_DISTANCE x SIZE in front of the viewer, along -z)."""
        if "scale" in m:
            self.fail((*kp, "fit"), "give fit or scale, not both (fit chooses the scale)")
        size = self.number(m["fit"], (*kp, "fit"), 0.0, 1e6, lo_open=True)
        rot = self.vec3(m.get("rotate_deg", [0.0, 0.0, 0.0]), (*kp, "rotate_deg"), -3600.0, 3600.0)
        default = [viewer[0], viewer[1], viewer[2] - FIT_DISTANCE * size]
        centre = np.array(self.vec3(m.get("translate", default), (*kp, "translate"), -1e7, 1e7))
        try:
            return fit_matrix(data, _transform(np.zeros(3), rot, np.ones(3)), size, centre)
        except MeshError as exc:
            self.fail((*kp, "fit"), f"cannot fit the mesh: {exc}")

    def mesh_transform(self, m: dict[str, object], kp: KeyPath) -> NDArray[np.float64]:
        """A ``[[mesh]]`` entry's 4x4 transform from its translate, rotate_deg and scale."""
        translate = np.array(self.vec3(m.get("translate", [0.0, 0.0, 0.0]), (*kp, "translate"), -1e7, 1e7))
        rot = self.vec3(m.get("rotate_deg", [0.0, 0.0, 0.0]), (*kp, "rotate_deg"), -3600.0, 3600.0)
        sc = m.get("scale", 1.0)
        if isinstance(sc, list):
            scale = np.array(self.vec3(sc, (*kp, "scale"), -1e7, 1e7))
        else:
            scale = np.full(3, self.number(sc, (*kp, "scale"), -1e7, 1e7))
        if np.any(np.abs(scale) < 1e-12):
            self.fail((*kp, "scale"), f"must not be zero in any axis, got {scale.tolist()}")
        return _transform(translate, rot, scale)


def _transform(
    translate: NDArray[np.float64], rotate_deg: Vec3, scale: NDArray[np.float64]
) -> NDArray[np.float64]:
    """4x4 matrix T * Rz * Ry * Rx * S: scale, then rotate about x, y, z (degrees), then translate."""
    m = np.diag([*scale, 1.0])
    for axis, deg in enumerate(rotate_deg):
        c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
        i, j = [(1, 2), (2, 0), (0, 1)][axis]
        r = np.eye(4)
        r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
        m = r @ m
    m[:3, 3] = translate
    return m


def parse_scene(text: str, path: str | Path = "<string>", limits: MeshLimits | None = None) -> Scene:
    """Parse and validate scene TOML text; ``path`` names it in errors and is where mesh files are
    found; ``limits`` bound what its meshes may cost (MeshLimits' defaults when None)."""
    path = Path(path)
    doc = parse_toml(text, str(path), lambda src, line, key, reason: SceneError(path, line, key, reason))
    return _Parser(path, text, limits).parse(doc)


#: A scene file larger than this is refused before it is read (the bundled ones are a few KiB).
SCENE_MAX_BYTES = 1 << 20


def load_scene(path: str | Path, limits: MeshLimits | None = None) -> Scene:
    """Load a scene file completely or raise SceneError (file, line, key); never a partial scene. The
    file is read under the safe-file rule (riftd.core.paths.read_regular_file, SCENE_MAX_BYTES)."""
    path = Path(path)
    try:
        text = paths.read_regular_file(path, SCENE_MAX_BYTES, "scene file").decode("utf-8")
    except paths.UnsafePathError as exc:
        why = "no such scene file" if exc.errno == errno.ENOENT else str(exc.strerror)
        raise SceneError(path, 0, "", why) from None
    except UnicodeDecodeError as exc:
        raise SceneError(path, 0, "", f"not UTF-8 (byte {exc.start}: {exc.reason})") from None
    try:
        return parse_scene(text, path, limits)
    except OverflowError as exc:  # a number of hundreds of digits where a float belongs
        raise SceneError(path, 0, "", f"a number is out of range ({exc})") from None
