"""The conventional SDK 0.4.x pipeline as the baseline, inside the same renderer and scene shader.

Step 1 traces a rectilinear eye buffer per eye (``hmd.render_target_size(density)``, 1182 x 1461 at 1.0;
asymmetric frustum from DefaultEyeFov) with the same generated scene code as the direct modes
(shaders/k_rect.glsl). Step 2 draws the 64 x 64-quad distortion mesh (render/distortion_mesh.py) into the same
1920 x 1080 output texture with one bilinear tap per channel (shaders/warp_*.glsl).
"""

from __future__ import annotations

import moderngl
import numpy as np
from riftd.render.distortion_mesh import distortion_mesh
from riftd.render.gl_shaders import assemble

MESH_N = 64


class ConventionalPipeline:
    def __init__(self, rc, hmd, settings):
        self.rc = rc
        self.hmd = hmd
        ctx = rc.ctx
        self.size = hmd.render_target_size(settings.density)
        self.fovs = [hmd.eye_fov(e) for e in (0, 1)]
        self.eye_buffers = []
        for _ in range(2):
            tex = ctx.texture(self.size, 4, dtype="f2")
            tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            tex.repeat_x = tex.repeat_y = False
            self.eye_buffers.append(tex)
        self.trace = ctx.compute_shader(assemble("k_rect.glsl", rc.scene_defines()))
        self.warp = ctx.program(
            vertex_shader=assemble("warp_vert.glsl", {}), fragment_shader=assemble("warp_frag.glsl", {})
        )
        self.warp["u_framebuffer"].value = (float(rc.width), float(rc.height))
        self.vaos, self._buffers = [], []
        for e in (0, 1):
            mesh = distortion_mesh(hmd, e, n=MESH_N, density=settings.density)
            vbo = ctx.buffer(np.ascontiguousarray(mesh.vertex_array(), dtype=np.float32).tobytes())
            ibo = ctx.buffer(np.ascontiguousarray(mesh.indices, dtype=np.uint32).tobytes())
            self._buffers += [vbo, ibo]
            self.vaos.append(
                ctx.vertex_array(
                    self.warp,
                    [(vbo, "2f 2f 2f 2f", "in_pos_px", "in_uv_r", "in_uv_g", "in_uv_b")],
                    index_buffer=ibo,
                    index_element_size=4,
                )
            )
        self.fbo = ctx.framebuffer(color_attachments=[rc.output_texture])

    @staticmethod
    def key_for(hmd, settings) -> tuple:
        """What the pipeline depends on (chroma is a uniform of the warp, not part of the key)."""
        return (hmd.cache_key, settings.density, settings.shader)

    def render(self, head: np.ndarray, eyes: np.ndarray) -> None:
        rc, ctx = self.rc, self.rc.ctx
        rc.bind_scene()
        rc.set_uniforms(self.trace, rc.scene_uniforms(head, eyes))
        self.trace["u_size"].value = self.size
        w, h = self.size
        for e in (0, 1):
            f = self.fovs[e]
            self.trace["u_eye"].value = e
            self.trace["u_fov_eye"].value = (f["left"], f["right"], f["up"], f["down"])
            self.eye_buffers[e].bind_to_image(0, read=False, write=True)
            self.trace.run(-(-w // 8), -(-h // 8), 1)
        ctx.memory_barrier()
        # Leaves this framebuffer bound: whoever draws next in a shared context binds its own (the
        # presenter uses ctx.screen each frame); restoring a remembered one could touch a released object.
        self.fbo.use()
        ctx.viewport = (0, 0, rc.width, rc.height)
        ctx.disable(moderngl.DEPTH_TEST | moderngl.CULL_FACE | moderngl.BLEND)
        self.fbo.clear(0.0, 0.0, 0.0, 1.0)
        self.warp["u_chroma_rgb"].value = int(rc.settings.chroma != "off")
        for e in (0, 1):
            self.eye_buffers[e].use(location=0)
            self.warp["u_eye_buffer"].value = 0
            self.vaos[e].render(moderngl.TRIANGLES)
        ctx.memory_barrier()

    def release(self) -> None:
        for obj in (*self.vaos, *self._buffers, *self.eye_buffers, self.trace, self.warp, self.fbo):
            obj.release()
