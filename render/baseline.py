"""The conventional SDK 0.4.x pipeline as the baseline, inside the same renderer and scene shader.

Step 1 traces a rectilinear eye buffer per eye (``hmd.render_target_size(density)``, 1182 x 1461 at 1.0;
asymmetric frustum from DefaultEyeFov) with the same generated scene code as the direct modes
(shaders/k_rect.glsl). Step 2 draws the SDK's 64 x 64-quad distortion mesh (render/distortion_mesh.py) into the
same 1920 x 1080 output texture with one bilinear tap per channel (shaders/warp_*.glsl).

``RenderSettings.baseline`` picks how the warp treats the eye buffer's edge:
- ``sdk`` (default): clamp-to-edge taps and the edge vignette, as LibOVR 0.4.4 shipped it (the
  distortion sampler clamps; ovrDistortionCap_Vignette fades to black over the last 7.5 % of blue's
  render-target NDC and 3.75 % of the screen's).
- ``clamp``: clamp-to-edge taps, no vignette (the fairest comparison with a reference that has none).
- ``black``: 0 outside the eye buffer: blue, which spreads furthest, is missing in a ~10 px rim.
In every variant the mesh has one extra ring of quads and the uploaded FOV mask decides what is shown,
so conventional displays exactly the pixels of the SDK FOV rectangle (the SDK's own mesh edge is a chord
that leaves 124 of them black).
"""

from __future__ import annotations

import moderngl
import numpy as np
from numpy.typing import NDArray
from riftd.render.distortion_mesh import distortion_mesh
from riftd.render.gl_resources import OutputTarget, set_uniforms
from riftd.render.gl_shaders import assemble
from riftd.render.gpu_scene import GpuScene
from riftd.render.optics import Hmd, HmdKey
from riftd.render.settings import RenderSettings

MESH_N = 64  # the SDK's DMA_GridSize (2^6)
MESH_MARGIN = 1  # extra quad rings beyond the eye buffer, so the FOV mask rather than the mesh edge decides
_MASK_UNIT = 1  # texture unit of the FOV mask (unit 0: the eye buffer)

#: What a pipeline's GL objects depend on: the optics, the density, the shader variant.
PipelineKey = tuple[HmdKey, float, str]


class ConventionalPipeline:
    """Eye buffers, their trace kernel, the warp program and one mesh VAO per eye for one density.

    ``fov_mask``: the display's uploaded SDK FOV mask (r8ui, 1 = shown); ``output``: where the warp draws.
    """

    def __init__(
        self,
        scene: GpuScene,
        output: OutputTarget,
        fov_mask: moderngl.Texture,
        hmd: Hmd,
        settings: RenderSettings,
    ) -> None:
        self.scene = scene
        self.output = output
        self.fov_mask = fov_mask
        self.hmd = hmd
        ctx = self.ctx = scene.ctx
        self.size = hmd.render_target_size(settings.density)
        self.fovs = [hmd.eye_fov(e) for e in (0, 1)]
        self.eye_buffers: list[moderngl.Texture] = []
        for _ in range(2):
            tex = ctx.texture(self.size, 4, dtype="f2")
            tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            tex.repeat_x = tex.repeat_y = False  # CLAMP_TO_EDGE, the SDK sampler's addressing
            self.eye_buffers.append(tex)
        defines = scene.defines(settings.shader, scene.uses_bvh(settings.bvh))
        self.trace = ctx.compute_shader(assemble("k_rect.glsl", defines))
        self.warp = ctx.program(
            vertex_shader=assemble("warp_vert.glsl", {}), fragment_shader=assemble("warp_frag.glsl", {})
        )
        w, h = output.size
        set_uniforms(self.warp, {"u_framebuffer": (float(w), float(h))})
        self.vaos: list[moderngl.VertexArray] = []
        self._buffers: list[moderngl.Buffer] = []
        for e in (0, 1):
            mesh = distortion_mesh(hmd, e, n=MESH_N, density=settings.density, margin=MESH_MARGIN)
            verts = np.concatenate([mesh.vertex_array(), mesh.shade[:, None]], axis=1)
            vbo = ctx.buffer(np.ascontiguousarray(verts, dtype=np.float32).tobytes())
            ibo = ctx.buffer(np.ascontiguousarray(mesh.indices, dtype=np.uint32).tobytes())
            self._buffers += [vbo, ibo]
            self.vaos.append(
                ctx.vertex_array(
                    self.warp,
                    [(vbo, "2f 2f 2f 2f 1f", "in_pos_px", "in_uv_r", "in_uv_g", "in_uv_b", "in_shade")],
                    index_buffer=ibo,
                    index_element_size=4,
                )
            )

    @staticmethod
    def key_for(hmd: Hmd, settings: RenderSettings) -> PipelineKey:
        """What the pipeline depends on (chroma and the edge variant are uniforms of the warp, not keys)."""
        return (hmd.cache_key, settings.density, settings.shader)

    def render(self, head: NDArray[np.float64], eyes: NDArray[np.float64], settings: RenderSettings) -> None:
        """Trace both eye buffers for a head rotation [3, 3] and world eye positions [2, 3], then warp
        them into the output with ``settings``' chroma and edge variant."""
        ctx = self.ctx
        self.scene.bind()
        set_uniforms(self.trace, self.scene.uniforms(head, eyes))
        w, h = self.size
        for e in (0, 1):
            f = self.fovs[e]
            set_uniforms(
                self.trace,
                {"u_size": self.size, "u_eye": e, "u_fov_eye": (f["left"], f["right"], f["up"], f["down"])},
            )
            self.eye_buffers[e].bind_to_image(0, read=False, write=True)
            self.trace.run(-(-w // 8), -(-h // 8), 1)
        ctx.memory_barrier()
        self.output.bind().clear(0.0, 0.0, 0.0, 1.0)
        edge = settings.baseline
        set_uniforms(
            self.warp,
            {
                "u_chroma_rgb": int(settings.chroma != "off"),
                "u_edge": int(edge != "black"),
                "u_vignette": int(edge == "sdk"),
            },
        )
        self.fov_mask.use(location=_MASK_UNIT)
        set_uniforms(self.warp, {"u_fov_mask": _MASK_UNIT, "u_eye_buffer": 0})
        for e in (0, 1):
            self.eye_buffers[e].use(location=0)
            self.vaos[e].render(moderngl.TRIANGLES)
        ctx.memory_barrier()

    def release(self) -> None:
        for vao in self.vaos:
            vao.release()
        for buf in self._buffers:
            buf.release()
        for tex in self.eye_buffers:
            tex.release()
        self.trace.release()
        self.warp.release()
