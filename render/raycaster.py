"""The lens-matched GLSL compute raycaster for the DK2 (moderngl; GL 4.3 compute shaders).

One long-lived object per GL context: ``Raycaster(ctx, hmd, scene, settings)``, then per frame
``render(head_q, eye_positions, gaze) -> FrameStats`` and ``update_settings()`` between frames. The
image lands in ``output_texture`` (1920 x 1080 rgba8, texel (x, y) = display pixel (x, y), row 0 at the
top, left eye in columns 0-959), which the presenter can sample directly; ``read_image()`` copies it out.

The direct modes (full / adaptive / foveated / matched) run render/direct.py's passes on the current
render scale's grid (render/grid.py); ``conventional`` is the SDK baseline in the same renderer
(render/baseline.py). The scene's buffers live in render/gpu_scene.py, compiled programs in
render/gl_resources.py. Ray counts come from GPU atomics (a shader storage buffer, summed per workgroup,
render/frame_stats.py), GPU time from timer queries.
"""

from __future__ import annotations

import dataclasses
import math
import time

import moderngl
import numpy as np
from numpy.typing import ArrayLike, NDArray
from riftd.render.baseline import ConventionalPipeline, PipelineKey
from riftd.render.bvh import Bvh
from riftd.render.direct import DirectPipeline
from riftd.render.frame_stats import (
    CTR_PER_EYE,
    FrameInfo,
    FrameStats,
    frame_stats,
    read_counters,
)
from riftd.render.gl_resources import OutputTarget, ProgramCache, UniformValue, lens_uniforms
from riftd.render.gl_shaders import assemble
from riftd.render.gpu_scene import GpuScene
from riftd.render.grid import Centres, Grid
from riftd.render.optics import Hmd
from riftd.render.readback import AovArray, lens_probe, read_aovs
from riftd.render.scene import Scene
from riftd.render.settings import (
    AOV_FRAMES,
    AOVS,
    RenderSettings,
)
from riftd.render.temporal import TemporalState

from riftd.core import quat

__all__ = ["Raycaster"]

F64 = NDArray[np.float64]
_TAG_LIMIT = 1 << 24  # frame tags are exact integers in float32 alpha up to here
_NO_RING_DEG = 1e9  # a ring radius no eccentricity reaches
_MAX_BASELINES = 8  # conventional pipelines kept (eye buffers are large: a few densities only)


