"""GL objects the raycaster's passes share: compiled programs (cached per variant), uniform upload, the
display-sized output target, and workgroup arithmetic.

Programs are compiled once per (kernel, defines) and kept until ``ProgramCache.release``: switching
settings between frames then costs no compile after the first use of a variant.
"""

from __future__ import annotations

from collections.abc import Mapping

import moderngl
import numpy as np
from numpy.typing import NDArray
from riftd.render.gl_shaders import assemble
from riftd.render.optics import LensUniforms

#: A uniform as the passes give it: a scalar, a vector (tuple or list), an array of vectors, or an array.
UniformValue = (
    bool
    | int
    | float
    | tuple[float, ...]
    | list[int]
    | list[float]
    | list[list[float]]
    | list[tuple[float, ...]]
    | NDArray[np.float64]
)
#: A compiled variant's key: the kernel file and its defines, sorted.
ProgramKey = tuple[str, tuple[tuple[str, object], ...]]

GROUP = 8  # workgroup side of the 2-D kernels (local_size_x = local_size_y = 8)


def groups(n: int, step: int = 1) -> int:
    """Workgroups covering the lattice points 0, step, 2 step, ... < n."""
    points = -(-n // step)
    return max(1, -(-points // GROUP))


def set_uniforms(prog: moderngl.ComputeShader | moderngl.Program, values: Mapping[str, UniformValue]) -> None:
    """Set each named plain uniform the program has; names optimised out of this variant are skipped."""
    for name, value in values.items():
        if name not in prog:
            continue  # optimised out of this variant
        u = prog[name]
        if not isinstance(u, moderngl.Uniform):
            continue  # a block or attribute of that name: not a plain uniform
        out: object = value
        if isinstance(value, np.ndarray):
            out = value.tolist()
        if isinstance(out, list) and out and isinstance(out[0], list | tuple):
            out = [tuple(v) for v in out]
        elif isinstance(out, list) and u.array_length == 1:
            out = tuple(out)
        u.value = out


def lens_uniforms(g: LensUniforms) -> dict[str, UniformValue]:
    """What shaders/lens.glsl reads, from ``Hmd.gl_uniforms()`` (``u_viewport`` from its viewport size)."""
    return {
        "u_model": g["u_model"],
        "u_model_centre_px": g["u_model_centre_px"],
        "u_px_per_tan": g["u_px_per_tan"],
        "u_spline_k": g["u_spline_k"],
        "u_spline_variant": g["u_spline_variant"],
        "u_spline_max_r2": g["u_spline_max_r2"],
        "u_chroma_mode": g["u_chroma_mode"],
        "u_ca": g["u_ca"],
        "u_aberration": g["u_aberration"],
        "u_power_p": g["u_power_p"],
        "u_power_r_ref": g["u_power_r_ref"],
        "u_power_tan_ref": g["u_power_tan_ref"],
        "u_pano_abcd": g["u_pano_abcd"],
        "u_pano_m_per_unit": g["u_pano_m_per_unit"],
        "u_pano_warp_scale_m": g["u_pano_warp_scale_m"],
        "u_pano_m_per_tan": g["u_pano_m_per_tan"],
        "u_viewport": tuple(int(v) for v in g["u_viewport_size"]),
    }


class ProgramCache:
    """Compute shaders and fragment passes (program + empty VAO), compiled once per variant."""

    def __init__(self, ctx: moderngl.Context) -> None:
        self.ctx = ctx
        self._compute: dict[ProgramKey, moderngl.ComputeShader] = {}
        self._draws: dict[ProgramKey, tuple[moderngl.Program, moderngl.VertexArray]] = {}

    def compute(self, kernel: str, defines: Mapping[str, object]) -> moderngl.ComputeShader:
        """The compute kernel ``kernel`` (a file in render/shaders) with ``defines``."""
        key = (kernel, tuple(sorted(defines.items())))
        if key not in self._compute:
            self._compute[key] = self.ctx.compute_shader(assemble(kernel, dict(defines)))
        return self._compute[key]

    def draw(
        self, fragment: str, defines: Mapping[str, object]
    ) -> tuple[moderngl.Program, moderngl.VertexArray]:
        """A full-screen fragment pass: fullscreen.vert.glsl with ``fragment``, and a VAO of no buffers
        (the vertex shader makes one triangle covering the target from gl_VertexID)."""
        key = (fragment, tuple(sorted(defines.items())))
        if key not in self._draws:
            prog = self.ctx.program(
                vertex_shader=assemble("fullscreen.vert.glsl", {}),
                fragment_shader=assemble(fragment, dict(defines)),
            )
            self._draws[key] = (prog, self.ctx.vertex_array(prog, []))
        return self._draws[key]

    def release(self) -> None:
        for p in self._compute.values():
            p.release()
        self._compute.clear()
        for prog, vao in self._draws.values():
            vao.release()
            prog.release()
        self._draws.clear()


class OutputTarget:
    """The display-sized rgba8 output texture (texel (x, y) = display pixel (x, y), row 0 at the top)
    and the framebuffer the fragment passes draw into it with."""

    def __init__(self, ctx: moderngl.Context, size: tuple[int, int]) -> None:
        self.ctx = ctx
        self.size = size
        self.texture = ctx.texture(size, 4, dtype="f1")
        self.texture.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self._fbo: moderngl.Framebuffer | None = None

    def bind(self) -> moderngl.Framebuffer:
        """Make the texture the draw target: the whole display, no depth test, culling or blending.

        Leaves this framebuffer bound: whoever draws next in a shared context binds its own (the
        presenter uses ctx.screen each frame); restoring a remembered one could touch a released object.
        """
        if self._fbo is None:
            self._fbo = self.ctx.framebuffer(color_attachments=[self.texture])
        self._fbo.use()
        self.ctx.viewport = (0, 0, *self.size)
        self.ctx.disable(moderngl.DEPTH_TEST | moderngl.CULL_FACE | moderngl.BLEND)
        return self._fbo

    def read_rgb(self) -> NDArray[np.uint8]:
        """The texture as uint8 [height, width, 3], row 0 at the top."""
        w, h = self.size
        raw = np.frombuffer(self.texture.read(), dtype=np.uint8)
        return raw.reshape(h, w, 4)[..., :3].copy()

    def release(self) -> None:
        if self._fbo is not None:
            self._fbo.release()
        self.texture.release()
