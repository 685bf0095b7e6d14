"""A scene on the GPU: its storage buffers, mesh textures and BVH, the GLSL features it compiles in, and
the per-frame uniforms every trace kernel shares.

Storage buffer bindings (shaders/scene_data.glsl, tri_data.glsl, bvh.glsl): 0 the ray counters, 1-5 the
analytic objects, materials and lights (``Scene.buffers`` order), 9-10 the BVH, 11-12 the triangles.
"""

from __future__ import annotations

import moderngl
import numpy as np
from numpy.typing import NDArray
from PIL import Image
from riftd.render.bvh import Bvh, scene_tree, triangle_buffers
from riftd.render.gl_resources import UniformValue
from riftd.render.scene import Scene
from riftd.render.settings import BVH_AUTO_MIN_OBJECTS

TEXTURE_UNIT_BASE = 3  # sampler unit of the mesh textures (k_resolve samples the HDR image on unit 0)
# One size for every layer of the texture array: the largest texture's, at most this many texels a side.
TEXTURE_MAX_SIZE = 1024
ALL_FEATURES = frozenset(
    {
        "HAS_SPHERES",
        "HAS_PLANES",
        "HAS_BOXES",
        "HAS_LIGHTING",
        "HAS_DIR_LIGHTS",
        "HAS_POINT_LIGHTS",
        "HAS_SHADOWS",
        "HAS_PHONG",
        "HAS_CHECKER",
        "HAS_MIRRORS",
    }
)


def texture_layers(textures: tuple[NDArray[np.float32], ...]) -> tuple[int, NDArray[np.float16]]:
    """The scene's base colour textures (linear rgb float32 [H, W, 3]) as one rgba float16 stack
    [layers, size, size, 4], each resized bilinearly to the largest one's size (at most TEXTURE_MAX_SIZE)."""
    size = min(TEXTURE_MAX_SIZE, max(max(t.shape[0], t.shape[1]) for t in textures))
    layers = []
    for t in textures:
        chans = [
            np.asarray(
                Image.fromarray(np.ascontiguousarray(t[..., c])).resize(
                    (size, size), Image.Resampling.BILINEAR
                )
            )
            for c in range(3)
        ]
        layers.append(np.stack([*chans, np.ones((size, size), np.float32)], axis=-1))
    return size, np.ascontiguousarray(np.stack(layers), np.float16)


class GpuScene:
    """The scene's GPU buffers and, on first use, its BVH (from the disk cache where it can)."""

    def __init__(self, ctx: moderngl.Context, scene: Scene, counters: moderngl.Buffer) -> None:
        self.ctx = ctx
        self.scene = scene
        self.counters = counters
        self.buffers: dict[str, tuple[int, moderngl.Buffer]] = {}
        for binding, (name, arr) in enumerate(scene.buffers().items(), start=1):
            self.buffers[name] = (binding, ctx.buffer(np.ascontiguousarray(arr).tobytes()))
        if scene.meshes:
            first_mesh_id = len(scene.spheres) + len(scene.planes) + len(scene.boxes)
            for binding, (name, arr) in zip(
                (11, 12), triangle_buffers(scene, first_mesh_id).items(), strict=True
            ):
                self.buffers[name] = (binding, ctx.buffer(np.ascontiguousarray(arr).tobytes()))
        self.base_tex: moderngl.TextureArray | None = None
        if scene.textures:
            size, data = texture_layers(scene.textures)
            self.base_tex = ctx.texture_array((size, size, len(data)), 4, data.tobytes(), dtype="f2")
            self.base_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            self.base_tex.repeat_x = self.base_tex.repeat_y = True
        self.bvh: Bvh | None = None
        self.bvh_from_cache = False

    def uses_bvh(self, choice: str) -> bool:
        """Whether ``RenderSettings.bvh`` = ``choice`` traverses a BVH for this scene."""
        sc = self.scene
        if choice == "auto":
            return bool(sc.meshes) or len(sc.spheres) + len(sc.boxes) >= BVH_AUTO_MIN_OBJECTS
        return choice == "on" and bool(sc.meshes or sc.spheres or sc.boxes)

    def ensure_bvh(self) -> None:
        if self.bvh is not None:
            return
        tree, self.bvh_from_cache = scene_tree(self.scene)
        self.bvh = tree
        for binding, name, arr in ((9, "bvh_nodes", tree.gpu_nodes()), (10, "bvh_prims", tree.prims)):
            self.buffers[name] = (binding, self.ctx.buffer(np.ascontiguousarray(arr).tobytes()))

    def features(self, shader: str, bvh: bool) -> frozenset[str]:
        """The GLSL feature #defines: the scene's own (``shader`` "scene") or every analytic one ("all")."""
        f = ALL_FEATURES if shader == "all" else self.scene.features
        f = f | ({"HAS_TRIANGLES"} if self.scene.meshes else set())
        return f | {"HAS_BVH"} if bvh else f

    def defines(self, shader: str, bvh: bool) -> dict[str, object]:
        d: dict[str, object] = dict.fromkeys(self.features(shader, bvh))
        d["MAX_BOUNCES"] = self.scene.max_bounces  # the bounce loop stops there in both variants
        return d

    def uniforms(self, head: NDArray[np.float64], eyes: NDArray[np.float64]) -> dict[str, UniformValue]:
        """The scene's per-frame uniforms for a head rotation [3, 3] (head -> world) and world eye
        positions [2, 3]."""
        sc = self.scene
        return {
            "u_n_spheres": len(sc.spheres),
            "u_n_planes": len(sc.planes),
            "u_n_boxes": len(sc.boxes),
            "u_n_tris": sc.triangle_count,
            "u_base_tex": TEXTURE_UNIT_BASE,
            "u_n_lights": len(sc.lights),
            "u_ambient": sc.ambient,
            "u_sky_zenith": sc.sky_zenith,
            "u_sky_horizon": sc.sky_horizon,
            "u_sky_ground": sc.sky_ground,
            "u_head": tuple(float(v) for v in head.T.reshape(-1)),  # column-major
            "u_eye_pos": [tuple(float(v) for v in e) for e in eyes],
        }

    def bind(self) -> None:
        """Bind the counters, the scene's buffers and its texture array for a trace kernel."""
        if self.base_tex is not None:
            self.base_tex.use(location=TEXTURE_UNIT_BASE)
        self.counters.bind_to_storage_buffer(0)
        for binding, buf in self.buffers.values():
            buf.bind_to_storage_buffer(binding)

    def release(self) -> None:
        for _, buf in self.buffers.values():
            buf.release()
        self.buffers.clear()
        if self.base_tex is not None:
            self.base_tex.release()
