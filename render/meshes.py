"""Triangle meshes from files: glTF 2.0 (.glb, .gltf + .bin or data URIs) and Wavefront OBJ.

glTF is read with pygltflib (the container, JSON and binary chunk); accessors, node transforms and
materials are decoded here with numpy so every refusal can name the node, mesh and primitive it is about.
OBJ is a line format, parsed here so errors name the line. A file is loaded completely or refused with
``MeshError`` (file, where, why): no partial mesh, no NaN/Inf vertex (refused with its index).

Only what the raycaster draws is kept: positions, per-vertex normals (face normals where the file has
none), one base colour per triangle (glTF ``baseColorFactor``, OBJ ``Kd`` from its .mtl) and the glTF
base colour texture with its ``TEXCOORD_0`` coordinates (decoded with Pillow, converted from sRGB to
linear). What is skipped on purpose (point and line primitives, textures on other UV sets or without
coordinates) is counted in ``MeshData.skipped``.
"""

from __future__ import annotations

import base64
import math
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import NoReturn

import numpy as np

# glTF 2.0 spec, 3.6.2.2 "Accessor Data Types" and 3.7.2.1 "Primitive mode".
_COMPONENT = {
    5120: np.int8,
    5121: np.uint8,
    5122: np.int16,
    5123: np.uint16,
    5125: np.uint32,
    5126: np.float32,
}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_TRIANGLES, _STRIP, _FAN = 4, 5, 6
# Extensions that change how geometry is stored; a file that requires one cannot be read correctly here.
_UNSUPPORTED_EXT = ("KHR_draco_mesh_compression", "EXT_meshopt_compression", "KHR_mesh_quantization")


class MeshError(ValueError):
    """A mesh file that cannot be used: ``path``, ``where`` (node/mesh/primitive, accessor or line) and why."""

    def __init__(self, path: str | Path, where: str, message: str):
        self.path = str(path)
        self.where = where
        super().__init__(f"{self.path}: {where}: {message}" if where else f"{self.path}: {message}")


@dataclass(frozen=True)
class MeshData:
    """One file's triangles after its own node transforms (the scene's transform is applied later).

    ``triangles`` float64 [N, 3, 3] (triangle, vertex, xyz); ``normals`` float64 [N, 3, 3] unit per-vertex
    normals; ``color_index`` int32 [N] into ``colors`` (linear rgb base colours, one per file material).
    ``textures`` (aligned with ``colors``): a linear rgb float32 [H, W, 3] base colour texture, or None;
    ``uvs`` float64 [N, 3, 2] texture coordinates (None: the file has none).
    """

    path: str
    triangles: np.ndarray
    normals: np.ndarray
    color_index: np.ndarray
    colors: tuple[tuple[float, float, float], ...]
    skipped: dict[str, int] = field(default_factory=dict)
    textures: tuple[np.ndarray | None, ...] = ()
    uvs: np.ndarray | None = None

    @property
    def degenerate(self) -> int:
        """Zero-area triangles (kept: the intersection test never reports a hit on them)."""
        e1 = self.triangles[:, 1] - self.triangles[:, 0]
        e2 = self.triangles[:, 2] - self.triangles[:, 0]
        return int(np.count_nonzero(np.linalg.norm(np.cross(e1, e2), axis=1) == 0.0))

    def transformed(self, matrix: np.ndarray) -> MeshData:
        """The same mesh under a 4x4 affine transform (normals by the inverse transpose)."""
        return _apply(self, np.asarray(matrix, dtype=np.float64))


def load_mesh(path: str | Path) -> MeshData:
    """Load a .glb / .gltf / .obj file completely or raise MeshError."""
    path = Path(path)
    if not path.is_file():
        raise MeshError(path, "", "no such mesh file")
    suffix = path.suffix.lower()
    if suffix in (".glb", ".gltf"):
        return _GltfReader(path).read()
    if suffix == ".obj":
        return _read_obj(path)
    raise MeshError(
        path, "", f"unsupported mesh format {suffix or '(no suffix)'!r} (use .glb, .gltf or .obj)"
    )


# ------------------------------------------------------------------------------------------- helpers


