"""glTF 2.0 meshes (.glb, .gltf + .bin or data URIs) into ``MeshData``.

The container comes from pygltflib (render/gltf_file.py); accessors, node transforms and materials are
decoded here with numpy, from the JSON, so every refusal can name the node, mesh and primitive it is
about, and a field of the wrong type is refused like any other bad value. Only what the raycaster draws
is kept: positions, normals, one base colour per material (``baseColorFactor``) and the base colour
texture with its ``TEXCOORD_0`` coordinates (decoded with Pillow, converted from sRGB to linear).
Point and line primitives, and textures on other UV sets or without coordinates, are counted in
``MeshData.skipped``.
"""

from __future__ import annotations

import base64
import math
import warnings
from io import BytesIO
from pathlib import Path
from typing import NoReturn

import numpy as np
from numpy.typing import NDArray
from PIL import Image, UnidentifiedImageError
from riftd.render.gltf_file import GltfFileError, read_gltf
from riftd.render.mesh_data import (
    F64,
    MeshBudget,
    MeshData,
    MeshError,
    Rgb,
    apply_transform,
    check_finite,
    check_range,
    face_normals,
    finish,
    side_file,
    srgb_to_linear,
)

from riftd.core import quat
from riftd.core.contracts import JsonObject

# glTF 2.0 spec, 3.6.2.2 "Accessor Data Types" and 3.7.2.1 "Primitive mode".
_COMPONENT: dict[int, type[np.number]] = {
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
_SKIP_PRIMS = "point/line primitives"
_SKIP_TEX = "base colour textures without TEXCOORD_0 (factor used)"
_SKIP_COLOR = "per-vertex colours (COLOR_0; the material's colour used)"
#: Texture pixels decoded at most (4096 x 4096): textures are resampled to at most 1024 a side anyway.
_MAX_IMAGE_PIXELS = 1 << 24
# glTF 2.0 spec 3.6.2.4 "Data Alignment": byteStride is a multiple of 4 in [4, 252].
_STRIDE_MIN, _STRIDE_MAX = 4, 252

#: One primitive's triangle soup: positions [N, 3, 3], normals [N, 3, 3] or None, uvs [N, 3, 2] or None.
Soup = tuple[F64, F64 | None, F64 | None]
#: An accessor's elements [count, width]: float64 (float or normalized) or int64.
Elements = NDArray[np.float64] | NDArray[np.int64]


def read_gltf_mesh(path: Path, budget: MeshBudget | None = None) -> MeshData:
    """Load a .glb / .gltf file completely or raise MeshError; every file it reads and every triangle
    it makes counts against ``budget`` (one scene's)."""
    return _GltfReader(path, budget or MeshBudget()).read()


class _GltfReader:
    def __init__(self, path: Path, budget: MeshBudget):
        self.path = path
        self.budget = budget
        data = budget.read(path, path, "", "mesh file")
        try:
            f = read_gltf(data, binary=path.suffix.lower() == ".glb")
        except GltfFileError as exc:
            raise MeshError(path, "", str(exc)) from None
        self.doc, self.blob = f.doc, f.blob
        self._buffers: dict[int, bytes] = {}
        self.skipped = {_SKIP_PRIMS: 0, _SKIP_TEX: 0, _SKIP_COLOR: 0}
        self._images: dict[int, NDArray[np.float32]] = {}

    def fail(self, where: str, message: str) -> NoReturn:
        raise MeshError(self.path, where, message)

    # ------------------------------------------------------------------------------- JSON fields
    def obj(self, v: object, where: str) -> JsonObject:
        if not isinstance(v, dict):
            self.fail(where, f"must be a JSON object, got {v!r}")
        return v

    def items(self, d: JsonObject, key: str, where: str) -> list[object]:
        """The array ``key`` of ``d`` ([] when absent)."""
        v = d.get(key)
        if v is None:
            return []
        if not isinstance(v, list):
            self.fail(where, f"{key} must be an array, got {v!r}")
        return v

    def entry(self, key: str, i: int, where: str) -> JsonObject:
        """The i-th object of the top-level array ``key`` (the caller has checked the index)."""
        return self.obj(self.items(self.doc, key, "")[i], f"{key}[{i}]")

    def count(self, key: str) -> int:
        return len(self.items(self.doc, key, ""))

    def opt_int(self, d: JsonObject, key: str, where: str) -> int | None:
        v = d.get(key)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(where, f"{key} must be an integer, got {v!r}")
        return v

    def int_(self, d: JsonObject, key: str, where: str, default: int = 0) -> int:
        v = self.opt_int(d, key, where)
        return default if v is None else v

    def numbers(self, d: JsonObject, key: str, n: int, where: str) -> list[float] | None:
        """The list of ``n`` numbers ``key`` of ``d``, None when absent."""
        v = d.get(key)
        if v is None:
            return None
        if not (isinstance(v, list) and len(v) == n and all(_is_number(x) for x in v)):
            self.fail(where, f"{key} must be {n} numbers, got {v!r}")
        return [float(x) for x in v]

    # ----------------------------------------------------------------------------- binary data
    def buffer(self, i: int, where: str) -> bytes:
        if i in self._buffers:
            return self._buffers[i]
        n = self.count("buffers")
        if not 0 <= i < n:
            self.fail(where, f"buffer {i} does not exist ({n} buffers)")
        buf = self.entry("buffers", i, f"buffer {i}")
        uri = buf.get("uri")
        if uri is None:
            if self.blob is None:
                self.fail(f"buffer {i}", "has no uri and the file has no binary chunk")
            data = self.blob
        elif not isinstance(uri, str):
            self.fail(f"buffer {i}", f"uri must be a string, got {uri!r}")
        else:
            data = self.uri_bytes(uri, f"buffer {i}")
        length = self.int_(buf, "byteLength", f"buffer {i}")
        if len(data) < length:
            self.fail(f"buffer {i}", f"holds {len(data)} bytes, byteLength says {length}")
        self._buffers[i] = data
        return data

    def uri_bytes(self, uri: str, where: str) -> bytes:
        """A data URI's bytes, or those of the file it names (inside the glTF file's folder, read under
        the safe-file rule and the scene's byte budget)."""
        if uri.startswith("data:"):
            try:
                return base64.b64decode(uri.split(",", 1)[1], validate=True)
            except (ValueError, IndexError) as exc:
                self.fail(where, f"bad data URI ({exc})")
        return self.budget.read(side_file(self.path, uri, where), self.path, where, f"uri {uri!r}:")

    def view_bytes(self, view: int, where: str, buffer_where: str) -> tuple[bytes, int, int, int | None]:
        """(buffer, byteOffset, byteLength, byteStride) of a bufferView (``buffer_where``: where a
        missing buffer is reported)."""
        if not 0 <= view < self.count("bufferViews"):
            self.fail(where, f"bufferView {view} does not exist")
        v = self.entry("bufferViews", view, f"bufferView {view}")
        data = self.buffer(self.int_(v, "buffer", where), buffer_where)
        offset, length = self.int_(v, "byteOffset", where), self.int_(v, "byteLength", where)
        stride = self.opt_int(v, "byteStride", where)
        where = f"{where}, bufferView {view}"
        if offset < 0 or length < 0 or offset + length > len(data):
            self.fail(where, f"bytes {offset}..{offset + length} are outside its buffer ({len(data)} bytes)")
        if stride is not None and not (_STRIDE_MIN <= stride <= _STRIDE_MAX and stride % 4 == 0):
            self.fail(where, f"byteStride {stride} is not a multiple of 4 in [4, 252] (glTF 2.0, 3.6.2.4)")
        return data, offset, length, stride

    def accessor(self, index: int, where: str, widths: tuple[int, ...]) -> Elements:
        n = self.count("accessors")
        if not 0 <= index < n:
            self.fail(where, f"accessor {index} does not exist ({n} accessors)")
        where = f"{where}, accessor {index}"
        a = self.entry("accessors", index, where)
        if a.get("sparse") is not None:
            self.fail(where, "sparse accessors are not supported")
        ctype = a.get("componentType")
        if not isinstance(ctype, int) or ctype not in _COMPONENT:
            self.fail(where, f"unknown componentType {ctype}")
        kind = a.get("type")
        width = _WIDTH.get(kind, 0) if isinstance(kind, str) else 0
        if width not in widths:
            self.fail(where, f"type {kind!r} where {'/'.join(f'{w}-component' for w in widths)} is needed")
        dtype = np.dtype(_COMPONENT[ctype]).newbyteorder("<")
        count = self.int_(a, "count", where)
        lim = self.budget.limits
        cap = 3 * lim.max_triangles  # no accessor the scene can use holds more elements
        if not 0 <= count <= cap:
            bound = lim.named("3 x the scene's triangle bound", lim.triangles_setting)
            self.fail(where, f"count {count} is outside [0, {cap}] ({bound})")
        byte_offset = self.int_(a, "byteOffset", where)
        if byte_offset < 0:
            self.fail(where, f"byteOffset must be >= 0, got {byte_offset}")
        normalized = bool(a.get("normalized"))
        view = self.opt_int(a, "bufferView", where)
        as_float = dtype.kind == "f" or normalized
        if view is None:  # spec: no bufferView means all zeros
            return np.zeros((count, width)) if as_float else np.zeros((count, width), np.int64)
        data, view_offset, view_length, view_stride = self.view_bytes(
            view, where, f"{where}, bufferView {view}"
        )
        elem = dtype.itemsize * width
        stride = view_stride or elem
        start = view_offset + byte_offset
        end_view = view_offset + view_length
        need = start + (count - 1) * stride + elem if count else start
        if stride < elem or need > end_view or end_view > len(data) or start < 0:
            self.fail(
                where, f"reads bytes {start}..{need} outside its bufferView/buffer ({end_view}, {len(data)})"
            )
        if count == 0:
            return np.zeros((0, width)) if as_float else np.zeros((0, width), np.int64)
        raw = np.ndarray((count, width), dtype, buffer=data, offset=start, strides=(stride, dtype.itemsize))
        if not as_float:
            return raw.astype(np.int64)
        out = raw.astype(np.float64)
        if normalized and dtype.kind in "iu":
            out = np.maximum(out / float(2 ** (8 * dtype.itemsize - (dtype.kind == "i")) - 1), -1.0)
        return out

    # --------------------------------------------------------------------------------- the file
    def read(self) -> MeshData:
        required = [
            e
            for e in self.items(self.doc, "extensionsRequired", "extensionsRequired")
            if e in _UNSUPPORTED_EXT
        ]
        if required:
            self.fail("extensionsRequired", f"unsupported extension {required[0]}")
        n_meshes = self.count("meshes")
        if not n_meshes:
            self.fail("", "has no meshes")
        tris: list[F64] = []
        nrms: list[F64] = []
        cidx: list[NDArray[np.int32]] = []
        uvs: list[F64] = []
        colors: list[Rgb] = []
        textures: list[NDArray[np.float32] | None] = []
        color_of: dict[tuple[int, bool], int] = {}
        placed = self.instances()
        for ni, mi, m in placed:
            if not 0 <= mi < n_meshes:
                self.fail(f"node {ni}", f"mesh {mi} does not exist ({n_meshes} meshes)")
            mesh = self.entry("meshes", mi, f"mesh {mi}")
            for pi, prim_v in enumerate(self.items(mesh, "primitives", f"mesh {mi}")):
                where = f"{'' if ni < 0 else f'node {ni}, '}mesh {mi}, primitive {pi}"
                prim = self.obj(prim_v, where)
                soup = self.primitive(prim, where)
                if soup is None:
                    continue
                t, n, uv = soup
                if n is None:
                    n = face_normals(t)[:, None, :].repeat(3, axis=1)
                part = apply_transform(
                    MeshData(str(self.path), t, n, np.zeros(len(t), np.int32), ((1.0, 1.0, 1.0),)), m
                )
                mat = self.opt_int(prim, "material", where)
                key = (-1 if mat is None else mat, uv is not None)
                if key not in color_of:
                    color_of[key] = len(colors)
                    rgb, tex = self.base_color(key[0], where, uv is not None)
                    colors.append(rgb)
                    textures.append(tex)
                tris.append(part.triangles)
                nrms.append(part.normals)
                uvs.append(uv if uv is not None else np.zeros((len(t), 3, 2)))
                cidx.append(np.full(len(t), color_of[key], np.int32))
        if not tris or sum(len(t) for t in tris) == 0:
            self.fail("", "has no triangles in its scene")
        return finish(
            self.path,
            np.concatenate(tris),
            np.concatenate(nrms),
            np.concatenate(cidx),
            colors,
            self.skipped,
            tuple(textures),
            np.concatenate(uvs),
            len(placed),
        )

    def instances(self) -> list[tuple[int, int, F64]]:
        """(node, mesh, world matrix) of every mesh the default scene places (depth first, in order);
        without scenes, each mesh once, untransformed (node -1). Linear in the nodes: each is visited
        once (glTF 2.0 spec 3.5.1: the hierarchy is disjoint strict trees, so a node reached twice is a
        cycle or a second parent, refused), nesting is capped at ``max_depth`` and placements at
        ``max_instances``."""
        scenes = self.items(self.doc, "scenes", "scenes")
        if not scenes:  # the spec allows meshes that are not placed; draw each once
            return [(-1, mi, np.eye(4)) for mi in range(self.count("meshes"))]
        si = self.int_(self.doc, "scene", "scene")
        if not 0 <= si < len(scenes):
            self.fail("scene", f"scene {si} does not exist")
        limits = self.budget.limits
        n_nodes = self.count("nodes")
        roots = self.ints(self.obj(scenes[si], f"scene {si}"), "nodes", f"scene {si}")
        stack: list[tuple[int, F64, int, int]] = [(r, np.eye(4), 1, -1) for r in reversed(roots)]
        parent_of: dict[int, int] = {}
        out: list[tuple[int, int, F64]] = []
        while stack:
            ni, parent, depth, up = stack.pop()
            if not 0 <= ni < n_nodes:
                self.fail(f"node {ni}", f"does not exist ({n_nodes} nodes)")
            if ni in parent_of:
                first = parent_of[ni]
                self.fail(
                    f"node {up}" if up >= 0 else f"scene {si}",
                    f"child {ni} makes a cycle or gives it a second parent (first reached from "
                    f"{'the scene' if first < 0 else f'node {first}'}); glTF nodes form trees (spec 3.5.1)",
                )
            parent_of[ni] = up
            if depth > limits.max_depth:
                self.fail(f"node {ni}", f"is nested {depth} deep, over the bound of {limits.max_depth}")
            node = self.entry("nodes", ni, f"node {ni}")
            m = parent @ self.node_matrix(node, f"node {ni}")
            if not np.isfinite(m).all():
                self.fail(f"node {ni}", "transform is not finite")
            mesh = self.opt_int(node, "mesh", f"node {ni}")
            if mesh is not None:
                if len(out) >= limits.max_instances:
                    self.fail(f"node {ni}", f"places more than {limits.max_instances} meshes (the bound)")
                out.append((ni, mesh, m))
            for c in reversed(self.ints(node, "children", f"node {ni}")):
                stack.append((c, m, depth + 1, ni))
        return out

    def ints(self, d: JsonObject, key: str, where: str) -> list[int]:
        out = []
        for v in self.items(d, key, where):
            if isinstance(v, bool) or not isinstance(v, int):
                self.fail(where, f"{key} must be an array of integers, got {v!r}")
            out.append(v)
        return out

    def node_matrix(self, node: JsonObject, where: str) -> F64:
        """A node's local transform: ``matrix`` (column-major) or T * R * S (glTF 2.0 spec 3.5.3)."""
        matrix = self.numbers(node, "matrix", 16, where)
        if matrix is not None:
            return np.asarray(matrix, dtype=np.float64).reshape(4, 4).T
        m = np.eye(4)
        scale = self.numbers(node, "scale", 3, where)
        if scale is not None:
            m = np.diag([*scale, 1.0]) @ m
        rotation = self.numbers(node, "rotation", 4, where)
        if rotation is not None:
            x, y, z, w = rotation
            if math.sqrt(x * x + y * y + z * z + w * w) > 1e-12:  # a zero quaternion: no rotation
                r = np.eye(4)
                r[:3, :3] = quat.to_matrix(np.array([w, x, y, z]))  # glTF stores (x, y, z, w)
                m = r @ m
        translation = self.numbers(node, "translation", 3, where)
        if translation is not None:
            t = np.eye(4)
            t[:3, 3] = translation
            m = t @ m
        return m

    # ------------------------------------------------------------------------------- materials
    def base_color(self, mat: int, where: str, has_uv: bool) -> tuple[Rgb, NDArray[np.float32] | None]:
        """(linear rgb factor, linear texture or None) of a material."""
        if mat < 0:
            return (1.0, 1.0, 1.0), None  # spec default material
        n = self.count("materials")
        if mat >= n:
            self.fail(where, f"material {mat} does not exist ({n} materials)")
        pbr_v = self.entry("materials", mat, f"material {mat}").get("pbrMetallicRoughness")
        if pbr_v is None:
            return (1.0, 1.0, 1.0), None
        pbr = self.obj(pbr_v, f"material {mat}")
        f = pbr.get("baseColorFactor") or [1.0, 1.0, 1.0, 1.0]
        if not (
            isinstance(f, list)
            and len(f) == 4
            and all(_is_number(v) and math.isfinite(v) and 0 <= v <= 1 for v in f)
        ):
            self.fail(f"material {mat}", f"baseColorFactor must be 4 numbers in [0, 1], got {f!r}")
        tex = None
        info_v = pbr.get("baseColorTexture")
        if info_v is not None:
            info = self.obj(info_v, f"material {mat}")
            if not has_uv or self.int_(info, "texCoord", f"material {mat}") != 0:
                self.skipped[_SKIP_TEX] += 1
            else:
                tex = self.texture(self.int_(info, "index", f"material {mat}", -1), f"material {mat}")
        return (float(f[0]), float(f[1]), float(f[2])), tex

    def texture(self, index: int, where: str) -> NDArray[np.float32]:
        texs = self.count("textures")
        src = (
            None
            if not 0 <= index < texs
            else self.opt_int(self.entry("textures", index, where), "source", where)
        )
        if src is None:
            self.fail(where, f"texture {index} does not exist or has no image")
        if src in self._images:
            return self._images[src]
        n = self.count("images")
        if not 0 <= src < n:
            self.fail(f"texture {index}", f"image {src} does not exist ({n} images)")
        where = f"image {src}"
        im = self.entry("images", src, where)
        view = self.opt_int(im, "bufferView", where)
        uri = im.get("uri")
        if view is not None:
            data, start, length, _ = self.view_bytes(view, where, where)
            blob = data[start : start + length]
        elif isinstance(uri, str) and uri:
            blob = self.uri_bytes(uri, where)
        else:
            self.fail(where, "has neither a bufferView nor a uri")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # the size is checked here
                with Image.open(BytesIO(blob)) as pil:
                    w, h = pil.size
                    if w * h > _MAX_IMAGE_PIXELS:  # before decoding: a small file can declare gigapixels
                        self.fail(where, f"is {w}x{h}, over the limit of {_MAX_IMAGE_PIXELS} pixels")
                    rgb = np.asarray(pil.convert("RGB"))
        except MeshError:
            raise
        except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError) as exc:
            self.fail(where, f"not a readable image ({exc})")
        self._images[src] = srgb_to_linear(rgb)
        return self._images[src]

    # ------------------------------------------------------------------------------- geometry
    def primitive(self, prim: JsonObject, where: str) -> Soup | None:
        """The primitive's triangles (None: a point or line primitive, counted in ``skipped``)."""
        mode = self.int_(prim, "mode", where, _TRIANGLES)
        if mode not in (_TRIANGLES, _STRIP, _FAN):
            self.skipped[_SKIP_PRIMS] += 1
            return None
        attrs = self.obj(prim.get("attributes", {}), where)
        pos_i = self.opt_int(attrs, "POSITION", where)
        if pos_i is None:
            self.fail(where, "has no POSITION attribute")
        pos = self.accessor(pos_i, where, (3,)).astype(np.float64)
        check_finite(self.path, where, "vertex", pos)
        check_range(self.path, where, "vertex", pos)
        if self.opt_int(attrs, "COLOR_0", where) is not None:
            self.skipped[_SKIP_COLOR] += 1
        nrm = self.attribute(attrs, "NORMAL", where, 3, len(pos), "normal")
        uv = self.attribute(attrs, "TEXCOORD_0", where, 2, len(pos), "texture coordinate")
        indices = self.opt_int(prim, "indices", where)
        if indices is not None:
            idx_f = self.accessor(indices, where, (1,))[:, 0]
            if idx_f.dtype.kind == "f":
                self.fail(where, "indices must be an unsigned integer accessor")
            idx = idx_f.astype(np.int64)
        else:
            idx = np.arange(len(pos), dtype=np.int64)
        if len(idx) and (idx.min() < 0 or idx.max() >= len(pos)):
            bad = int(np.flatnonzero((idx < 0) | (idx >= len(pos)))[0])
            self.fail(where, f"index {bad} is {int(idx[bad])}, outside the {len(pos)} vertices")
        n_faces = len(idx) // 3 if mode == _TRIANGLES else max(len(idx) - 2, 0)
        self.budget.take_triangles(n_faces, self.path, where)  # before they are made
        faces = _faces(idx, mode)
        if len(faces) == 0:
            return np.zeros((0, 3, 3)), None, None
        return pos[faces], None if nrm is None else nrm[faces], None if uv is None else uv[faces]

    def attribute(
        self, attrs: JsonObject, name: str, where: str, width: int, n: int, what: str
    ) -> F64 | None:
        """A per-vertex attribute [n, width] (None when the primitive has none), checked finite."""
        i = self.opt_int(attrs, name, where)
        if i is None:
            return None
        a = self.accessor(i, where, (width,)).astype(np.float64)
        if len(a) != n:
            self.fail(where, f"{name} has {len(a)} entries for {n} vertices")
        check_finite(self.path, where, what, a)
        return a


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _faces(idx: NDArray[np.int64], mode: int) -> NDArray[np.int64]:
    """Vertex indices [N, 3] of the triangles of a triangle list, strip or fan."""
    if mode == _TRIANGLES:
        return idx[: len(idx) // 3 * 3].reshape(-1, 3)
    if mode == _STRIP:
        k = np.arange(max(len(idx) - 2, 0))
        even = (k % 2) == 0
        return np.stack(
            [idx[k], np.where(even, idx[k + 1], idx[k + 2]), np.where(even, idx[k + 2], idx[k + 1])], 1
        )
    k = np.arange(1, max(len(idx) - 1, 1))
    return np.stack([np.full(len(k), idx[0] if len(idx) else 0), idx[k], idx[k + 1]], 1)
