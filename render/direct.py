"""The direct modes' per-frame dispatch (full / adaptive / foveated / matched): every display pixel's ray
through the lens model (shaders/lens.glsl), on the current grid.

Each 4x4 block's tier comes from the uploaded tier map (rings, or matched mode's render/matched.py);
the trace pass runs one invocation per pixel (full) or per block (sampled modes, one lattice spacing per
tier so invocations stay coherent), the reconstruction pass fills untraced lattice points bilinearly or
by Catmull-Rom (coarse to fine), and a resolve pass tonemaps into the output and applies the FOV mask.
With chroma resample the resolve reads R and B at their source points, and where a source point leaves
the valid image it uses that channel's own ray, traced beforehand by a compact guard pass over the guard
band's pixels (k_guard.glsl). At render scale 2 all of it runs on a half-resolution grid and one
fragment pass upscales it to the display. With temporal accumulation the trace jitters its rays (full
mode) or moves each cell's traced pixel (sampled modes, whose reconstruction then goes to an HDR image),
and k_accum.glsl blends them into the reprojected history before the resolve, which then reads the
history (render/temporal.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import moderngl
import numpy as np
from numpy.typing import NDArray
from riftd.render.gl_resources import OutputTarget, ProgramCache, UniformValue, groups, set_uniforms
from riftd.render.gpu_scene import GpuScene
from riftd.render.grid import Centres, Grid
from riftd.render.optics import Hmd
from riftd.render.settings import RenderSettings
from riftd.render.temporal import TemporalReport, TemporalState

_MIN_TIER = {1: 0, 2: 1, 4: 2}  # min_spacing -> lowest tier index (frame_stats.TIER_NAMES)

F64 = NDArray[np.float64]


def _flags(*pairs: tuple[str, bool]) -> dict[str, object]:
    """Defines for the names whose condition holds."""
    return {name: None for name, on in pairs if on}


@dataclass(frozen=True, eq=False)  # identity: it holds GL objects
class DirectPipeline:
    """The direct passes for one set of settings: what they read is fixed when the settings are applied.

    ``grid``/``grid_hmd``: the current render scale's images and optics; ``display_grid``: the scale-1
    grid, whose FOV mask the upscale pass applies to display pixels; ``radii``: the tier rings (sampled
    modes); ``lens``: the lens uniforms on the grid (gl_resources.lens_uniforms).
    """

    ctx: moderngl.Context
    programs: ProgramCache
    scene: GpuScene
    output: OutputTarget
    settings: RenderSettings
    hmd: Hmd
    grid: Grid
    grid_hmd: Hmd
    display_grid: Grid
    radii: tuple[float, ...] | None
    lens: dict[str, UniformValue]
    bvh: bool
    temporal: TemporalState | None = None  # temporal accumulate: the history (render/temporal.py)

    @property
    def quality(self) -> float:
        """Matched mode's quality knob: the settings' or the HMD config's ``matched_quality``."""
        q = self.settings.quality
        return float(self.hmd.config["sampling"]["matched_quality"] if q is None else q)

    def defines(self) -> dict[str, object]:
        """The trace kernel's defines: the scene's features and this pipeline's options."""
        s = self.settings
        d = self.scene.defines(s.shader, self.bvh)
        d.update(
            _flags(
                ("SAMPLED", s.sampled),
                ("FOV_SDK", s.fov == "sdk"),
                ("CHROMA_RGB", s.chroma == "rgb"),
                (
                    "DIRECT_OUT",
                    s.mode == "full" and s.chroma != "resample" and not s.sampled and self.temporal is None,
                ),
            )
        )
        if s.spp > 1:
            d["SPP_N"] = s.spp
        if self.grid.scale > 1:
            d["GRID_OUT"] = None
        return d

    def render(
        self, head: F64, eyes: F64, centres: Centres, frame_tag: int, aov: str | None = None
    ) -> TemporalReport | None:
        """One frame into the output texture (``aov``: "eye" / "world" also writes the bound AOV buffers;
        such a re-trace neither jitters nor touches the temporal history). Returns the temporal state
        after the frame (temporal accumulate), else None."""
        target = self.output.texture if self.grid.out is None else self.grid.out
        common = {**self.lens, "u_frame_tag": frame_tag}
        temporal = self.temporal if aov is None else None
        report = None
        if temporal is not None:
            common["u_jitter"] = temporal.current_jitter()
            common["u_cell_offset"] = temporal.current_offset()
        if not self._trace(head, eyes, centres, common, aov, target):
            source = None
            if temporal is not None:
                grid = self.grid
                mask = grid.mask if self.settings.fov == "sdk" else None
                cam = {**common, **self.scene.uniforms(head, eyes)}
                sparse = (grid.reconstruction(), grid.tiers) if self.settings.sampled else None
                report = temporal.accumulate(
                    self.programs, self.grid_hmd, grid.hdr, grid.luts[0], mask, cam, (head, eyes), sparse
                )
                source = temporal.latest
            self._resolve(head, eyes, common, target, source)
        if self.grid.out is not None:
            self._upscale(self.grid.out)
        return report

    def _trace(
        self,
        head: F64,
        eyes: F64,
        centres: Centres,
        common: dict[str, UniformValue],
        aov: str | None,
        target: moderngl.Texture,
    ) -> bool:
        """The trace pass, and the reconstruction of sampled modes. True when the output is complete
        (full mode writes it itself; reconstruction without resample does too)."""
        s, grid = self.settings, self.grid
        vw, vh = self.grid_hmd.viewport_size
        self.scene.bind()
        grid.hdr.bind_to_image(0, read=True, write=True)
        grid.luts[0].bind_to_image(4, read=True, write=False)
        grid.luts[1].bind_to_image(5, read=True, write=False)
        target.bind_to_image(2, read=False, write=True)
        if s.fov == "sdk":
            grid.mask.bind_to_image(3, read=True, write=False)
        if s.mode == "matched":
            grid.upload_matched_tiers(self.grid_hmd, self.quality, centres)
            grid.tiers.bind_to_image(1, read=True, write=False)
        elif s.sampled:
            assert self.radii is not None  # set for the ring-tiered modes
            grid.upload_tiers(self.grid_hmd, self.radii, centres, _MIN_TIER[s.min_spacing])
            grid.tiers.bind_to_image(1, read=True, write=False)
        defines = self.defines()
        temporal = self.temporal is not None and aov is None  # an AOV re-trace casts the pixel centres
        offset = temporal and s.sampled  # sampled modes move the traced pixel of each cell instead
        defines.update(
            _flags(
                ("AOV", aov is not None),
                ("AOV_WORLD", aov == "world"),
                ("JITTER", temporal and not offset),
                ("CELL_OFFSET", offset),
            )
        )
        if offset:
            assert self.temporal is not None
            self.temporal.depth.bind_to_image(9, read=False, write=True)

        trace = self.programs.compute("k_trace.glsl", defines)
        set_uniforms(trace, {**common, **self.scene.uniforms(head, eyes)})
        if s.sampled:
            trace.run(groups(vw // 4), groups(vh // 4), 2)  # one invocation per 4x4 block
        else:
            trace.run(groups(vw), groups(vh), 2)
        self.ctx.memory_barrier()
        if "DIRECT_OUT" in defines:
            return True  # full mode wrote the output itself
        if not s.sampled:
            return False
        self.reconstruct(common, offset)
        return s.chroma != "resample" and not offset

    def reconstruct(self, common: dict[str, UniformValue], offset: bool = False) -> None:
        """Fill the untraced pixels of a sampled frame from the HDR image's samples (alpha = the frame
        tag in ``common``): bilinear, or Catmull-Rom (k_reconstruct_cubic.glsl) with ``reconstruct``
        "cubic"; into the output, or (chroma resample; ``offset``: temporal accumulation, lattices shifted
        by ``common``'s u_cell_offset) the reconstruction image."""
        s, grid = self.settings, self.grid
        vw, vh = self.grid_hmd.viewport_size
        grid.hdr.bind_to_image(0, read=True, write=True)
        fov = ("FOV_SDK", s.fov == "sdk")
        if s.fov == "sdk":
            grid.mask.bind_to_image(3, read=True, write=False)
        cubic = s.reconstruct == "cubic"
        if cubic:
            for spacing in (4, 2):
                fill = self.programs.compute("k_reconstruct_cubic.glsl", {**_flags(fov), "SPACING": spacing})
                set_uniforms(fill, common)
                fill.run(groups(vw // 4), groups(vh // 4), 2)
                self.ctx.memory_barrier()
        resample = s.chroma == "resample" or offset
        rdef = _flags(
            fov,
            ("RESAMPLE_OUT", resample),
            ("GRID_OUT", grid.scale > 1),
            ("CUBIC", cubic),
            ("CELL_OFFSET", offset),
        )
        recon = self.programs.compute("k_reconstruct.glsl", rdef)
        set_uniforms(recon, common)
        if resample:
            grid.reconstruction().bind_to_image(7, read=False, write=True)
        else:
            target = self.output.texture if grid.out is None else grid.out
            target.bind_to_image(2, read=False, write=True)
        extra = 1 if offset else 0  # the shifted blocks at the eye's top and left edge
        recon.run(groups(vw // 4 + extra), groups(vh // 4 + extra), 2)
        self.ctx.memory_barrier()

    def _resolve(
        self,
        head: F64,
        eyes: F64,
        common: dict[str, UniformValue],
        target: moderngl.Texture,
        source: moderngl.Texture | None = None,
    ) -> None:
        """The resolve into the output: chroma resample's R and B taps at the lens table's source points,
        the guard band's own rays where a tap would leave the valid image; chroma off (temporal only) a
        tonemap. ``source``: the image to resolve (default the traced or reconstructed one)."""
        s, grid = self.settings, self.grid
        vw, vh = self.grid_hmd.viewport_size
        history = source is not None
        if source is None:
            source = grid.reconstruction() if s.sampled else grid.hdr
        resample = s.chroma == "resample"
        all_valid = not s.sampled and s.fov == "panel" and resample
        rdef = _flags(
            ("FOV_SDK", s.fov == "sdk"),
            ("CHROMA_RESAMPLE", resample),
            ("ALL_VALID", all_valid),
            ("GRID_OUT", grid.scale > 1),
            ("GUARD", resample),
            ("HISTORY_IN", history),
        )
        if resample:
            self._trace_guard(common, head, eyes)
        resolve = self.programs.compute("k_resolve.glsl", rdef)
        set_uniforms(resolve, common)
        if resample:
            grid.guard.bind_to_image(7, read=True, write=False)  # unit 7 (the reconstruction's) is free here
            assert grid.guard_rad is not None  # made with the guard map
            grid.guard_rad.bind_to_image(8, read=True, write=False)
            grid.luts[2].bind_to_image(6, read=True, write=False)
        source.bind_to_image(0, read=True, write=False)
        target.bind_to_image(2, read=False, write=True)
        if all_valid:
            source.use(location=0)
            set_uniforms(resolve, {"u_hdr_tex": 0})
        resolve.run(groups(vw), groups(vh), 2)
        self.ctx.memory_barrier()

    def _trace_guard(self, common: dict[str, UniformValue], head: F64, eyes: F64) -> None:
        """The guard band's own R / B rays (k_guard.glsl), before the resolve reads them."""
        grid = self.grid
        assert grid.guard_list is not None and grid.guard_rad is not None  # upload_guard made them
        gdef = self.scene.defines(self.settings.shader, self.bvh)
        if self.settings.sampled:
            gdef["SAMPLED"] = None  # counted in their block's tier
            grid.tiers.bind_to_image(1, read=True, write=False)
        prog = self.programs.compute("k_guard.glsl", gdef)
        set_uniforms(prog, {**common, **self.scene.uniforms(head, eyes), "u_guard_n": grid.guard_n})
        grid.guard_list.bind_to_storage_buffer(15)
        grid.luts[0].bind_to_image(4, read=True, write=False)
        grid.luts[1].bind_to_image(5, read=True, write=False)
        grid.guard_rad.bind_to_image(8, read=False, write=True)
        if grid.guard_n:
            prog.run(-(-grid.guard_n // 64))
        self.ctx.memory_barrier()

    def _upscale(self, grid_out: moderngl.Texture) -> None:
        """Expand a scaled grid's output to every display pixel (upscale.frag.glsl, a fragment pass)."""
        fov_sdk = self.settings.fov == "sdk"
        prog, vao = self.programs.draw("upscale.frag.glsl", _flags(("FOV_SDK", fov_sdk)))
        gw, gh = self.grid_hmd.viewport_size
        vw, vh = self.hmd.viewport_size
        values: dict[str, UniformValue] = {
            "u_grid": (gw, gh),
            "u_viewport": (vw, vh),
            "u_scale": float(self.grid.scale),
            "u_grid_tex": 0,
        }
        if fov_sdk:  # the fallback's coarser levels at the FOV edge (upscale.frag.glsl), and the mask
            grid_out.build_mipmaps(0, 2)
            grid_out.filter = (moderngl.LINEAR_MIPMAP_NEAREST, moderngl.LINEAR)
            self.display_grid.mask.use(location=1)
            values["u_fov_mask"] = 1
        else:
            grid_out.filter = (moderngl.LINEAR, moderngl.LINEAR)
        grid_out.use(location=0)
        set_uniforms(prog, values)
        self.output.bind()
        vao.render(moderngl.TRIANGLES, vertices=3)
        self.ctx.memory_barrier()