def face_normals(tris: np.ndarray) -> np.ndarray:
    """Unit face normals [N, 3]; (0, 0, 0) for zero-area triangles (no direction to give)."""
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def _unit_or(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(v, axis=-1, keepdims=True)
    ok = np.isfinite(length) & (length > 1e-30)
    return np.where(ok, v / np.where(ok, length, 1.0), fallback)


def _apply(mesh: MeshData, m: np.ndarray) -> MeshData:
    lin, t = m[:3, :3], m[:3, 3]
    tris = mesh.triangles @ lin.T + t
    det = float(np.linalg.det(lin))
    if not math.isfinite(det) or abs(det) < 1e-300:
        raise MeshError(mesh.path, "transform", "is singular (a zero scale flattens the mesh)")
    nrm = _unit_or(mesh.normals @ np.linalg.inv(lin), face_normals(tris)[:, None, :])
    return MeshData(
        mesh.path, tris, nrm, mesh.color_index, mesh.colors, dict(mesh.skipped), mesh.textures, mesh.uvs
    )


def _check_finite(path: Path, where: str, what: str, a: np.ndarray) -> None:
    bad = ~np.isfinite(a).all(axis=-1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise MeshError(path, where, f"{what} {i} is not finite ({a[i].tolist()}); {int(bad.sum())} in all")


def _finish(
    path: Path,
    tris: np.ndarray,
    nrm: np.ndarray | None,
    color_index,
    colors,
    skipped,
    textures: tuple[np.ndarray | None, ...] = (),
    uvs: np.ndarray | None = None,
) -> MeshData:
    fn = face_normals(tris)[:, None, :].repeat(3, axis=1)
    nrm = fn if nrm is None else _unit_or(nrm, fn)
    textured = any(t is not None for t in textures)
    return MeshData(
        str(path),
        tris,
        nrm,
        np.asarray(color_index, np.int32),
        tuple(colors),
        {k: v for k, v in skipped.items() if v},
        tuple(textures) if textured else (),
        uvs if textured else None,
    )


def srgb_to_linear(rgb8: np.ndarray) -> np.ndarray:
    """8-bit sRGB to linear float32 (IEC 61966-2-1 transfer function)."""
    c = rgb8.astype(np.float32) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


# ------------------------------------------------------------------------------------------------- glTF


def _node_matrix(node) -> np.ndarray:
    """A node's local transform: ``matrix`` (column-major) or T * R * S (glTF 2.0 spec 3.5.3)."""
    if node.matrix is not None:
        return np.asarray(node.matrix, dtype=np.float64).reshape(4, 4).T
    m = np.eye(4)
    if node.scale is not None:
        m = np.diag([*np.asarray(node.scale, np.float64), 1.0]) @ m
    if node.rotation is not None:
        x, y, z, w = np.asarray(node.rotation, dtype=np.float64)
        n = math.sqrt(x * x + y * y + z * z + w * w)
        if n > 1e-12:
            x, y, z, w = x / n, y / n, z / n, w / n
            r = np.eye(4)
            r[:3, :3] = [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
            m = r @ m
    if node.translation is not None:
        t = np.eye(4)
        t[:3, 3] = np.asarray(node.translation, np.float64)
        m = t @ m
    return m


class _GltfReader:
    def __init__(self, path: Path):
        import pygltflib  # glTF container/JSON parsing (the `mesh` extra)

        self.path = path
        try:
            self.gltf = pygltflib.GLTF2().load(str(path))
        except Exception as exc:  # pygltflib raises whatever its JSON/struct decoding hits
            raise MeshError(path, "", f"not a readable glTF 2.0 file ({type(exc).__name__}: {exc})") from None
        if self.gltf is None:
            raise MeshError(path, "", "not a readable glTF 2.0 file")
        self._buffers: dict[int, bytes] = {}
        self.skipped = {
            "point/line primitives": 0,
            "base colour textures without TEXCOORD_0 (factor used)": 0,
        }
        self._images: dict[int, np.ndarray] = {}

    def fail(self, where: str, message: str) -> NoReturn:
        raise MeshError(self.path, where, message)

    def buffer(self, i: int, where: str) -> bytes:
        if i in self._buffers:
            return self._buffers[i]
        bufs = self.gltf.buffers or []
        if not 0 <= i < len(bufs):
            self.fail(where, f"buffer {i} does not exist ({len(bufs)} buffers)")
        uri = bufs[i].uri
        if uri is None:
            data = self.gltf.binary_blob()
            if data is None:
                self.fail(f"buffer {i}", "has no uri and the file has no binary chunk")
        elif uri.startswith("data:"):
            try:
                data = base64.b64decode(uri.split(",", 1)[1], validate=True)
            except (ValueError, IndexError) as exc:
                self.fail(f"buffer {i}", f"bad data URI ({exc})")
        else:
            file = self.path.parent / urllib.parse.unquote(uri)
            try:
                data = file.read_bytes()
            except OSError as exc:
                self.fail(f"buffer {i}", f"cannot read {file}: {exc.strerror or exc}")
        if len(data) < (bufs[i].byteLength or 0):
            self.fail(f"buffer {i}", f"holds {len(data)} bytes, byteLength says {bufs[i].byteLength}")
        self._buffers[i] = data
        return data

    def accessor(self, index: int, where: str, widths: tuple[int, ...]) -> np.ndarray:
        accs = self.gltf.accessors or []
        if not 0 <= index < len(accs):
            self.fail(where, f"accessor {index} does not exist ({len(accs)} accessors)")
        a = accs[index]
        where = f"{where}, accessor {index}"
        if a.sparse is not None:
            self.fail(where, "sparse accessors are not supported")
        if a.componentType not in _COMPONENT:
            self.fail(where, f"unknown componentType {a.componentType}")
        width = _WIDTH.get(a.type or "", 0)
        if width not in widths:
            self.fail(where, f"type {a.type!r} where {'/'.join(f'{w}-component' for w in widths)} is needed")
        dtype = np.dtype(_COMPONENT[a.componentType]).newbyteorder("<")
        count = int(a.count or 0)
        if a.bufferView is None:
            return np.zeros((count, width), dtype)  # spec: no bufferView means all zeros
        views = self.gltf.bufferViews or []
        if not 0 <= a.bufferView < len(views):
            self.fail(where, f"bufferView {a.bufferView} does not exist")
        v = views[a.bufferView]
        data = self.buffer(v.buffer, f"{where}, bufferView {a.bufferView}")
        elem = dtype.itemsize * width
        stride = v.byteStride or elem
        start = (v.byteOffset or 0) + (a.byteOffset or 0)
        end_view = (v.byteOffset or 0) + v.byteLength
        need = start + (count - 1) * stride + elem if count else start
        if stride < elem or need > end_view or end_view > len(data):
            self.fail(
                where, f"reads bytes {start}..{need} outside its bufferView/buffer ({end_view}, {len(data)})"
            )
        if count == 0:
            return np.zeros((0, width), dtype)
        raw = np.ndarray((count, width), dtype, buffer=data, offset=start, strides=(stride, dtype.itemsize))
        out = raw.astype(np.float64 if dtype.kind == "f" or a.normalized else np.int64)
        if a.normalized and dtype.kind in "iu":
            out = np.maximum(out / float(2 ** (8 * dtype.itemsize - (dtype.kind == "i")) - 1), -1.0)
        return out

    def read(self) -> MeshData:
        g = self.gltf
        required = [e for e in (g.extensionsRequired or []) if e in _UNSUPPORTED_EXT]
        if required:
            self.fail("extensionsRequired", f"unsupported extension {required[0]}")
        if not g.meshes:
            self.fail("", "has no meshes")
        nodes = g.nodes or []
        instances: list[tuple[int, int, np.ndarray]] = []  # (node, mesh, world matrix)
        if g.scenes:
            si = g.scene if g.scene is not None else 0
            if not 0 <= si < len(g.scenes):
                self.fail("scene", f"scene {si} does not exist")
            roots = list(g.scenes[si].nodes or [])
            stack: list[tuple[int, np.ndarray, tuple[int, ...]]] = [
                (r, np.eye(4), (r,)) for r in reversed(roots)
            ]
            while stack:
                ni, parent, chain = stack.pop()
                if not 0 <= ni < len(nodes):
                    self.fail(f"node {ni}", f"does not exist ({len(nodes)} nodes)")
                node = nodes[ni]
                m = parent @ _node_matrix(node)
                if not np.isfinite(m).all():
                    self.fail(f"node {ni}", "transform is not finite")
                if node.mesh is not None:
                    instances.append((ni, node.mesh, m))
                for c in reversed(node.children or []):
                    if c in chain:
                        self.fail(f"node {ni}", f"child {c} makes a cycle")
                    stack.append((c, m, (*chain, c)))
        else:  # no scene: the spec allows meshes that are not placed; draw each once, untransformed
            instances = [(-1, mi, np.eye(4)) for mi in range(len(g.meshes))]
        tris, nrms, cidx, uvs = [], [], [], []
        colors: list[tuple[float, float, float]] = []
        textures: list[np.ndarray | None] = []
        color_of: dict[tuple[int, bool], int] = {}
        for ni, mi, m in instances:
            if not 0 <= mi < len(g.meshes):
                self.fail(f"node {ni}", f"mesh {mi} does not exist ({len(g.meshes)} meshes)")
            for pi, prim in enumerate(g.meshes[mi].primitives or []):
                where = f"{'' if ni < 0 else f'node {ni}, '}mesh {mi}, primitive {pi}"
                t, n, uv = self.primitive(prim, where)
                if t is None:
                    continue
                if n is None:
                    n = face_normals(t)[:, None, :].repeat(3, axis=1)
                part = _apply(
                    MeshData(str(self.path), t, n, np.zeros(len(t), np.int32), ((1.0, 1.0, 1.0),)), m
                )
                mat = -1 if prim.material is None else int(prim.material)
                key = (mat, uv is not None)
                if key not in color_of:
                    color_of[key] = len(colors)
                    rgb, tex = self.base_color(mat, where, uv is not None)
                    colors.append(rgb)
                    textures.append(tex)
                tris.append(part.triangles)
                nrms.append(part.normals)
                uvs.append(uv if uv is not None else np.zeros((len(t), 3, 2)))
                cidx.append(np.full(len(t), color_of[key], np.int32))
        if not tris or sum(len(t) for t in tris) == 0:
            self.fail("", "has no triangles in its scene")
        return _finish(
            self.path,
            np.concatenate(tris),
            np.concatenate(nrms),
            np.concatenate(cidx),
            colors,
            self.skipped,
            tuple(textures),
            np.concatenate(uvs),
        )

    def base_color(
        self, mat: int, where: str, has_uv: bool
    ) -> tuple[tuple[float, float, float], np.ndarray | None]:
        """(linear rgb factor, linear texture or None) of a material."""
        if mat < 0:
            return (1.0, 1.0, 1.0), None  # spec default material
        mats = self.gltf.materials or []
        if mat >= len(mats):
            self.fail(where, f"material {mat} does not exist ({len(mats)} materials)")
        pbr = mats[mat].pbrMetallicRoughness
        if pbr is None:
            return (1.0, 1.0, 1.0), None
        f = pbr.baseColorFactor or [1.0, 1.0, 1.0, 1.0]
        if len(f) != 4 or not all(isinstance(v, int | float) and math.isfinite(v) and 0 <= v <= 1 for v in f):
            self.fail(f"material {mat}", f"baseColorFactor must be 4 numbers in [0, 1], got {f!r}")
        tex = None
        info = pbr.baseColorTexture
        if info is not None:
            if not has_uv or (info.texCoord or 0) != 0:
                self.skipped["base colour textures without TEXCOORD_0 (factor used)"] += 1
            else:
                tex = self.texture(int(info.index), f"material {mat}")
        return (float(f[0]), float(f[1]), float(f[2])), tex

    def texture(self, index: int, where: str) -> np.ndarray:
        from io import BytesIO

        from PIL import Image, UnidentifiedImageError

        texs = self.gltf.textures or []
        if not 0 <= index < len(texs) or texs[index].source is None:
            self.fail(where, f"texture {index} does not exist or has no image")
        src = int(texs[index].source)
        if src in self._images:
            return self._images[src]
        imgs = self.gltf.images or []
        if not 0 <= src < len(imgs):
            self.fail(f"texture {index}", f"image {src} does not exist ({len(imgs)} images)")
        im = imgs[src]
        where = f"image {src}"
        if im.bufferView is not None:
            views = self.gltf.bufferViews or []
            if not 0 <= im.bufferView < len(views):
                self.fail(where, f"bufferView {im.bufferView} does not exist")
            v = views[im.bufferView]
            data = self.buffer(v.buffer, where)
            start = v.byteOffset or 0
            blob = data[start : start + v.byteLength]
        elif im.uri and im.uri.startswith("data:"):
            try:
                blob = base64.b64decode(im.uri.split(",", 1)[1], validate=True)
            except (ValueError, IndexError) as exc:
                self.fail(where, f"bad data URI ({exc})")
        elif im.uri:
            try:
                blob = (self.path.parent / urllib.parse.unquote(im.uri)).read_bytes()
            except OSError as exc:
                self.fail(where, f"cannot read {im.uri}: {exc.strerror or exc}")
        else:
            self.fail(where, "has neither a bufferView nor a uri")
        try:
            with Image.open(BytesIO(blob)) as pil:
                rgb = np.asarray(pil.convert("RGB"))
        except (UnidentifiedImageError, OSError, ValueError) as exc:
            self.fail(where, f"not a readable image ({exc})")
        self._images[src] = srgb_to_linear(rgb)
        return self._images[src]

    def primitive(self, prim, where: str) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        mode = _TRIANGLES if prim.mode is None else prim.mode
        if mode not in (_TRIANGLES, _STRIP, _FAN):
            self.skipped["point/line primitives"] += 1
            return None, None, None
        attrs = prim.attributes
        pos_i = getattr(attrs, "POSITION", None)
        if pos_i is None:
            self.fail(where, "has no POSITION attribute")
        pos = self.accessor(pos_i, where, (3,))
        _check_finite(self.path, where, "vertex", pos)
        nrm = None
        nrm_i = getattr(attrs, "NORMAL", None)
        if nrm_i is not None:
            nrm = self.accessor(nrm_i, where, (3,))
            if len(nrm) != len(pos):
                self.fail(where, f"NORMAL has {len(nrm)} entries for {len(pos)} vertices")
            _check_finite(self.path, where, "normal", nrm)
        uv = None
        uv_i = getattr(attrs, "TEXCOORD_0", None)
        if uv_i is not None:
            uv = self.accessor(uv_i, where, (2,))
            if len(uv) != len(pos):
                self.fail(where, f"TEXCOORD_0 has {len(uv)} entries for {len(pos)} vertices")
            _check_finite(self.path, where, "texture coordinate", uv)
        if prim.indices is not None:
            idx = self.accessor(prim.indices, where, (1,))[:, 0]
            if idx.dtype.kind == "f":
                self.fail(where, "indices must be an unsigned integer accessor")
        else:
            idx = np.arange(len(pos), dtype=np.int64)
        if len(idx) and (idx.min() < 0 or idx.max() >= len(pos)):
            bad = int(np.flatnonzero((idx < 0) | (idx >= len(pos)))[0])
            self.fail(where, f"index {bad} is {int(idx[bad])}, outside the {len(pos)} vertices")
        if mode == _TRIANGLES:
            faces = idx[: len(idx) // 3 * 3].reshape(-1, 3)
        elif mode == _STRIP:
            k = np.arange(max(len(idx) - 2, 0))
            even = (k % 2) == 0
            faces = np.stack(
                [idx[k], np.where(even, idx[k + 1], idx[k + 2]), np.where(even, idx[k + 2], idx[k + 1])], 1
            )
        else:
            k = np.arange(1, max(len(idx) - 1, 1))
            faces = np.stack([np.full(len(k), idx[0] if len(idx) else 0), idx[k], idx[k + 1]], 1)
        if len(faces) == 0:
            return np.zeros((0, 3, 3)), None, None
        return pos[faces], None if nrm is None else nrm[faces], None if uv is None else uv[faces]


# -------------------------------------------------------------------------------------------------- OBJ


def _obj_index(token: str, count: int, path: Path, line: int, what: str) -> int:
    try:
        i = int(token)
    except ValueError:
        raise MeshError(path, f"line {line}", f"{what} index {token!r} is not an integer") from None
    j = i - 1 if i > 0 else count + i  # OBJ: 1-based, negative counts back from the last one
    if i == 0 or not 0 <= j < count:
        raise MeshError(path, f"line {line}", f"{what} index {i} is outside the {count} defined so far")
    return j


def _read_mtl(path: Path, skipped: dict[str, int]) -> dict[str, tuple[float, float, float]]:
    colors: dict[str, tuple[float, float, float]] = {}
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


def _read_obj(path: Path) -> MeshData:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MeshError(path, "", f"cannot read: {exc}") from None
    verts: list[tuple[float, float, float]] = []
    normals: list[tuple[float, float, float]] = []
    n_tex = 0
    faces: list[tuple[int, int, int]] = []
    face_nrm: list[tuple[int, int, int]] = []  # -1: no normal given
    face_col: list[int] = []
    mtl: dict[str, tuple[float, float, float]] = {}
    skipped: dict[str, int] = {}
    colors: list[tuple[float, float, float]] = [(1.0, 1.0, 1.0)]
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
    return _finish(path, tris, nrm, face_col, colors, skipped)


# ------------------------------------------------------------------------------------------ generators


def generated_mesh(n_triangles: int, radius: float = 1.0, bumps: float = 0.15, seed: int = 0) -> MeshData:
    """A closed bumpy sphere of about ``n_triangles`` triangles (a latitude/longitude grid, 2 per quad).

    The benchmark's and the tests' scalable mesh: no file needed, deterministic for a seed.
    """
    rows = max(2, round(math.sqrt(n_triangles / 4)))
    cols = max(3, round(n_triangles / (2 * rows)))
    rng = np.random.default_rng(seed)
    k = rng.integers(2, 9, size=(3, 2))
    th = np.linspace(0.0, math.pi, rows + 1)[:, None]
    ph = np.linspace(0.0, 2 * math.pi, cols + 1)[None, :]
    r = radius * (
        1.0
        + bumps * (np.sin(k[0, 0] * th) * np.cos(k[0, 1] * ph) + 0.5 * np.sin(k[1, 0] * th + k[1, 1] * ph))
    )
    p = np.stack([r * np.sin(th) * np.cos(ph), r * np.cos(th), r * np.sin(th) * np.sin(ph)], axis=-1)
    a, b = p[:-1, :-1], p[:-1, 1:]
    c, d = p[1:, :-1], p[1:, 1:]
    tris = np.concatenate(
        [np.stack([a, c, b], -2).reshape(-1, 3, 3), np.stack([b, c, d], -2).reshape(-1, 3, 3)]
    )
    return _finish(
        Path(f"<generated {len(tris)} triangles>"),
        tris,
        None,
        np.zeros(len(tris), np.int32),
        [(0.8, 0.8, 0.8)],
        {},
    )


def write_glb(
    path: str | Path,
    parts: list[tuple[str, np.ndarray, tuple[float, float, float]]],
    textures: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
) -> None:
    """Write triangle soups ``(name, triangles [N, 3, 3], base colour)`` as one glTF 2.0 binary file.

    Each part becomes a mesh with one indexed primitive (shared vertices merged) and its own material.
    ``textures``: part index -> (uvs [N, 3, 2], sRGB uint8 image [H, W, 3]) for a base colour texture.
    """
    from io import BytesIO

    import pygltflib
    from PIL import Image

    blob = bytearray()
    gltf = pygltflib.GLTF2(asset=pygltflib.Asset(version="2.0", generator="riftd.render.meshes"))
    gltf.scenes = [pygltflib.Scene(nodes=list(range(len(parts))))]
    gltf.scene = 0

    def add(array: np.ndarray, target: int, kind: str, ctype: int, minmax: bool) -> int:
        data = np.ascontiguousarray(array).tobytes()
        while len(blob) % 4:
            blob.append(0)
        gltf.bufferViews.append(
            pygltflib.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data), target=target)
        )
        blob.extend(data)
        acc = pygltflib.Accessor(
            bufferView=len(gltf.bufferViews) - 1, componentType=ctype, count=len(array), type=kind
        )
        if minmax:
            acc.min = array.min(axis=0).tolist()
            acc.max = array.max(axis=0).tolist()
        gltf.accessors.append(acc)
        return len(gltf.accessors) - 1

    for i, (name, tris, color) in enumerate(parts):
        tex = (textures or {}).get(i)
        flat = np.asarray(tris, np.float32).reshape(-1, 3)
        if tex is not None:
            flat = np.concatenate([flat, np.asarray(tex[0], np.float32).reshape(-1, 2)], axis=1)
        verts, inverse = np.unique(flat, axis=0, return_inverse=True)
        pos = add(np.ascontiguousarray(verts[:, :3]), pygltflib.ARRAY_BUFFER, "VEC3", 5126, True)
        ind = add(
            inverse.reshape(-1).astype(np.uint32), pygltflib.ELEMENT_ARRAY_BUFFER, "SCALAR", 5125, False
        )
        pbr = pygltflib.PbrMetallicRoughness(baseColorFactor=[*color, 1.0])
        attrs = pygltflib.Attributes(POSITION=pos)
        if tex is not None:
            attrs.TEXCOORD_0 = add(
                np.ascontiguousarray(verts[:, 3:]), pygltflib.ARRAY_BUFFER, "VEC2", 5126, False
            )
            png = BytesIO()
            Image.fromarray(np.asarray(tex[1], np.uint8)).save(png, format="PNG")
            data = png.getvalue()
            while len(blob) % 4:
                blob.append(0)
            gltf.bufferViews.append(
                pygltflib.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data))
            )
            blob.extend(data)
            gltf.images.append(pygltflib.Image(bufferView=len(gltf.bufferViews) - 1, mimeType="image/png"))
            gltf.textures.append(pygltflib.Texture(source=len(gltf.images) - 1))
            pbr.baseColorTexture = pygltflib.TextureInfo(index=len(gltf.textures) - 1)
        gltf.materials.append(pygltflib.Material(name=name, pbrMetallicRoughness=pbr))
        prim = pygltflib.Primitive(attributes=attrs, indices=ind, material=i)
        gltf.meshes.append(pygltflib.Mesh(name=name, primitives=[prim]))
        gltf.nodes.append(pygltflib.Node(name=name, mesh=i))
    gltf.buffers = [pygltflib.Buffer(byteLength=len(blob))]
    gltf.set_binary_blob(bytes(blob))
    gltf.save_binary(str(path))


