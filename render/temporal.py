"""Temporal accumulation for the direct full mode (``RenderSettings.temporal = "accumulate"``).

Each frame traces one green ray per display pixel at a sub-pixel offset (``jitter(k)``, the R2
sequence of the frame's index since the last reset), and k_accum.glsl blends it into a history
reprojected by the pose change between the frames (the lens model and the pose give every pixel's ray
exactly; the nearest first-hit distance around the pixel gives the world point, so eye translation is
reprojected too), clamped to the 3 x 3 neighbourhood of this frame's samples so that nothing ghosts.
Over still frames the pixel converges to the average over its box; in motion it keeps what the clamp
allows. The state (history valid, why it was last reset, frames since then) is what ``report()`` gives
the frame record; it resets on a settings change (``Raycaster.update_settings``) and starts empty for a
new scene (a new Raycaster). Deterministic: the jitter is a function of the frame index, not of time.

The sampled modes (adaptive / foveated / matched, ``RenderSettings.can_fill_gaps``) accumulate too: no
jitter, but the traced pixel of each k x k cell moves each frame to the next ``cell_offset`` (k = 4: all
16 positions over 16 frames, k = 2: all 4 over every 4), so k^2 still frames trace every pixel once. The
traced pixels blend into the reprojected history as above; an untraced pixel keeps its reprojected
history (clamped to the range of this frame's reconstruction around it, at the cell's spacing) once the
history holds a traced sample, else it takes the bilinear reconstruction (k_accum.glsl SPARSE). At a pose
bitwise equal to the last one the history is read in place and not clamped (a still scene cannot ghost):
after k^2 still frames the image is the full mode's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import moderngl
import numpy as np
from numpy.typing import NDArray
from riftd.render.gl_resources import ProgramCache, UniformValue, groups, set_uniforms
from riftd.render.optics import Hmd, HmdKey

from riftd.core.contracts import TemporalReport as TemporalJson

F64 = NDArray[np.float64]

#: History length cap: the blend weight of a new sample is 1 / n for a pixel's n-th frame, then stays
#: 1 / MAX_FRAMES (an exponential average over about 2 x MAX_FRAMES frames).
MAX_FRAMES = 16
INV_TABLE_N = 4096  # entries of the inverse radius table (T spacing about 4e-4 tan: < 0.01 px error)
#: The plastic number, R2's generator (M. Roberts, "The Unreasonable Effectiveness of Quasirandom
#: Sequences", 2018): x_k = frac(0.5 + k / g), y_k = frac(0.5 + k / g^2).
_PLASTIC = 1.32471795724474602596


def jitter(k: int) -> tuple[float, float]:
    """Sub-pixel offset of frame k (k >= 0) of an accumulation, each component in [-0.5, 0.5)."""
    x = (0.5 + k / _PLASTIC) % 1.0
    y = (0.5 + k / (_PLASTIC * _PLASTIC)) % 1.0
    return (x - 0.5, y - 0.5)


def cell_offset(k: int) -> tuple[int, int]:
    """The traced pixel of every 4 x 4 cell in sampled frame k (k >= 0) of an accumulation, (x, y) in
    [0, 4)^2; a 2 x 2 cell traces (x % 2, y % 2), a 1 x 1 cell its pixel. The 2 x 2 Bayer order
    (0, 0), (1, 1), (1, 0), (0, 1) (B. E. Bayer, "An optimum method for two-level rendition of
    continuous-tone pictures", ICC 1973) in the fine digit, which varies fastest, and again in the coarse
    one: frames 4j .. 4j + 3 cover every 2 x 2 cell, frames 0 .. 15 every 4 x 4 one, and the lattices stay
    nested (the 4-spaced points are among the 2-spaced ones, which k_reconstruct.glsl needs)."""
    order = ((0, 0), (1, 1), (1, 0), (0, 1))
    fx, fy = order[k % 4]
    cx, cy = order[(k // 4) % 4]
    return (fx + 2 * cx, fy + 2 * cy)


def inverse_radius_table(hmd: Hmd, n: int = INV_TABLE_N) -> tuple[NDArray[np.float32], float]:
    """Green r(T) in centre-tan units at T = i / (n - 1) * t_max, i < n, and t_max: the green tan radius
    of the panel's farthest pixel corner from the model centre, plus 1 % (a point beyond has no pixel)."""
    vw, vh = hmd.viewport_size
    r_far = 0.0
    for eye in (0, 1):
        cx, cy = hmd.model_centre_px(eye)
        x0 = hmd.viewport_x0(eye)
        dx = max(abs(x0 - cx), abs(x0 + vw - cx))
        dy = max(abs(cy), abs(vh - cy))
        r_far = max(r_far, math.hypot(dx, dy) / hmd.px_per_tan)
    t_far, _ = hmd.channel_radius(np.array([r_far]), "g")
    t_max = float(t_far[0]) * 1.01
    r, ok, _ = hmd.inverse_radius(np.linspace(0.0, t_max, n), "g")
    if not ok.all():  # T is monotonic over the panel (Hmd.check_eye_relief), so this is a broken model
        raise ValueError(f"temporal: the lens model's inverse has no solution for {int((~ok).sum())} radii")
    return r.astype(np.float32), t_max


@dataclass(frozen=True)
class TemporalReport:
    """The accumulation state after a frame: whether a history was reprojected into it, why the history
    was last reset ("start", "settings"), and the frames accumulated since that reset."""

    history_valid: bool
    reset_reason: str
    frames_accumulated: int

    def as_dict(self) -> TemporalJson:
        return {
            "history_valid": self.history_valid,
            "reset_reason": self.reset_reason,
            "frames_accumulated": self.frames_accumulated,
        }


class TemporalState:
    """The history images (ping-pong; the one just written is the resolve's input), for a grid of
    ``size`` (width, height); see the module docstring."""

    def __init__(self, ctx: moderngl.Context, size: tuple[int, int]) -> None:
        self.ctx = ctx
        self.history = [ctx.texture(size, 4, dtype="f4") for _ in range(2)]
        for t in self.history:  # k_accum's Catmull-Rom taps filter it; never across the texture's edge
            t.filter = (moderngl.LINEAR, moderngl.LINEAR)
            t.repeat_x = t.repeat_y = False
        self.inv: moderngl.Texture | None = None
        self.inv_key: HmdKey | None = None
        self.inv_t_max = 0.0
        self._read = 0  # the history written by the last frame
        self.frames = 0  # frames since the reset (the jitter index)
        self.reset_reason = "start"
        self._prev: tuple[F64, F64] | None = None  # the last frame's head rotation and eye positions
        # sampled modes: the traced pixels' (first-hit distance, -1 a miss; frame tag), k_trace CELL_OFFSET
        self.depth = ctx.texture(size, 2, dtype="f4")

    def reset(self, reason: str) -> None:
        """Forget the history (the next frame starts afresh); ``reason`` goes into the report."""
        self.frames = 0
        self.reset_reason = reason
        self._prev = None

    def current_jitter(self) -> tuple[float, float]:
        return jitter(self.frames)

    def current_offset(self) -> tuple[int, int]:
        """This frame's traced pixel in each 4 x 4 cell (sampled modes)."""
        return cell_offset(self.frames)

    @property
    def latest(self) -> moderngl.Texture:
        """The history the last frame wrote: its accumulated image (alpha: frames, 0 not displayed)."""
        return self.history[self._read]

    def _inverse_table(self, hmd: Hmd) -> moderngl.Texture:
        if self.inv is None or self.inv_key != hmd.cache_key:
            table, self.inv_t_max = inverse_radius_table(hmd)
            if self.inv is not None:
                self.inv.release()
            self.inv = self.ctx.texture((len(table), 1), 1, data=table.tobytes(), dtype="f4")
            self.inv.filter = (moderngl.LINEAR, moderngl.LINEAR)
            self.inv.repeat_x = self.inv.repeat_y = False
            self.inv_key = hmd.cache_key
        return self.inv

    def accumulate(
        self,
        programs: ProgramCache,
        hmd: Hmd,
        hdr: moderngl.Texture,
        lut0: moderngl.Texture,
        mask: moderngl.Texture | None,
        uniforms: dict[str, UniformValue],
        pose: tuple[F64, F64],
        sparse: tuple[moderngl.Texture, moderngl.Texture] | None = None,
    ) -> TemporalReport:
        """k_accum.glsl over this frame's samples ``hdr`` (alpha: the hit distances; sampled modes: the frame
        tag); ``uniforms``: the lens and camera uniforms of this frame; ``pose``: its head rotation [3, 3]
        and world eye positions [2, 3]; ``sparse`` (sampled modes): the bilinear reconstruction and the
        tier map."""
        inv = self._inverse_table(hmd)
        defines: dict[str, object] = {"FOV_SDK": None} if mask is not None else {}
        if sparse is not None:
            defines["SPARSE"] = None
        prog = programs.compute("k_accum.glsl", defines)
        valid = self._prev is not None
        prev_head, prev_eyes = self._prev if self._prev is not None else pose
        still = valid and np.array_equal(prev_head, pose[0]) and np.array_equal(prev_eyes, pose[1])
        if sparse is not None:
            set_uniforms(prog, {"u_still": int(still), "u_cell_offset": self.current_offset()})
            sparse[0].bind_to_image(7, read=True, write=False)
            sparse[1].bind_to_image(1, read=True, write=False)
            self.depth.bind_to_image(9, read=True, write=False)
        set_uniforms(
            prog,
            {
                **uniforms,
                "u_prev_head": tuple(np.asarray(prev_head, dtype=np.float64).T.reshape(9).tolist()),
                "u_prev_eye_pos": [tuple(float(v) for v in e) for e in prev_eyes],
                "u_history_valid": int(valid),
                "u_max_frames": float(MAX_FRAMES),
                "u_inv_t_max": self.inv_t_max,
                "u_inv_n": inv.width,
                "u_inv_radius": 0,
                "u_hist_tex": 1,
            },
        )
        inv.use(location=0)
        self.history[self._read].use(location=1)
        hdr.bind_to_image(0, read=True, write=False)
        lut0.bind_to_image(4, read=True, write=False)
        if mask is not None:
            mask.bind_to_image(3, read=True, write=False)
        self.history[self._read].bind_to_image(10, read=True, write=False)
        self.history[1 - self._read].bind_to_image(12, read=False, write=True)
        w, h = self.history[0].size
        prog.run(groups(w // 2), groups(h), 2)
        self.ctx.memory_barrier()
        self._read = 1 - self._read
        self._prev = (np.array(pose[0], dtype=np.float64), np.array(pose[1], dtype=np.float64))
        self.frames += 1
        return TemporalReport(valid, self.reset_reason, self.frames)

    def release(self) -> None:
        for t in (*self.history, self.depth, self.inv):
            if t is not None:
                t.release()
