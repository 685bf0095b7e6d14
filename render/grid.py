"""The direct modes' working images at one render scale, and the sampling tables uploaded into them.

A grid holds the HDR samples, the per-pixel lens tables (k_lens_lut.glsl), the 4x4-block tier map,
the SDK FOV mask, the chroma-resample guard map and (scale > 1) its own output, which the upscale pass
expands. The tier map, FOV mask and guard map come from the float64 reference (render/raycount.py), so
the GPU's per-pixel decisions, and hence its ray counts, equal the analytic ones even within float32
rounding of a ring or the FOV edge. Each upload remembers the key it was made for, so a switch of scale
or lens rebuilds only what changed.
"""

from __future__ import annotations

from collections.abc import Mapping

import moderngl
import numpy as np
from riftd.render.gl_resources import ProgramCache, UniformValue, groups, set_uniforms
from riftd.render.matched import matched_tier_map
from riftd.render.optics import Hmd, HmdKey
from riftd.render.raycount import fov_mask, guard_map, tier_map

#: Per-eye tier centre as a tan-angle ((lx, ly), (rx, ry)).
Centres = tuple[tuple[float, float], tuple[float, float]]
#: What a tier map was made for: its kind ("rings" or "matched"), the optics, the ring radii (rings) or
#: the quality knob (matched), the centres, the lowest tier.
TierKey = tuple[str, HmdKey, tuple[float, ...], Centres, int]


class Grid:
    """One render scale's textures; see the module docstring. ``size``: (width, height) of the grid."""

    def __init__(self, ctx: moderngl.Context, size: tuple[int, int], scale: int) -> None:
        w, h = size
        self.ctx = ctx
        self.scale = scale
        self.hdr = ctx.texture((w, h), 4, dtype="f4")
        self.hdr.filter = (moderngl.LINEAR, moderngl.LINEAR)  # sampled only by the resample resolve
        self.hdr.repeat_x = self.hdr.repeat_y = False
        self.tiers = ctx.texture((w // 4, h // 4), 1, dtype="u1")
        self.mask = ctx.texture((w, h), 1, dtype="u1")
        self.mask.filter = (moderngl.NEAREST, moderngl.NEAREST)  # an integer texture is complete only so
        self.guard = ctx.texture((w, h), 1, dtype="u1")  # raycount.guard_map bits, chroma resample
        self.guard_list: moderngl.Buffer | None = None  # the guard pixels, compacted (k_guard.glsl)
        self.guard_n = 0
        self.guard_rad: moderngl.Texture | None = None  # their own R / B radiance
        self.luts = [ctx.texture((w, h), 4, dtype="f4") for _ in range(3)]
        self.recon: moderngl.Texture | None = None  # sampled modes with resample: the reconstructed image
        self.out: moderngl.Texture | None = None
        if scale > 1:  # sampled by the upscale pass: linear, never across the texture's edge
            self.out = ctx.texture((w, h), 4, dtype="f1")
            self.out.filter = (moderngl.LINEAR, moderngl.LINEAR)
            self.out.repeat_x = self.out.repeat_y = False
        self.lut_key: HmdKey | None = None
        self.mask_key: HmdKey | None = None
        self.tier_key: TierKey | None = None
        self.guard_key: tuple[HmdKey, str] | None = None

    def textures(self) -> list[moderngl.Texture]:
        extra = [t for t in (self.recon, self.out, self.guard_rad) if t is not None]
        return [self.hdr, self.tiers, self.mask, self.guard, *self.luts, *extra]

    def release(self) -> None:
        for tex in self.textures():
            tex.release()
        if self.guard_list is not None:
            self.guard_list.release()

    # ------------------------------------------------------------------------------------- uploads
    def build_lens_lut(self, programs: ProgramCache, hmd: Hmd, lens: Mapping[str, UniformValue]) -> None:
        """Per-pixel tan-angles (and resample source points) from the GLSL lens model, once per lens."""
        if self.lut_key == hmd.cache_key:
            return
        prog = programs.compute("k_lens_lut.glsl", {})
        set_uniforms(prog, lens)
        for unit, tex in enumerate(self.luts, start=4):
            tex.bind_to_image(unit, read=False, write=True)
        vw, vh = hmd.viewport_size
        prog.run(groups(vw), groups(vh), 2)
        self.ctx.memory_barrier()
        self.lut_key = hmd.cache_key

    def upload_fov_mask(self, hmd: Hmd) -> None:
        """The SDK FOV mask per pixel from the optics reference (float32 rounding right at the rectangle's
        edge would otherwise flip a few pixels against the analytic counts)."""
        if self.mask_key == hmd.cache_key:
            return
        mask = np.concatenate([fov_mask(hmd, 0), fov_mask(hmd, 1)], axis=1).astype(np.uint8)
        self.mask.write(np.ascontiguousarray(mask).tobytes())
        self.mask_key = hmd.cache_key

    def upload_guard(self, hmd: Hmd, fov: str) -> None:
        """The guard map (which pixels trace their own R / B ray under resample), once per lens and FOV."""
        key = (hmd.cache_key, fov)
        if self.guard_key == key:
            return
        g = np.concatenate([guard_map(hmd, e, fov) for e in (0, 1)], axis=1)
        self.guard.write(np.ascontiguousarray(g).tobytes())
        ys, xs = np.nonzero(g)
        entries = np.stack([xs, ys, g[ys, xs], np.zeros_like(xs)], axis=1).astype(np.int32)
        if self.guard_list is not None:
            self.guard_list.release()
        self.guard_list = self.ctx.buffer(np.ascontiguousarray(entries).tobytes() or bytes(16))
        self.guard_n = len(entries)
        if self.guard_rad is None:
            self.guard_rad = self.ctx.texture(self.guard.size, 2, dtype="f4")
        self.guard_key = key

    def upload_tiers(self, hmd: Hmd, radii: tuple[float, ...], centres: Centres, min_tier: int) -> None:
        """Block tiers from the float64 reference (raycount.tier_map), raised to ``min_tier`` at least
        (the lattice a lowered density allows)."""
        key = ("rings", hmd.cache_key, radii, centres, min_tier)
        if self.tier_key == key:
            return
        blocks = np.concatenate([tier_map(hmd, e, radii, centres[e]) for e in (0, 1)], axis=1)
        blocks = np.maximum(blocks, min_tier)
        self.tiers.write(np.ascontiguousarray(blocks, dtype=np.uint8).tobytes())
        self.tier_key = key

    def upload_matched_tiers(self, hmd: Hmd, quality: float, centres: Centres) -> None:
        """Matched mode's block tiers (render/matched.py) from the float64 reference."""
        key = ("matched", hmd.cache_key, (quality,), centres, 0)
        if self.tier_key == key:
            return
        blocks = np.concatenate([matched_tier_map(hmd, e, quality, centres[e]) for e in (0, 1)], axis=1)
        self.tiers.write(np.ascontiguousarray(blocks, dtype=np.uint8).tobytes())
        self.tier_key = key

    def reconstruction(self) -> moderngl.Texture:
        """The reconstructed image the resample resolve reads (sampled modes), made on first use."""
        if self.recon is None:
            self.recon = self.ctx.texture(self.hdr.size, 4, dtype="f4")
            self.recon.filter = (moderngl.LINEAR, moderngl.LINEAR)
            self.recon.repeat_x = self.recon.repeat_y = False
        return self.recon