def _grid_tris(p: np.ndarray) -> np.ndarray:
    """Two triangles per cell of a [rows + 1, cols + 1, 3] point grid."""
    a, b, c, d = p[:-1, :-1], p[:-1, 1:], p[1:, :-1], p[1:, 1:]
    return np.concatenate(
        [np.stack([a, c, b], -2).reshape(-1, 3, 3), np.stack([b, c, d], -2).reshape(-1, 3, 3)]
    )


def box_triangles(lo, hi) -> np.ndarray:
    """The 12 triangles of an axis-aligned box."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    c = np.array([[(hi if (i >> k) & 1 else lo)[k] for k in range(3)] for i in range(8)])
    quads = [(0, 2, 6, 4), (1, 5, 7, 3), (0, 4, 5, 1), (2, 3, 7, 6), (0, 1, 3, 2), (4, 6, 7, 5)]
    return np.array([[c[q[0]], c[q[i]], c[q[i + 1]]] for q in quads for i in (1, 2)])


def lathe_triangles(profile: np.ndarray, segments: int, centre) -> np.ndarray:
    """A surface of revolution about the vertical through ``centre``: ``profile`` [k, 2] of (radius, height)."""
    ph = np.linspace(0.0, 2 * math.pi, segments + 1)[None, :]
    r, y = profile[:, 0:1], profile[:, 1:2]
    p = np.stack([r * np.cos(ph), np.broadcast_to(y, (len(profile), segments + 1)), r * np.sin(ph)], -1)
    return _grid_tris(p) + np.asarray(centre, np.float64)


def torus_knot_triangles(
    p: int, q: int, size: float, tube: float, n_along: int, n_around: int, centre
) -> np.ndarray:
    """A tube around the (p, q) torus knot (Frenet frame; the knot's curvature never vanishes)."""
    t = np.linspace(0.0, 2 * math.pi, n_along + 1)

    def curve(t: np.ndarray) -> np.ndarray:
        rr = 2.0 + np.cos(q * t)
        return size / 3.0 * np.stack([rr * np.cos(p * t), np.sin(q * t), rr * np.sin(p * t)], -1)

    h = 1e-4
    c = curve(t)
    d1 = (curve(t + h) - curve(t - h)) / (2 * h)
    d2 = (curve(t + h) - 2 * c + curve(t - h)) / (h * h)
    tang = d1 / np.linalg.norm(d1, axis=1, keepdims=True)
    nrm = d2 - (d2 * tang).sum(1, keepdims=True) * tang
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    bin_ = np.cross(tang, nrm)
    a = np.linspace(0.0, 2 * math.pi, n_around + 1)[None, :, None]
    pts = c[:, None, :] + tube * (np.cos(a) * nrm[:, None, :] + np.sin(a) * bin_[:, None, :])
    return _grid_tris(pts) + np.asarray(centre, np.float64)


def furniture_parts() -> list[tuple[str, np.ndarray, tuple[float, float, float]]]:
    """The bundled mesh scene's model (configs/scenes/models/furniture.glb): a table with a vase, two
    chairs, a torus knot on a plinth and a bumpy sculpture. Metres, y up, the viewer at the origin."""
    parts: list[tuple[str, np.ndarray, tuple[float, float, float]]] = []
    wood = (0.55, 0.36, 0.2)
    top = box_triangles((-0.7, 0.72, -2.5), (0.7, 0.77, -1.6))
    legs = [
        box_triangles((x - 0.03, 0.0, z - 0.03), (x + 0.03, 0.72, z + 0.03))
        for x in (-0.62, 0.62)
        for z in (-2.42, -1.68)
    ]
    parts.append(("table", np.concatenate([top, *legs]), wood))
    for name, x, facing in (("chair left", -1.15, 1.0), ("chair right", 1.15, -1.0)):
        seat = box_triangles((x - 0.22, 0.44, -2.27), (x + 0.22, 0.48, -1.83))
        bx = x - facing * 0.2
        back = box_triangles((bx - 0.02, 0.48, -2.27), (bx + 0.02, 0.95, -1.83))
        chair_legs = [
            box_triangles((x + dx - 0.02, 0.0, z - 0.02), (x + dx + 0.02, 0.44, z + 0.02))
            for dx in (-0.19, 0.19)
            for z in (-2.24, -1.86)
        ]
        parts.append((name, np.concatenate([seat, back, *chair_legs]), (0.3, 0.32, 0.4)))
    yy = np.linspace(0.0, 1.0, 48)
    radius = 0.06 + 0.05 * np.sin(math.pi * yy * 1.3) ** 2 - 0.025 * yy
    profile = np.stack([np.r_[0.0, radius, 0.0], np.r_[0.0, 0.3 * yy, 0.3]], 1)
    parts.append(("vase", lathe_triangles(profile, 96, (0.25, 0.77, -2.05)), (0.15, 0.45, 0.7)))
    parts.append(("plinth", box_triangles((-2.2, 0.0, -3.2), (-1.6, 0.8, -2.6)), (0.8, 0.78, 0.74)))
    parts.append(
        ("knot", torus_knot_triangles(2, 3, 0.45, 0.06, 600, 24, (-1.9, 1.2, -2.9)), (0.85, 0.6, 0.15))
    )
    blob = generated_mesh(20000, radius=0.35, bumps=0.12, seed=3).triangles + np.array([1.8, 0.42, -2.9])
    parts.append(("sculpture", blob, (0.7, 0.25, 0.25)))
    return parts
