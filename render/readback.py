"""Reading the GPU's results back: AOV buffers of a re-traced frame, and the GLSL lens model at points.

AOVs (per display pixel and channel; storage buffer bindings as in shaders/k_trace.glsl):

- "origin": float32 [1080, 1920, 3 (R, G, B), 3 (x, y, z)] world-space ray origins, NaN where no ray
  is traced.
- "raydir": float32 [1080, 1920, 3 (R, G, B), 3 (x, y, z)] unit directions in each eye's frame (+X
  right, +Y up, -Z forward; ``frame="world"``: rotated by the head pose, the directions the tracer
  casts), NaN where no ray is traced. With chroma off all three channels hold the one (green) ray.
- "depth": float32 [1080, 1920, 3] distance along the ray to the first hit (scene units), -1 on a miss
  (background), NaN where no ray is traced.
- "id": int32 [1080, 1920, 3] object index (spheres, planes, boxes in file order, then one per
  [[mesh]]), -1 on a miss, -2 where no ray is traced.
- "prim": int32 [1080, 1920, 3] index of the hit triangle in ``Scene.triangles()`` (the list
  `riftd scene export` writes), -1 for a miss or an analytic object, -2 where no ray is traced.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import moderngl
import numpy as np
from numpy.typing import ArrayLike, NDArray
from riftd.render.gl_resources import ProgramCache, UniformValue, set_uniforms


@dataclass(frozen=True)
class AovLayout:
    """One AOV buffer: its storage binding, element type, per-pixel shape and the 'no ray' fill."""

    binding: int
    dtype: str  # "f4" (float32) or "i4" (int32)
    channels: tuple[int, ...]  # after (height, width)
    fill: float | int


AOV_LAYOUT = {
    "raydir": AovLayout(6, "f4", (3, 3), float("nan")),
    "depth": AovLayout(7, "f4", (3,), float("nan")),
    "id": AovLayout(8, "i4", (3,), -2),
    "origin": AovLayout(13, "f4", (3, 3), float("nan")),
    "prim": AovLayout(14, "i4", (3,), -2),
}
#: An AOV as read back: float32 or int32, shaped [height, width, *channels].
AovArray = NDArray[np.float32] | NDArray[np.int32]


def read_aovs(
    ctx: moderngl.Context, size: tuple[int, int], names: tuple[str, ...], trace: Callable[[], None]
) -> dict[str, AovArray]:
    """Bind every AOV buffer (each cleared to its 'no ray' fill), run ``trace`` (an AOV re-trace of the
    frame), and read back the ``names`` asked for. ``size``: (width, height) of the display."""
    w, h = size
    bufs: dict[str, moderngl.Buffer] = {}
    try:
        for key, lay in AOV_LAYOUT.items():
            n = h * w * int(np.prod(lay.channels))
            bufs[key] = ctx.buffer(reserve=n * 4)
            bufs[key].clear(chunk=np.array(lay.fill, lay.dtype).tobytes())
            bufs[key].bind_to_storage_buffer(lay.binding)
        trace()
        out: dict[str, AovArray] = {}
        for k in names:
            lay = AOV_LAYOUT[k]
            out[k] = np.frombuffer(bufs[k].read(), lay.dtype).reshape(h, w, *lay.channels).copy()
        return out
    finally:
        for b in bufs.values():
            b.release()


def lens_probe(
    ctx: moderngl.Context,
    programs: ProgramCache,
    lens: Mapping[str, UniformValue],
    px: ArrayLike,
    py: ArrayLike,
    eye: ArrayLike,
) -> NDArray[np.float64]:
    """The GLSL lens model (k_lens_probe.glsl) at framebuffer points: tan-angles [..., 3 (R, G, B), 2]
    for points broadcast from ``px``, ``py`` and ``eye`` (0 or 1), like ``Hmd.forward``."""
    x, y, e = np.broadcast_arrays(
        np.asarray(px, np.float32), np.asarray(py, np.float32), np.asarray(eye, np.float32)
    )
    pts = np.stack([x.ravel(), y.ravel(), e.ravel(), np.zeros(x.size, np.float32)], axis=1)
    prog = programs.compute("k_lens_probe.glsl", {})
    set_uniforms(prog, {**lens, "u_n": int(x.size)})
    src = ctx.buffer(np.ascontiguousarray(pts, np.float32).tobytes())
    dst = ctx.buffer(reserve=max(x.size, 1) * 24)
    try:
        src.bind_to_storage_buffer(0)
        dst.bind_to_storage_buffer(1)
        prog.run(max(1, -(-x.size // 64)))
        out = np.frombuffer(dst.read(), np.float32)[: x.size * 6]
    finally:
        src.release()
        dst.release()
    return out.reshape(*x.shape, 3, 2).astype(np.float64)
