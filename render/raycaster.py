"""The lens-matched GLSL compute raycaster for the DK2 (moderngl; GL 4.3 compute shaders).

One long-lived object per GL context: ``Raycaster(ctx, hmd, scene, settings)``, then per frame
``render(head_q, eye_positions, gaze) -> FrameStats`` and ``update_settings()`` between frames. The
image lands in ``output_texture`` (1920 x 1080 rgba8, texel (x, y) = display pixel (x, y), row 0 at the
top, left eye in columns 0-959), which the presenter can sample directly; ``read_image()`` copies it out.

Direct modes (full / adaptive / foveated) generate each display pixel's ray through the lens model
(render/shaders/lens.glsl, uniforms from ``Hmd.gl_uniforms()``): each 4x4 block's tier comes from the
uploaded tier map (render/raycount.py, float64, so the GPU's counts equal the analytic ones), trace passes
run per lattice spacing (4, 2, 1) so invocations stay coherent, reconstruction passes fill untraced
lattice points bilinearly (coarse to fine), and a resolve pass tonemaps into the output and applies the
FOV mask; with chroma resample it reads R and B at their source points, and where a source point leaves
the valid image it uses that channel's own ray, traced beforehand by a compact guard pass over the
guard band's pixels (raycount.guard_map, k_guard.glsl). At render scale 2 all of it runs on a
half-resolution grid and one fragment pass upscales it to the display (RenderSettings.scale). ``conventional`` is the
SDK baseline in the same renderer (render/baseline.py).
Ray counts come from GPU atomics (shader storage buffer, summed per workgroup), GPU time from timer queries.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from typing import TYPE_CHECKING, Any

import moderngl
import numpy as np
from riftd.render.gl_shaders import assemble
from riftd.render.optics import Hmd
from riftd.render.scene import Scene

if TYPE_CHECKING:
    from riftd.render.baseline import ConventionalPipeline
    from riftd.render.bvh import Bvh

MODES = ("full", "adaptive", "foveated", "conventional")
BASELINES = ("sdk", "clamp", "black")  # conventional's warp: see render/baseline.py
CHROMAS = ("off", "rgb", "resample")
FOVS = ("panel", "sdk")
AOVS = ("origin", "raydir", "depth", "id", "prim")
AOV_FRAMES = ("eye", "world")
BVH_CHOICES = ("auto", "on", "off")
# "auto" traverses a BVH for scenes with meshes, and for analytic objects only from this many (spheres and
# boxes): below it the per-object loops cost less than the traversal.
BVH_AUTO_MIN_OBJECTS = 16
TEXTURE_UNIT_BASE = 3  # sampler unit of the mesh textures (k_resolve samples the HDR image on unit 0)
TIER_NAMES = ("1x1", "2x2", "4x4")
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

# Counter slots, as in shaders/counters.glsl: per eye 16 uints.
CTR_PER_EYE, CTR_SHADOW, CTR_REFLECTION, CTR_RECONSTRUCTED, CTR_HOLES = 16, 9, 10, 11, 12
# Conventional eye-buffer density: one range for the CLI, the daemon config and these settings
# (0.1 = a 118 x 146 eye buffer, 3.0 = 3546 x 4383, about 2 x 124 MB of rgba16f).
DENSITY_RANGE = (0.1, 3.0)
_TAG_LIMIT = 1 << 24  # frame tags are exact integers in float32 alpha up to here
_GROUP = 8
_NO_RING_DEG = 1e9  # a ring radius no eccentricity reaches
_MIN_TIER = {1: 0, 2: 1, 4: 2}  # min_spacing -> lowest tier index (TIER_NAMES)
RENDER_SCALES = (1, 2)  # display pixels per grid pixel and axis (RenderSettings.scale)


@dataclass(frozen=True)
class RenderSettings:
    """What to render. ``None`` fields take the HMD config's ``[sampling]`` defaults.

    - mode: full | adaptive | foveated | conventional; fov: panel | sdk (black outside the SDK's
      DefaultEyeFov rectangle).
    - chroma: off (one green-tan ray per pixel for all channels) | rgb (one ray per channel, each with its
      own tan-angle) | resample (one green-tan ray per pixel; R and B read bilinearly from the traced
      image at the display points whose green ray has that channel's tan: CA corrected without extra rays).
    - density: conventional eye-buffer pixel density (1.0 = 1182 x 1461 per eye), DENSITY_RANGE.
    - baseline: conventional warp sampling: sdk (clamp-to-edge taps and the SDK's edge vignette, as
      LibOVR 0.4.4 shipped it) | clamp (clamp-to-edge, no vignette) | black (0 outside the eye buffer).
    - tiers: adaptive ring radii in degrees of eccentricity from the lens axis (ascending pair).
    - fovea_deg / falloff_deg: foveated rings at fovea + falloff and fovea + 3 falloff around the gaze.
    - gaze: per-eye gaze tan-angles ((lx, ly), (rx, ry)), y up; None = the lens axis. render() may override.
    - model: lens model ("sdk" | "power" | "panotools"), None = the HMD config's; spline / power_p /
      eye_relief_m likewise override the Hmd (None = keep).
    - min_spacing: direct modes trace at most one ray per min_spacing x min_spacing pixels (1, 2 or 4:
      the 1x1 / 2x2 / 4x4 tier lattices; untraced pixels are reconstructed as in adaptive mode). The frame
      governor lowers it to stay in its time budget (riftd/daemon/governor.py). Conventional mode ignores it.
    - scale: render scale of the direct modes, 1 or 2 (RENDER_SCALES): at 2 the pipeline traces and
      reconstructs a half-resolution grid through the same lens model (``Hmd.at_scale``), then one
      upscale pass fills every display pixel bilinearly within its eye (the frame governor's last step,
      dynamic resolution). Ray counts then refer to grid pixels. Conventional mode ignores it.
    - spp: n for n x n stratified sub-samples per pixel (the bench reference; full mode only).
    - shader: "scene" (generated for the scene's features) or "all" (every analytic feature compiled in).
    - bvh: "auto" (a BVH for meshes and for >= BVH_AUTO_MIN_OBJECTS spheres + boxes), "on", or "off"
      (every ray tests every object; the benchmark's comparison).
    """

    mode: str = "full"
    chroma: str = "off"
    fov: str = "panel"
    density: float = 1.0
    baseline: str = "sdk"
    tiers: tuple[float, float] | None = None
    fovea_deg: float | None = None
    falloff_deg: float | None = None
    gaze: tuple[tuple[float, float], tuple[float, float]] | None = None
    model: str | None = None
    spline: str | None = None
    power_p: float | None = None
    eye_relief_m: float | None = None
    min_spacing: int = 1
    scale: int = 1
    spp: int = 1
    shader: str = "scene"
    ipd_m: float = 0.064
    bvh: str = "auto"

    def validate(self) -> RenderSettings:
        def check(ok: object, msg: str) -> None:
            if not ok:
                raise ValueError(f"RenderSettings: {msg}")

        check(self.mode in MODES, f"mode must be one of {MODES}, got {self.mode!r}")
        check(self.chroma in CHROMAS, f"chroma must be one of {CHROMAS}, got {self.chroma!r}")
        check(self.fov in FOVS, f"fov must be one of {FOVS}, got {self.fov!r}")
        lo, hi = DENSITY_RANGE
        check(
            math.isfinite(self.density) and lo <= self.density <= hi,
            f"density must be in [{lo:g}, {hi:g}], got {self.density!r}",
        )
        check(self.baseline in BASELINES, f"baseline must be one of {BASELINES}, got {self.baseline!r}")
        if self.tiers is not None:
            t = tuple(float(v) for v in self.tiers)
            check(
                len(t) == 2 and all(math.isfinite(v) for v in t) and 0 <= t[0] <= t[1],
                f"tiers must be 2 ascending angles >= 0, got {self.tiers!r}",
            )
        for name in ("fovea_deg", "falloff_deg"):
            v = getattr(self, name)
            check(v is None or (math.isfinite(v) and v >= 0), f"{name} must be >= 0, got {v!r}")
        check(self.falloff_deg is None or self.falloff_deg > 0, "falloff_deg must be > 0")
        check(isinstance(self.spp, int) and 1 <= self.spp <= 8, f"spp must be 1..8, got {self.spp!r}")
        check(self.spp == 1 or self.mode == "full", "spp > 1 only in full mode")
        check(self.min_spacing in (1, 2, 4), f"min_spacing must be 1, 2 or 4, got {self.min_spacing!r}")
        check(self.spp == 1 or self.min_spacing == 1, "spp > 1 only with min_spacing 1")
        check(
            isinstance(self.scale, int) and self.scale in RENDER_SCALES,
            f"scale must be one of {RENDER_SCALES}, got {self.scale!r}",
        )
        check(self.spp == 1 or self.scale == 1, "spp > 1 only at scale 1")
        check(self.shader in ("scene", "all"), f"shader must be 'scene' or 'all', got {self.shader!r}")
        check(self.bvh in BVH_CHOICES, f"bvh must be one of {BVH_CHOICES}, got {self.bvh!r}")
        check(math.isfinite(self.ipd_m) and 0 <= self.ipd_m < 0.2, f"ipd_m out of range: {self.ipd_m!r}")
        if self.gaze is not None:
            g = np.asarray(self.gaze, dtype=np.float64)
            check(
                g.shape == (2, 2) and np.isfinite(g).all(),
                f"gaze must be ((lx, ly), (rx, ry)), got {self.gaze!r}",
            )
        return self


@dataclass
class FrameStats:
    """One frame's exact accounting (GPU atomics) and timing.

    ``gpu_ms`` is the timer-query time (NaN where the driver cannot time compute work, e.g. llvmpipe);
    ``wall_ms`` the host time of render() including the counter read-back (a full sync).
    ``holes``: displayed pixels without a value (always 0 unless reconstruction is broken).
    """

    rays: dict
    pixels_reconstructed: int
    gpu_ms: float
    wall_ms: float
    holes: int = 0
    frame: int = 0
    mode: str = ""
    chroma: str = ""
    fov: str = ""
    scale: int = 1  # grid scale the frame was traced at (counts refer to that grid)
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        """Plain JSON-able dict (NaN times become None)."""
        d = asdict(self)
        for k in ("gpu_ms", "wall_ms"):
            if not math.isfinite(d[k]):
                d[k] = None
        return d


def quat_to_matrix(q: Any) -> np.ndarray:
    """Rotation matrix for a (w, x, y, z) quaternion; renormalised, identity for a zero/non-finite input."""
    q = np.asarray(q, dtype=np.float64).reshape(4)
    n = float(np.linalg.norm(q))
    if not (math.isfinite(n) and n > 1e-12):
        return np.eye(3)
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _groups(n: int, step: int = 1) -> int:
    """Workgroups covering the lattice points 0, step, 2 step, ... < n."""
    points = -(-n // step)
    return max(1, -(-points // _GROUP))


class _Grid:
    """The direct modes' working images at one render scale: HDR samples, per-pixel lens tables, tier map,
    FOV mask, guard map and (scale > 1) the grid's own output, which the upscale pass expands. Each upload
    remembers the key it was made for, so a switch of scale or lens rebuilds only what changed."""

    def __init__(self, ctx: moderngl.Context, size: tuple[int, int], scale: int) -> None:
        w, h = size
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
        self.lut_key: tuple | None = None
        self.mask_key: tuple | None = None
        self.tier_key: tuple | None = None
        self.guard_key: tuple | None = None

    def textures(self) -> list[moderngl.Texture]:
        extra = [t for t in (self.recon, self.out, self.guard_rad) if t is not None]
        return [self.hdr, self.tiers, self.mask, self.guard, *self.luts, *extra]

    def release(self) -> None:
        for tex in self.textures():
            tex.release()
        if self.guard_list is not None:
            self.guard_list.release()


class Raycaster:
    """GLSL compute raycaster; see the module docstring. Not thread-safe: one GL context, one thread."""

    def __init__(
        self, ctx: moderngl.Context, hmd: Hmd, scene: Scene, settings: RenderSettings | None = None
    ) -> None:
        self.ctx = ctx
        self.base_hmd = hmd
        self.hmd: Hmd = hmd
        self.scene = scene
        self._programs: dict[tuple, moderngl.ComputeShader] = {}
        self._frame = 0
        self._last_pose: tuple[np.ndarray, np.ndarray, Any] | None = None
        self._uniforms: dict[str, Any] = {}
        self.radii: tuple[float, ...] | None = None
        w, h = hmd.resolution
        self.width, self.height = w, h
        self.output_texture = ctx.texture((w, h), 4, dtype="f1")
        self.output_texture.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self._grids: dict[int, _Grid] = {1: _Grid(ctx, (w, h), 1)}
        self._grid = self._grids[1]
        self.grid_hmd: Hmd = hmd  # the optics on the current grid (Hmd.at_scale(settings.scale))
        self._grid_uniforms: dict[str, Any] = {}
        self._draws: dict[tuple, tuple[moderngl.Program, moderngl.VertexArray]] = {}
        self._output_fbo: moderngl.Framebuffer | None = None  # draws into output_texture (bind_output)
        self._counters = ctx.buffer(reserve=2 * CTR_PER_EYE * 4)
        self._query = ctx.query(time=True)
        # llvmpipe runs compute dispatches on the CPU outside its timer-query bracket (elapsed reads 0 or
        # garbage), so GPU time is only reported where the driver measures it.
        self.gpu_timer = "llvmpipe" not in str(ctx.info.get("GL_RENDERER", "")).lower()
        self._scene_buffers: dict[str, tuple[int, moderngl.Buffer]] = {}
        for binding, (name, arr) in enumerate(scene.buffers().items(), start=1):
            self._scene_buffers[name] = (binding, ctx.buffer(np.ascontiguousarray(arr).tobytes()))
        if scene.meshes:
            from riftd.render.bvh import triangle_buffers

            first_mesh_id = len(scene.spheres) + len(scene.planes) + len(scene.boxes)
            for binding, (name, arr) in zip(
                (11, 12), triangle_buffers(scene, first_mesh_id).items(), strict=True
            ):
                self._scene_buffers[name] = (binding, ctx.buffer(np.ascontiguousarray(arr).tobytes()))
        self._base_tex = self._texture_array(scene.textures) if scene.textures else None
        self.bvh: Bvh | None = None  # built on first use, from the disk cache where it can
        self.bvh_from_cache = False
        self._baseline: ConventionalPipeline | None = None
        self._baselines: dict[tuple, ConventionalPipeline] = {}
        self.settings = RenderSettings()
        self.update_settings(settings or RenderSettings())

    # ------------------------------------------------------------------------------------ settings
    #: What _apply_settings changes, restored when it fails.
    _SETTINGS_STATE = (
        "hmd",
        "settings",
        "_uniforms",
        "radii",
        "_baseline",
        "grid_hmd",
        "_grid",
        "_grid_uniforms",
    )

    def update_settings(self, settings: RenderSettings) -> None:
        """Switch mode/chroma/fov/... between frames; programs are compiled once per variant and cached.

        On an error (invalid settings, a lens override the Hmd rejects) the previous settings stay active.
        """
        settings = settings.validate()
        saved = {name: getattr(self, name) for name in self._SETTINGS_STATE}
        try:
            self._apply_settings(settings)
        except Exception:
            for name, value in saved.items():
                setattr(self, name, value)
            raise

    def _apply_settings(self, settings: RenderSettings) -> None:
        changes = {
            k: getattr(settings, k)
            for k in ("model", "spline", "power_p", "eye_relief_m")
            if getattr(settings, k) is not None
        }
        self.hmd = self.base_hmd.replace(**changes) if changes else self.base_hmd
        self.settings = settings
        self._uniforms = self.hmd.gl_uniforms()
        scale = settings.scale if settings.mode != "conventional" else 1
        self.grid_hmd = self.hmd.at_scale(scale)
        self._grid_uniforms = self.grid_hmd.gl_uniforms() if scale > 1 else self._uniforms
        if scale not in self._grids:
            self._grids[scale] = _Grid(self.ctx, self.grid_hmd.resolution, scale)
        self._grid = self._grids[scale]
        samp = self.hmd.config["sampling"]
        if settings.mode == "adaptive":
            self.radii = tuple(settings.tiers if settings.tiers is not None else samp["adaptive_radii_deg"])
        elif settings.mode == "foveated":
            fovea = samp["fovea_deg"] if settings.fovea_deg is None else settings.fovea_deg
            falloff = samp["falloff_deg"] if settings.falloff_deg is None else settings.falloff_deg
            self.radii = (fovea + falloff, fovea + 3.0 * falloff)
        elif settings.mode == "full" and settings.min_spacing > 1:
            self.radii = (_NO_RING_DEG, _NO_RING_DEG)  # every block on the min_spacing lattice
        else:
            self.radii = None
        # conventional uses the mask too: its warp shows exactly the pixels the SDK FOV rectangle covers;
        # a scaled grid's upscale pass masks the display pixels with the full-resolution one
        if settings.fov == "sdk" or settings.mode == "conventional":
            self._upload_fov_mask(self._grids[1], self.hmd)
            if scale > 1:
                self._upload_fov_mask(self._grid, self.grid_hmd)
        if settings.chroma == "resample" and settings.mode != "conventional":
            self._upload_guard(settings.fov)
        if settings.mode != "conventional" and self._grid.lut_key != self.grid_hmd.cache_key:
            self._build_lens_lut()
        if self.uses_bvh():
            self._ensure_bvh()
        if settings.mode == "conventional":
            from riftd.render.baseline import ConventionalPipeline

            key = ConventionalPipeline.key_for(self.hmd, settings)
            if key not in self._baselines:
                if len(self._baselines) >= 8:  # eye buffers are large: keep a few densities only
                    self._baselines.pop(next(iter(self._baselines))).release()
                self._baselines[key] = ConventionalPipeline(self, self.hmd, settings)
            self._baseline = self._baselines[key]

    def _build_lens_lut(self) -> None:
        """Per-pixel tan-angles (and resample source points) from the GLSL lens model, once per lens setting."""
        prog = self.program("k_lens_lut.glsl", {})
        self.set_uniforms(prog, self._lens_uniforms())
        for unit, tex in enumerate(self._grid.luts, start=4):
            tex.bind_to_image(unit, read=False, write=True)
        vw, vh = self.grid_hmd.viewport_size
        prog.run(_groups(vw), _groups(vh), 2)
        self.ctx.memory_barrier()
        self._grid.lut_key = self.grid_hmd.cache_key

    @staticmethod
    def _upload_fov_mask(grid: _Grid, hmd: Hmd) -> None:
        # The SDK FOV mask per pixel from the optics reference, so the GPU's per-pixel decisions equal the
        # analytic counts exactly (float32 rounding right at the rectangle's edge would otherwise flip a
        # few pixels).
        from riftd.render.raycount import fov_mask

        if grid.mask_key == hmd.cache_key:
            return
        mask = np.concatenate([fov_mask(hmd, 0), fov_mask(hmd, 1)], axis=1).astype(np.uint8)
        grid.mask.write(np.ascontiguousarray(mask).tobytes())
        grid.mask_key = hmd.cache_key

    def _upload_guard(self, fov: str) -> None:
        """The guard map (which pixels trace their own R / B ray under resample), once per lens and FOV."""
        from riftd.render.raycount import guard_map

        hmd, grid = self.grid_hmd, self._grid
        key = (hmd.cache_key, fov)
        if grid.guard_key != key:
            g = np.concatenate([guard_map(hmd, e, fov) for e in (0, 1)], axis=1)
            grid.guard.write(np.ascontiguousarray(g).tobytes())
            ys, xs = np.nonzero(g)
            entries = np.stack([xs, ys, g[ys, xs], np.zeros_like(xs)], axis=1).astype(np.int32)
            if grid.guard_list is not None:
                grid.guard_list.release()
            grid.guard_list = self.ctx.buffer(np.ascontiguousarray(entries).tobytes() or bytes(16))
            grid.guard_n = len(entries)
            if grid.guard_rad is None:
                grid.guard_rad = self.ctx.texture(grid.guard.size, 2, dtype="f4")
            grid.guard_key = key

    def _upload_tiers(self, gaze: Any) -> None:
        """Block tiers from the float64 reference (raycount.tier_map), so the GPU's per-block decisions and
        hence its ray counts equal the analytic ones even for blocks within float32 rounding of a ring."""
        from riftd.render.raycount import tier_map

        assert self.radii is not None  # set for the sampled modes
        centres = self._centre_tans(gaze)
        min_tier = _MIN_TIER[self.settings.min_spacing]  # the lattice a lowered density allows
        hmd, grid = self.grid_hmd, self._grid
        key = (hmd.cache_key, self.radii, centres, min_tier)
        if grid.tier_key != key:
            blocks = np.concatenate([tier_map(hmd, e, self.radii, centres[e]) for e in (0, 1)], axis=1)
            blocks = np.maximum(blocks, min_tier)
            grid.tiers.write(np.ascontiguousarray(blocks, dtype=np.uint8).tobytes())
            grid.tier_key = key

    @property
    def fov_mask_texture(self) -> moderngl.Texture:
        """The uploaded per-pixel SDK FOV mask (r8ui, 1 = shown) of the display, for the conventional warp."""
        return self._grids[1].mask

    # One size for every layer of the texture array: the largest texture's, at most this many texels a side.
    TEXTURE_MAX_SIZE = 1024

    def _texture_array(self, textures: tuple[np.ndarray, ...]) -> moderngl.TextureArray:
        """The scene's base colour textures as one float16 rgba texture array, each resized to one size."""
        from PIL import Image

        size = min(self.TEXTURE_MAX_SIZE, max(max(t.shape[0], t.shape[1]) for t in textures))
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
        data = np.ascontiguousarray(np.stack(layers), np.float16)
        tex = self.ctx.texture_array((size, size, len(layers)), 4, data.tobytes(), dtype="f2")
        tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        tex.repeat_x = tex.repeat_y = True
        return tex

    def uses_bvh(self) -> bool:
        """Whether the current settings traverse a BVH (see RenderSettings.bvh)."""
        mode = self.settings.bvh
        if mode == "auto":
            return (
                bool(self.scene.meshes)
                or len(self.scene.spheres) + len(self.scene.boxes) >= BVH_AUTO_MIN_OBJECTS
            )
        return mode == "on" and bool(self.scene.meshes or self.scene.spheres or self.scene.boxes)

    def _ensure_bvh(self) -> None:
        if self.bvh is not None:
            return
        from riftd.render.bvh import scene_tree

        tree, self.bvh_from_cache = scene_tree(self.scene)
        self.bvh = tree
        for binding, name, arr in ((9, "bvh_nodes", tree.gpu_nodes()), (10, "bvh_prims", tree.prims)):
            self._scene_buffers[name] = (binding, self.ctx.buffer(np.ascontiguousarray(arr).tobytes()))

    def features(self) -> frozenset[str]:
        f = ALL_FEATURES if self.settings.shader == "all" else self.scene.features
        f = f | ({"HAS_TRIANGLES"} if self.scene.meshes else set())
        return f | {"HAS_BVH"} if self.uses_bvh() else f

    def scene_defines(self) -> dict[str, object]:
        d: dict[str, object] = dict.fromkeys(self.features())
        d["MAX_BOUNCES"] = self.scene.max_bounces  # the bounce loop stops there in both variants
        return d

    def program(self, kernel: str, defines: dict[str, object]) -> moderngl.ComputeShader:
        key = (kernel, tuple(sorted(defines.items())))
        if key not in self._programs:
            self._programs[key] = self.ctx.compute_shader(assemble(kernel, defines))
        return self._programs[key]

    def source(self, kernel: str = "k_trace.glsl", **extra: object) -> str:
        """The generated source of a kernel for the current scene and settings (for tests and docs)."""
        return assemble(kernel, {**self._direct_defines(), **extra})

    def _sampled(self) -> bool:
        """Tiered lattices (classify, trace per block, reconstruct) rather than a ray per pixel."""
        s = self.settings
        return s.mode in ("adaptive", "foveated") or (s.mode == "full" and s.min_spacing > 1)

    def _direct_defines(self) -> dict[str, object]:
        s = self.settings
        d = self.scene_defines()
        if self._sampled():
            d["SAMPLED"] = None
        if s.fov == "sdk":
            d["FOV_SDK"] = None
        if s.chroma == "rgb":
            d["CHROMA_RGB"] = None
        if s.mode == "full" and s.chroma != "resample" and not self._sampled():
            d["DIRECT_OUT"] = None
        if s.spp > 1:
            d["SPP_N"] = s.spp
        if self._grid.scale > 1:
            d["GRID_OUT"] = None
        return d

    # ---------------------------------------------------------------------------------- uniforms
    def set_uniforms(self, prog: moderngl.ComputeShader | moderngl.Program, values: dict[str, Any]) -> None:
        for name, value in values.items():
            if name not in prog:
                continue  # optimised out of this variant
            u = prog[name]
            if not isinstance(u, moderngl.Uniform):
                continue  # a block or attribute of that name: not a plain uniform
            if isinstance(value, np.ndarray):
                value = value.tolist()
            if isinstance(value, list) and value and isinstance(value[0], list | tuple):
                value = [tuple(v) for v in value]
            elif isinstance(value, list) and getattr(u, "array_length", 1) == 1:
                value = tuple(value)
            u.value = value

    def _lens_uniforms(self, display: bool = False) -> dict[str, Any]:
        """The lens model's uniforms on the current grid (``display``: on the display's own pixels)."""
        g = self._uniforms if display else self._grid_uniforms
        keys = (
            "u_model",
            "u_model_centre_px",
            "u_px_per_tan",
            "u_spline_k",
            "u_spline_variant",
            "u_spline_max_r2",
            "u_chroma_mode",
            "u_ca",
            "u_aberration",
            "u_power_p",
            "u_power_r_ref",
            "u_power_tan_ref",
            "u_pano_abcd",
            "u_pano_m_per_unit",
            "u_pano_warp_scale_m",
            "u_pano_m_per_tan",
        )
        u = {k: g[k] for k in keys}
        u["u_viewport"] = tuple(int(v) for v in g["u_viewport_size"])
        return u

    def scene_uniforms(self, head: np.ndarray, eyes: np.ndarray) -> dict[str, Any]:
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
            "u_head": tuple(head.T.reshape(-1).tolist()),  # column-major
            "u_eye_pos": [tuple(e) for e in eyes],
        }

    def bind_scene(self) -> None:
        if self._base_tex is not None:
            self._base_tex.use(location=TEXTURE_UNIT_BASE)
        self._counters.bind_to_storage_buffer(0)
        for binding, buf in self._scene_buffers.values():
            buf.bind_to_storage_buffer(binding)

    # ---------------------------------------------------------------------------------- frames
    def _pose(self, head_q: Any, eye_positions: Any) -> tuple[np.ndarray, np.ndarray]:
        head = quat_to_matrix(head_q if head_q is not None else (1.0, 0.0, 0.0, 0.0))
        if eye_positions is None:
            half = self.settings.ipd_m / 2
            eye_positions = (head @ [-half, 0.0, 0.0], head @ [half, 0.0, 0.0])
        eyes = np.asarray(eye_positions, dtype=np.float64).reshape(2, 3)
        if not np.isfinite(eyes).all():
            raise ValueError(f"eye positions must be finite, got {eye_positions!r}")
        return head, eyes + np.asarray(self.scene.viewer)

    def _centre_tans(self, gaze: Any) -> tuple[tuple[float, float], tuple[float, float]]:
        """Per-eye tier centre as a tan-angle: the gaze (foveated) or the lens axis."""
        if self.settings.mode != "foveated" or gaze is None:
            return ((0.0, 0.0), (0.0, 0.0))
        g = np.asarray(gaze, dtype=np.float64).reshape(2, 2)
        if not np.isfinite(g).all():
            raise ValueError(f"gaze must be finite tan-angles, got {gaze!r}")
        return ((float(g[0, 0]), float(g[0, 1])), (float(g[1, 0]), float(g[1, 1])))

    def render(self, head_q: Any = None, eye_positions: Any = None, gaze: Any = None) -> FrameStats:
        """Render one stereo frame for a head pose (w, x, y, z; head -> world) and world eye offsets.

        ``eye_positions``: (left, right) eye positions relative to the scene's viewer point, e.g. from
        tracking's neck model; default +-IPD/2 along the head's x axis. ``gaze``: per-eye tan-angles for
        foveated mode (default the settings' gaze, else the lens axis).
        """
        t0 = time.perf_counter()
        head, eyes = self._pose(head_q, eye_positions)
        gaze = gaze if gaze is not None else self.settings.gaze
        self._last_pose = (head, eyes, gaze)
        self._frame += 1
        if self._frame >= _TAG_LIMIT:
            self._frame = 1
            for grid in self._grids.values():
                grid.hdr.write(bytes(grid.hdr.width * grid.hdr.height * 16))
        self._counters.write(bytes(2 * CTR_PER_EYE * 4))
        with self._query:
            if self.settings.mode == "conventional":
                assert self._baseline is not None  # set by _apply_settings for this mode
                self._baseline.render(head, eyes)
            else:
                self._render_direct(head, eyes, gaze)
        counts = (
            np.frombuffer(self._counters.read(), dtype=np.uint32).reshape(2, CTR_PER_EYE).astype(np.int64)
        )
        wall_ms = (time.perf_counter() - t0) * 1e3
        gpu_ms = self._query.elapsed / 1e6 if self.gpu_timer else math.nan
        return self._stats(counts, gpu_ms, wall_ms)

    def _render_direct(self, head: np.ndarray, eyes: np.ndarray, gaze: Any, aov: str | None = None) -> None:
        grid = self._grid
        self._trace_grid(head, eyes, gaze, aov, self.output_texture if grid.out is None else grid.out)
        if grid.out is not None:
            self._upscale(grid)

    def _upscale(self, grid: _Grid) -> None:
        """Expand a scaled grid's output to every display pixel (upscale.frag.glsl, a fragment pass)."""
        assert grid.out is not None
        fov_sdk = self.settings.fov == "sdk"
        key = ("upscale", fov_sdk)
        if key not in self._draws:
            defines: dict[str, object] = {"FOV_SDK": None} if fov_sdk else {}
            prog = self.ctx.program(
                vertex_shader=assemble("fullscreen.vert.glsl", {}),
                fragment_shader=assemble("upscale.frag.glsl", defines),
            )
            self._draws[key] = (prog, self.ctx.vertex_array(prog, []))
        prog, vao = self._draws[key]
        gw, gh = self.grid_hmd.viewport_size
        vw, vh = self.hmd.viewport_size
        values: dict[str, Any] = {
            "u_grid": (gw, gh),
            "u_viewport": (vw, vh),
            "u_scale": float(grid.scale),
            "u_grid_tex": 0,
        }
        if fov_sdk:  # the fallback's coarser levels at the FOV edge (upscale.frag.glsl), and the mask
            grid.out.build_mipmaps(0, 2)
            grid.out.filter = (moderngl.LINEAR_MIPMAP_NEAREST, moderngl.LINEAR)
            self._grids[1].mask.use(location=1)
            values["u_fov_mask"] = 1
        else:
            grid.out.filter = (moderngl.LINEAR, moderngl.LINEAR)
        grid.out.use(location=0)
        self.set_uniforms(prog, values)
        self.bind_output()
        vao.render(moderngl.TRIANGLES, vertices=3)
        self.ctx.memory_barrier()

    def bind_output(self) -> moderngl.Framebuffer:
        """Make ``output_texture`` the draw target of the fragment passes that fill it (the render-scale
        upscale, the conventional warp): the whole display, no depth test, culling or blending.

        Leaves this framebuffer bound: whoever draws next in a shared context binds its own (the
        presenter uses ctx.screen each frame); restoring a remembered one could touch a released object.
        """
        if self._output_fbo is None:
            self._output_fbo = self.ctx.framebuffer(color_attachments=[self.output_texture])
        self._output_fbo.use()
        self.ctx.viewport = (0, 0, self.width, self.height)
        self.ctx.disable(moderngl.DEPTH_TEST | moderngl.CULL_FACE | moderngl.BLEND)
        return self._output_fbo

    def _trace_grid(
        self, head: np.ndarray, eyes: np.ndarray, gaze: Any, aov: str | None, target: moderngl.Texture
    ) -> None:
        """Trace, reconstruct and resolve the current grid into ``target`` (rgba8, the grid's size)."""
        s = self.settings
        grid = self._grid
        vw, vh = self.grid_hmd.viewport_size
        lens = self._lens_uniforms()
        common = {**lens, "u_frame_tag": self._frame}
        self.bind_scene()
        grid.hdr.bind_to_image(0, read=True, write=True)
        grid.luts[0].bind_to_image(4, read=True, write=False)
        grid.luts[1].bind_to_image(5, read=True, write=False)
        target.bind_to_image(2, read=False, write=True)
        sampled = self._sampled()
        if s.fov == "sdk":
            grid.mask.bind_to_image(3, read=True, write=False)
        if sampled:
            self._upload_tiers(gaze)
            grid.tiers.bind_to_image(1, read=True, write=False)
        defines = self._direct_defines()
        if aov:
            defines["AOV"] = None
            if aov == "world":
                defines["AOV_WORLD"] = None
        trace = self.program("k_trace.glsl", defines)
        self.set_uniforms(trace, {**common, **self.scene_uniforms(head, eyes)})
        if sampled:
            trace.run(_groups(vw // 4), _groups(vh // 4), 2)  # one invocation per 4x4 block
        else:
            trace.run(_groups(vw), _groups(vh), 2)
        self.ctx.memory_barrier()
        if "DIRECT_OUT" in defines:
            return  # full mode wrote the output itself
        source = grid.hdr
        if sampled:
            resample = s.chroma == "resample"
            rdef: dict[str, object] = {
                k: None
                for k, on in (
                    ("FOV_SDK", s.fov == "sdk"),
                    ("RESAMPLE_OUT", resample),
                    ("GRID_OUT", grid.scale > 1),
                )
                if on
            }
            recon = self.program("k_reconstruct.glsl", rdef)
            self.set_uniforms(recon, common)
            if resample:
                if grid.recon is None:
                    grid.recon = self.ctx.texture(grid.hdr.size, 4, dtype="f4")
                    grid.recon.filter = (moderngl.LINEAR, moderngl.LINEAR)
                    grid.recon.repeat_x = grid.recon.repeat_y = False
                recon_tex = grid.recon
                recon_tex.bind_to_image(7, read=False, write=True)
            recon.run(_groups(vw // 4), _groups(vh // 4), 2)
            self.ctx.memory_barrier()
            if not resample:
                return
            source = recon_tex
        # chroma resample: R and B taps at the lens table's source points
        all_valid = not sampled and s.fov == "panel"
        rdef = {
            k: None
            for k, on in (
                ("FOV_SDK", s.fov == "sdk"),
                ("CHROMA_RESAMPLE", True),
                ("ALL_VALID", all_valid),
                ("GRID_OUT", grid.scale > 1),
            )
            if on
        }
        rdef["GUARD"] = None
        self._trace_guard(common, head, eyes, sampled)
        resolve = self.program("k_resolve.glsl", rdef)
        self.set_uniforms(resolve, common)
        grid.guard.bind_to_image(7, read=True, write=False)  # unit 7 (the reconstruction's) is free here
        assert grid.guard_rad is not None  # made with the guard map
        grid.guard_rad.bind_to_image(8, read=True, write=False)
        source.bind_to_image(0, read=True, write=False)
        grid.luts[2].bind_to_image(6, read=True, write=False)
        if all_valid:
            source.use(location=0)
            resolve["u_hdr_tex"].value = 0
        resolve.run(_groups(vw), _groups(vh), 2)
        self.ctx.memory_barrier()

    def _trace_guard(self, common: dict[str, Any], head: np.ndarray, eyes: np.ndarray, sampled: bool) -> None:
        """The guard band's own R / B rays (k_guard.glsl), before the resolve reads them."""
        grid = self._grid
        assert grid.guard_list is not None and grid.guard_rad is not None  # _upload_guard made them
        gdef: dict[str, object] = dict(self.scene_defines())
        if sampled:
            gdef["SAMPLED"] = None  # counted in their block's tier
            grid.tiers.bind_to_image(1, read=True, write=False)
        prog = self.program("k_guard.glsl", gdef)
        self.set_uniforms(prog, {**common, **self.scene_uniforms(head, eyes), "u_guard_n": grid.guard_n})
        grid.guard_list.bind_to_storage_buffer(15)
        grid.luts[0].bind_to_image(4, read=True, write=False)
        grid.luts[1].bind_to_image(5, read=True, write=False)
        grid.guard_rad.bind_to_image(8, read=False, write=True)
        if grid.guard_n:
            prog.run(-(-grid.guard_n // 64))
        self.ctx.memory_barrier()

    def _stats(self, counts: np.ndarray, gpu_ms: float, wall_ms: float) -> FrameStats:
        s = self.settings
        prim = counts[:, :9].reshape(2, 3, 3)  # eye, tier, channel
        by_eye = [int(v) for v in prim.sum(axis=(1, 2))]
        total = sum(by_eye)
        by_tier = {name: int(prim[:, i].sum()) for i, name in enumerate(TIER_NAMES)}
        by_channel: dict[str, int]
        if s.mode == "conventional" or not self._sampled():
            by_tier = {"1x1": by_tier["1x1"]}
        if s.chroma in ("rgb", "resample") and s.mode != "conventional":
            # resample: g = the traced green rays, r / b = the guard band's own rays
            by_channel = {c: int(prim[:, :, i].sum()) for i, c in enumerate("rgb")}
        else:
            by_channel = {"rgb": total}
        rays = {
            "primary": total,
            "primary_by_eye": by_eye,
            "primary_by_tier": by_tier,
            "primary_by_channel": by_channel,
            "shadow": int(counts[:, CTR_SHADOW].sum()),
            "reflection": int(counts[:, CTR_REFLECTION].sum()),
        }
        return FrameStats(
            rays=rays,
            pixels_reconstructed=int(counts[:, CTR_RECONSTRUCTED].sum()),
            gpu_ms=gpu_ms,
            wall_ms=wall_ms,
            holes=int(counts[:, CTR_HOLES].sum()),
            frame=self._frame,
            mode=s.mode,
            chroma=s.chroma,
            fov=s.fov,
            scale=self._grid.scale,
        )

    # ---------------------------------------------------------------------------------- outputs
    def read_image(self) -> np.ndarray:
        """The last frame as uint8 [1080, 1920, 3], row 0 at the top."""
        raw = np.frombuffer(self.output_texture.read(), dtype=np.uint8)
        return raw.reshape(self.height, self.width, 4)[..., :3].copy()

    def aov(self, name: str, frame: str = "eye") -> np.ndarray:
        """Re-trace the last frame's primary rays and return an AOV (direct modes only).

        - "origin": float32 [1080, 1920, 3 (R, G, B), 3 (x, y, z)] world-space ray origins, NaN where no
          ray is traced.
        - "raydir": float32 [1080, 1920, 3 (R, G, B), 3 (x, y, z)] unit directions in each eye's frame
          (+X right, +Y up, -Z forward; ``frame="world"``: rotated by the head pose, the directions the
          tracer casts), NaN where no ray is traced. With chroma off all three channels hold the one
          (green) ray.
        - "depth": float32 [1080, 1920, 3] distance along the ray to the first hit (scene units), -1 on a
          miss (background), NaN where no ray is traced.
        - "id": int32 [1080, 1920, 3] object index (spheres, planes, boxes in file order, then one per
          [[mesh]]), -1 on a miss, -2 where no ray is traced.
        - "prim": int32 [1080, 1920, 3] index of the hit triangle in ``Scene.triangles()`` (the list
          `riftd scene export` writes), -1 for a miss or an analytic object, -2 where no ray is traced.
        """
        return self.aovs((name,), frame)[name]

    def aovs(self, names: tuple[str, ...] = AOVS, frame: str = "eye") -> dict[str, np.ndarray]:
        """Several AOVs from one re-trace (see aov())."""
        for name in names:
            if name not in AOVS:
                raise ValueError(f"aov must be one of {AOVS}, got {name!r}")
        if frame not in AOV_FRAMES:
            raise ValueError(f"aov frame must be one of {AOV_FRAMES}, got {frame!r}")
        if self.settings.mode == "conventional":
            raise ValueError("AOVs are per display-pixel ray: use a direct mode (full, adaptive, foveated)")
        if self.settings.spp != 1 or self.settings.scale != 1:
            raise ValueError("AOVs need spp = 1 and scale = 1 (one ray per display pixel)")
        if self._last_pose is None:  # no frame yet: the default pose (the re-trace needs no image)
            self._last_pose = (*self._pose(None, None), self.settings.gaze)
        head, eyes, gaze = self._last_pose
        h, w = self.height, self.width
        layout = {
            "raydir": (np.float32, (h, w, 3, 3), np.float32(np.nan)),
            "depth": (np.float32, (h, w, 3), np.float32(np.nan)),
            "id": (np.int32, (h, w, 3), np.int32(-2)),
            "origin": (np.float32, (h, w, 3, 3), np.float32(np.nan)),
            "prim": (np.int32, (h, w, 3), np.int32(-2)),
        }
        bufs = {}
        try:
            for binding, key in ((6, "raydir"), (7, "depth"), (8, "id"), (13, "origin"), (14, "prim")):
                _, shape, fill = layout[key]
                bufs[key] = self.ctx.buffer(reserve=int(np.prod(shape)) * 4)
                bufs[key].clear(chunk=fill.tobytes())
                bufs[key].bind_to_storage_buffer(binding)
            self._counters.write(bytes(2 * CTR_PER_EYE * 4))
            self._frame = self._frame + 1 if self._frame + 1 < _TAG_LIMIT else 1
            self._render_direct(head, eyes, gaze, aov=frame)
            return {
                k: np.frombuffer(bufs[k].read(), layout[k][0]).reshape(layout[k][1]).copy() for k in names
            }
        finally:
            for b in bufs.values():
                b.release()

    def lens_probe(self, px: Any, py: Any, eye: Any) -> np.ndarray:
        """The GLSL lens model at framebuffer points: tan-angles [..., 3 (R, G, B), 2], like Hmd.forward."""
        px, py, eye = np.broadcast_arrays(
            np.asarray(px, np.float32), np.asarray(py, np.float32), np.asarray(eye, np.float32)
        )
        pts = np.stack([px.ravel(), py.ravel(), eye.ravel(), np.zeros(px.size, np.float32)], axis=1)
        prog = self.program("k_lens_probe.glsl", {})
        self.set_uniforms(prog, {**self._lens_uniforms(display=True), "u_n": int(px.size)})
        src = self.ctx.buffer(np.ascontiguousarray(pts, np.float32).tobytes())
        dst = self.ctx.buffer(reserve=max(px.size, 1) * 24)
        try:
            src.bind_to_storage_buffer(0)
            dst.bind_to_storage_buffer(1)
            prog.run(max(1, -(-px.size // 64)))
            out = np.frombuffer(dst.read(), np.float32)[: px.size * 6]
        finally:
            src.release()
            dst.release()
        return out.reshape(*px.shape, 3, 2).astype(np.float64)

    def tier_map(self) -> np.ndarray:
        """The GPU's block tiers of the last sampled frame: uint8 [2 eyes, 270, 240]."""
        tiers = self._grid.tiers
        t = np.frombuffer(tiers.read(), np.uint8).reshape(tiers.height, tiers.width)
        nbx = tiers.width // 2
        return np.stack([t[:, :nbx], t[:, nbx:]])

    def release(self) -> None:
        for p in self._programs.values():
            p.release()
        self._programs.clear()
        for prog, vao in self._draws.values():
            vao.release()
            prog.release()
        self._draws.clear()
        if self._output_fbo is not None:
            self._output_fbo.release()
        for _, buf in self._scene_buffers.values():
            buf.release()
        self.output_texture.release()
        for grid in self._grids.values():
            grid.release()
        if self._base_tex is not None:
            self._base_tex.release()
        self._counters.release()
        for b in self._baselines.values():
            b.release()
        self._baselines.clear()

    def replace_settings(self, **changes: Any) -> None:
        """Convenience: update_settings(replace(self.settings, **changes))."""
        self.update_settings(replace(self.settings, **changes))