class Raycaster:
    """GLSL compute raycaster; see the module docstring. Not thread-safe: one GL context, one thread."""

    def __init__(
        self, ctx: moderngl.Context, hmd: Hmd, scene: Scene, settings: RenderSettings | None = None
    ) -> None:
        self.ctx = ctx
        self.base_hmd = hmd
        self.hmd: Hmd = hmd
        self.scene = scene
        self.programs = ProgramCache(ctx)
        self._frame = 0
        self._last_pose: tuple[F64, F64, ArrayLike | None] | None = None
        w, h = hmd.resolution
        self.width, self.height = w, h
        self.output = OutputTarget(ctx, (w, h))
        self._grids: dict[int, Grid] = {1: Grid(ctx, (w, h), 1)}
        self._counters = ctx.buffer(reserve=2 * CTR_PER_EYE * 4)
        self._query = ctx.query(time=True)
        # llvmpipe runs compute dispatches on the CPU outside its timer-query bracket (elapsed reads 0 or
        # garbage), so GPU time is only reported where the driver measures it.
        self.gpu_timer = "llvmpipe" not in str(ctx.info.get("GL_RENDERER", "")).lower()
        self.gpu_scene = GpuScene(ctx, scene, self._counters)
        self._baselines: dict[PipelineKey, ConventionalPipeline] = {}
        self._temporal: TemporalState | None = None  # made on the first temporal setting
        self.settings = RenderSettings()
        self._pipeline: DirectPipeline | ConventionalPipeline  # set by update_settings
        self.update_settings(settings or RenderSettings())

    # ------------------------------------------------------------------------------------ settings
    def update_settings(self, settings: RenderSettings, reset_reason: str = "settings") -> None:
        """Switch mode/chroma/fov/... between frames; programs are compiled once per variant and cached.
        ``reset_reason``: what a temporal history reset by this change reports (the daemon says which
        of its inputs changed the settings: "config", "governor").

        On an error (invalid settings, a lens override the Hmd rejects) the previous settings stay active.
        """
        settings = settings.validate()
        changes = {
            k: v
            for k, v in (
                ("model", settings.model),
                ("spline", settings.spline),
                ("power_p", settings.power_p),
                ("eye_relief_m", settings.eye_relief_m),
            )
            if v is not None
        }
        hmd = self.base_hmd.replace(**changes) if changes else self.base_hmd
        scale = settings.scale if settings.mode != "conventional" else 1
        grid_hmd = hmd.at_scale(scale)
        if scale not in self._grids:
            self._grids[scale] = Grid(self.ctx, grid_hmd.resolution, scale)
        grid = self._grids[scale]
        # conventional uses the mask too: its warp shows exactly the pixels the SDK FOV rectangle covers;
        # a scaled grid's upscale pass masks the display pixels with the full-resolution one
        if settings.fov == "sdk" or settings.mode == "conventional":
            self._grids[1].upload_fov_mask(hmd)
            if scale > 1:
                grid.upload_fov_mask(grid_hmd)
        if settings.mode == "conventional":
            if self.gpu_scene.uses_bvh(settings.bvh):
                self.gpu_scene.ensure_bvh()
            pipeline: DirectPipeline | ConventionalPipeline = self._conventional(settings, hmd)
        else:
            if settings.chroma == "resample":
                grid.upload_guard(grid_hmd, settings.fov)
            lens = lens_uniforms(grid_hmd.gl_uniforms())
            grid.build_lens_lut(self.programs, grid_hmd, lens)
            if self.gpu_scene.uses_bvh(settings.bvh):
                self.gpu_scene.ensure_bvh()
            pipeline = self._direct(settings, hmd, scale, self._radii(settings, hmd), lens)
        if settings.temporal != "off" and isinstance(pipeline, DirectPipeline):
            if self._temporal is None:
                self._temporal = TemporalState(self.ctx, grid_hmd.resolution)
            if settings != self.settings and self._temporal.frames > 0:
                self._temporal.reset(reset_reason)  # a mode or setting change: the history no longer fits
            pipeline = dataclasses.replace(pipeline, temporal=self._temporal)
        self.hmd, self.settings, self._pipeline = hmd, settings, pipeline

    def reset_temporal(self, reason: str) -> None:
        """Forget the temporal history (the next frame starts afresh, reporting ``reason``), e.g. after
        a frame nobody sees."""
        if self._temporal is not None:
            self._temporal.reset(reason)

    def _radii(self, settings: RenderSettings, hmd: Hmd) -> tuple[float, ...] | None:
        """The tier rings in degrees of eccentricity (sampled modes), else None."""
        samp = hmd.config["sampling"]
        if settings.mode == "adaptive":
            radii = settings.tiers if settings.tiers is not None else samp["adaptive_radii_deg"]
            return tuple(float(r) for r in radii)
        if settings.mode == "foveated":
            fovea = float(samp["fovea_deg"] if settings.fovea_deg is None else settings.fovea_deg)
            falloff = float(samp["falloff_deg"] if settings.falloff_deg is None else settings.falloff_deg)
            return (fovea + falloff, fovea + 3.0 * falloff)
        if settings.mode == "full" and settings.min_spacing > 1:
            return (_NO_RING_DEG, _NO_RING_DEG)  # every block on the min_spacing lattice
        return None

    def _direct(
        self,
        settings: RenderSettings,
        hmd: Hmd,
        scale: int,
        radii: tuple[float, ...] | None,
        lens: dict[str, UniformValue],
    ) -> DirectPipeline:
        """The direct passes for ``settings`` (``lens``: the lens uniforms on the scale's grid)."""
        grid_hmd = hmd.at_scale(scale)
        return DirectPipeline(
            ctx=self.ctx,
            programs=self.programs,
            scene=self.gpu_scene,
            output=self.output,
            settings=settings,
            hmd=hmd,
            grid=self._grids[scale],
            grid_hmd=grid_hmd,
            display_grid=self._grids[1],
            radii=radii,
            lens=lens,
            bvh=self.gpu_scene.uses_bvh(settings.bvh),
        )

    def _conventional(self, settings: RenderSettings, hmd: Hmd) -> ConventionalPipeline:
        key = ConventionalPipeline.key_for(hmd, settings)
        if key not in self._baselines:
            if len(self._baselines) >= _MAX_BASELINES:
                self._baselines.pop(next(iter(self._baselines))).release()
            mask = self._grids[1].mask
            self._baselines[key] = ConventionalPipeline(self.gpu_scene, self.output, mask, hmd, settings)
        return self._baselines[key]

    # ------------------------------------------------------------------------------ current state
    @property
    def output_texture(self) -> moderngl.Texture:
        """The frame: 1920 x 1080 rgba8, texel (x, y) = display pixel (x, y), row 0 at the top."""
        return self.output.texture

    @property
    def grid(self) -> Grid:
        """The current render scale's working images (the HDR samples, tier map, lens tables...)."""
        return self._grids[self.settings.scale if self.settings.mode != "conventional" else 1]

    @property
    def grid_hmd(self) -> Hmd:
        """The optics on the current grid (``Hmd.at_scale`` of the render scale)."""
        return self._pipeline.grid_hmd if isinstance(self._pipeline, DirectPipeline) else self.hmd

    @property
    def radii(self) -> tuple[float, ...] | None:
        """The current tier rings in degrees (sampled modes), else None."""
        return self._pipeline.radii if isinstance(self._pipeline, DirectPipeline) else None

    @property
    def direct(self) -> DirectPipeline | None:
        """The direct passes in use (direct modes), else None."""
        return self._pipeline if isinstance(self._pipeline, DirectPipeline) else None

    @property
    def baseline(self) -> ConventionalPipeline | None:
        """The conventional pipeline in use (conventional mode), else None."""
        return self._pipeline if isinstance(self._pipeline, ConventionalPipeline) else None

    @property
    def fov_mask_texture(self) -> moderngl.Texture:
        """The uploaded per-pixel SDK FOV mask (r8ui, 1 = shown) of the display, for the conventional warp."""
        return self._grids[1].mask

    @property
    def bvh(self) -> Bvh | None:
        """The scene's BVH once a setting has used it (built on first use, from the disk cache where it can)."""
        return self.gpu_scene.bvh

    @property
    def bvh_from_cache(self) -> bool:
        return self.gpu_scene.bvh_from_cache

    def uses_bvh(self) -> bool:
        """Whether the current settings traverse a BVH (see RenderSettings.bvh)."""
        return self.gpu_scene.uses_bvh(self.settings.bvh)

    def features(self) -> frozenset[str]:
        return self.gpu_scene.features(self.settings.shader, self.uses_bvh())

    def scene_defines(self) -> dict[str, object]:
        return self.gpu_scene.defines(self.settings.shader, self.uses_bvh())

    def source(self, kernel: str = "k_trace.glsl", **extra: object) -> str:
        """The generated source of a kernel for the current scene and settings (for tests and docs)."""
        direct = self._pipeline
        if not isinstance(direct, DirectPipeline):  # conventional: the direct defines at scale 1
            direct = self._direct(self.settings, self.hmd, 1, None, {})
        return assemble(kernel, {**direct.defines(), **extra})

    # ---------------------------------------------------------------------------------- frames
    def _pose(self, head_q: ArrayLike | None, eye_positions: ArrayLike | None) -> tuple[F64, F64]:
        """Head rotation [3, 3] and world eye positions [2, 3] (the scene's viewer plus the offsets)."""
        q = np.asarray(head_q if head_q is not None else (1.0, 0.0, 0.0, 0.0), dtype=np.float64).reshape(4)
        head = quat.to_matrix(q)
        if eye_positions is None:
            half = self.settings.ipd_m / 2
            eye_positions = (head @ [-half, 0.0, 0.0], head @ [half, 0.0, 0.0])
        eyes = np.asarray(eye_positions, dtype=np.float64).reshape(2, 3)
        if not np.isfinite(eyes).all():
            raise ValueError(f"eye positions must be finite, got {eye_positions!r}")
        return head, eyes + np.asarray(self.scene.viewer)

    def _centre_tans(self, gaze: ArrayLike | None) -> Centres:
        """Per-eye tier centre as a tan-angle: the gaze (foveated, matched) or the lens axis."""
        if self.settings.mode not in ("foveated", "matched") or gaze is None:
            return ((0.0, 0.0), (0.0, 0.0))
        g = np.asarray(gaze, dtype=np.float64).reshape(2, 2)
        if not np.isfinite(g).all():
            raise ValueError(f"gaze must be finite tan-angles, got {gaze!r}")
        return ((float(g[0, 0]), float(g[0, 1])), (float(g[1, 0]), float(g[1, 1])))

    def _next_tag(self) -> None:
        self._frame += 1
        if self._frame >= _TAG_LIMIT:
            self._frame = 1
            for grid in self._grids.values():
                grid.hdr.write(bytes(grid.hdr.width * grid.hdr.height * 16))

    def render(
        self,
        head_q: ArrayLike | None = None,
        eye_positions: ArrayLike | None = None,
        gaze: ArrayLike | None = None,
    ) -> FrameStats:
        """Render one stereo frame for a head pose (w, x, y, z; head -> world) and world eye offsets.

        ``eye_positions``: (left, right) eye positions relative to the scene's viewer point, e.g. from
        tracking's neck model; default +-IPD/2 along the head's x axis. ``gaze``: per-eye tan-angles for
        foveated mode (default the settings' gaze, else the lens axis).
        """
        t0 = time.perf_counter()
        head, eyes = self._pose(head_q, eye_positions)
        gaze = gaze if gaze is not None else self.settings.gaze
        self._last_pose = (head, eyes, gaze)
        self._next_tag()
        self._counters.write(bytes(2 * CTR_PER_EYE * 4))
        temporal = None
        with self._query:
            if isinstance(self._pipeline, ConventionalPipeline):
                self._pipeline.render(head, eyes, self.settings)
            else:
                temporal = self._pipeline.render(head, eyes, self._centre_tans(gaze), self._frame)
        counts = read_counters(self._counters.read())
        wall_ms = (time.perf_counter() - t0) * 1e3
        gpu_ms = self._query.elapsed / 1e6 if self.gpu_timer else math.nan
        s = self.settings
        info = FrameInfo(self._frame, s.mode, s.chroma, s.fov, self.grid.scale, s.sampled)
        stats = frame_stats(counts, info, gpu_ms, wall_ms)
        stats.temporal = temporal.as_dict() if temporal is not None else None
        return stats

    # ---------------------------------------------------------------------------------- outputs
    def read_image(self) -> NDArray[np.uint8]:
        """The last frame as uint8 [1080, 1920, 3], row 0 at the top."""
        return self.output.read_rgb()

    def aov(self, name: str, frame: str = "eye") -> AovArray:
        """Re-trace the last frame's primary rays and return one AOV (direct modes only); the AOVs and
        their layouts are listed in render/readback.py."""
        return self.aovs((name,), frame)[name]

    def aovs(self, names: tuple[str, ...] = AOVS, frame: str = "eye") -> dict[str, AovArray]:
        """Several AOVs from one re-trace (see aov())."""
        for name in names:
            if name not in AOVS:
                raise ValueError(f"aov must be one of {AOVS}, got {name!r}")
        if frame not in AOV_FRAMES:
            raise ValueError(f"aov frame must be one of {AOV_FRAMES}, got {frame!r}")
        pipeline = self._pipeline
        if not isinstance(pipeline, DirectPipeline):
            raise ValueError("AOVs are per display-pixel ray: use a direct mode (full, adaptive, foveated)")
        if self.settings.spp != 1 or self.settings.scale != 1:
            raise ValueError("AOVs need spp = 1 and scale = 1 (one ray per display pixel)")
        if self._last_pose is None:  # no frame yet: the default pose (the re-trace needs no image)
            self._last_pose = (*self._pose(None, None), self.settings.gaze)
        head, eyes, gaze = self._last_pose

        def trace() -> None:
            self._counters.write(bytes(2 * CTR_PER_EYE * 4))
            self._frame = self._frame + 1 if self._frame + 1 < _TAG_LIMIT else 1
            pipeline.render(head, eyes, self._centre_tans(gaze), self._frame, aov=frame)

        return read_aovs(self.ctx, (self.width, self.height), names, trace)

    def lens_probe(self, px: ArrayLike, py: ArrayLike, eye: ArrayLike) -> F64:
        """The GLSL lens model at framebuffer points: tan-angles [..., 3 (R, G, B), 2], like Hmd.forward."""
        return lens_probe(self.ctx, self.programs, lens_uniforms(self.hmd.gl_uniforms()), px, py, eye)

    def tier_map(self) -> NDArray[np.uint8]:
        """The GPU's block tiers of the last sampled frame: uint8 [2 eyes, 270, 240]."""
        tiers = self.grid.tiers
        t = np.frombuffer(tiers.read(), np.uint8).reshape(tiers.height, tiers.width)
        nbx = tiers.width // 2
        return np.stack([t[:, :nbx], t[:, nbx:]])

    def release(self) -> None:
        self.programs.release()
        self.gpu_scene.release()
        self.output.release()
        for grid in self._grids.values():
            grid.release()
        self._counters.release()
        if self._temporal is not None:
            self._temporal.release()
        for b in self._baselines.values():
            b.release()
        self._baselines.clear()
