"""`riftd render`: one stereo frame through the DK2 lens model, as a PNG or as an AOV (.npy).

    riftd render --scene spheres --out frame.png
    riftd render --scene gallery --mode adaptive --chroma rgb --fov sdk --out frame.png --stats
    riftd render --scene spheres --temporal accumulate --frames 16 --out frame.png  # 16 jittered frames
    riftd render --scene spheres --aov raydir --out raydir.npy    # float32 [1080, 1920, 3, 3], NaN = no ray
    riftd render --scene mesh_room --aov origin,raydir,depth,prim --aov-frame world --out rays.npz

AOVs default to --chroma rgb (each channel's own ray); with --chroma off or resample all three channels
hold the one green-tan ray that was traced.

AOVs are rendered for the identity head pose unless --pose is given; their layout is documented in
``Raycaster.aov`` (docs/render.md, "GL raycaster"). Several AOVs go into one .npz (one array per name);
with --aov-frame world, origin + raydir are the very rays the tracer cast (docs/render-meshes.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from riftd.cli.args import Subparsers
from riftd.core.errors import UserError

if TYPE_CHECKING:
    import moderngl

    from riftd.render.mesh_data import MeshLimits
    from riftd.render.optics import Hmd
    from riftd.render.scene import Scene
    from riftd.render.settings import RenderSettings


#: The most frames ``--frames`` renders (a temporal history's weight caps at 16 frames; a few times that
#: is a converged still frame, and bounds the run on a CPU renderer at a second or so a frame).
MAX_FRAMES = 256


def bundled_scene_names() -> list[str]:
    """The bundled scenes, as installed (configs/scenes/*.toml), sorted."""
    from riftd.core.paths import config_file

    folder = config_file("scenes")
    return sorted(p.stem for p in folder.glob("*.toml")) if folder.is_dir() else []


def add_render_options(p: argparse.ArgumentParser) -> None:
    """Scene / HMD / sampling options shared by `riftd render` and the render benchmarks."""
    names = ", ".join(bundled_scene_names()) or "none installed"
    p.add_argument("--scene", default="spheres", help=f"bundled scene name ({names}) or a .toml path")
    add_bounds_option(p)
    p.add_argument(
        "--hmd", metavar="TOML", help="HMD description (default: the bundled configs/hmd/dk2.toml)"
    )
    p.add_argument(
        "--model", choices=("sdk", "power", "panotools"), help="lens model (default: the HMD config's)"
    )
    p.add_argument(
        "--spline", choices=("0.4.4", "0.5"), help="SDK spline variant (default: the HMD config's)"
    )
    p.add_argument(
        "--bvh",
        choices=("auto", "on", "off"),
        default="auto",
        help="bounding volume hierarchy: auto (meshes, or many objects), on, off (every ray tests every object)",
    )


def add_bounds_option(p: argparse.ArgumentParser) -> None:
    """``--config``: where an offline scene load takes the scene bounds from (``scene_limits``)."""
    p.add_argument(
        "--config",
        metavar="FILE",
        help="config file whose [render] mesh_max_triangles / mesh_max_mib bound the scene "
        "(instead of $XDG_CONFIG_HOME/riftd/riftd.toml; its other keys are not used here)",
    )


def scene_limits(config_path: str | None) -> MeshLimits:
    """The scene bounds of the config layers `riftd run` reads (the bundled defaults, then the user file
    or ``config_path``), so a scene loads offline exactly when the daemon would load it."""
    from riftd.core.errors import ConfigError
    from riftd.daemon.config import Config
    from riftd.daemon.scene_bounds import mesh_limits

    try:
        return mesh_limits(Config.load(config_path))
    except ConfigError as exc:
        raise UserError(f"configuration refused: {exc}") from None


@dataclass(frozen=True)
class SceneOptions:
    """What ``add_render_options`` adds: the scene, the HMD description and its lens model overrides."""

    scene: str
    hmd: str | None
    model: str | None
    spline: str | None
    bvh: str
    config: str | None  # the config file with the scene bounds (None: the user file)

    @classmethod
    def read(cls, ns: argparse.Namespace) -> SceneOptions:
        return cls(ns.scene, ns.hmd, ns.model, ns.spline, ns.bvh, ns.config)

    def lens_overrides(self) -> dict[str, str]:
        """``--model`` / ``--spline`` as ``Hmd.replace`` arguments (those given)."""
        return {k: v for k, v in (("model", self.model), ("spline", self.spline)) if v}


def add_parser(sub: Subparsers) -> None:
    p = sub.add_parser(
        "render",
        help="render one frame (PNG) or an AOV (.npy) through the DK2 lens model",
        description="Render one stereo frame with the GLSL compute raycaster (headless EGL; llvmpipe works).",
    )
    add_render_options(p)
    p.add_argument(
        "--mode", choices=("full", "adaptive", "foveated", "matched", "conventional"), default="full"
    )
    p.add_argument(
        "--chroma",
        choices=("off", "rgb", "resample"),
        help="rgb: one ray per colour channel; resample: green rays, R/B resampled (no extra rays); "
        "default off for images, rgb for AOVs (so each channel holds its own ray)",
    )
    p.add_argument("--fov", choices=("panel", "sdk"), default="panel", help="sdk: black outside the SDK FOV")
    p.add_argument("--density", type=float, default=1.0, help="conventional eye-buffer pixel density")
    p.add_argument(
        "--baseline",
        choices=("sdk", "clamp", "black"),
        default="sdk",
        help="conventional warp edge: sdk (clamp-to-edge + the SDK edge vignette, default), clamp, black",
    )
    p.add_argument(
        "--scale",
        type=int,
        choices=(1, 2),
        default=1,
        help="direct modes: 2 traces a half-resolution grid through the lens model and upscales it",
    )
    p.add_argument(
        "--temporal",
        choices=("off", "accumulate"),
        default="off",
        help="accumulate: jittered rays blended over --frames frames (full mode, chroma off or resample, "
        "scale 1; the config's render.temporal), or in adaptive / foveated / matched with --fov panel the "
        "traced pixels moved each frame and the history filling the gaps",
    )
    p.add_argument(
        "--frames",
        type=int,
        default=1,
        metavar="N",
        help="render N frames at the pose and write the last (with --temporal accumulate: N accumulated)",
    )
    _add_sampling_options(p)
    p.add_argument(
        "--pose",
        type=float,
        nargs=4,
        metavar=("W", "X", "Y", "Z"),
        help="head orientation quaternion (default identity)",
    )
    p.add_argument(
        "--aov",
        metavar="NAMES",
        help="write AOVs instead of the image: comma-separated from origin, raydir, depth, id, prim "
        "(one name: .npy or .npz; several: .npz)",
    )
    p.add_argument(
        "--aov-frame",
        choices=("eye", "world"),
        default="eye",
        help="raydir in each eye's frame (default) or in world space (with origin: the traced rays)",
    )
    p.add_argument("--out", required=True, help="output file: .png for the image, .npy/.npz for AOVs")
    p.add_argument("--stats", action="store_true", help="print the frame's ray counts and times as JSON")
    p.set_defaults(func=run)


def _add_sampling_options(p: argparse.ArgumentParser) -> None:
    """The sparse modes' options: rings, foveation, matched quality, gaze and reconstruction."""
    p.add_argument("--tiers", type=float, nargs=2, metavar=("R1", "R2"), help="adaptive ring radii (degrees)")
    p.add_argument("--fovea", type=float, metavar="DEG", help="foveated: full-density radius (degrees)")
    p.add_argument(
        "--falloff", type=float, metavar="DEG", help="foveated: degrees per step of sample spacing"
    )
    p.add_argument(
        "--quality",
        type=float,
        metavar="Q",
        help="matched: scale of the required samples per pixel (default the HMD config's matched_quality)",
    )
    p.add_argument(
        "--reconstruct",
        choices=("bilinear", "cubic"),
        default="bilinear",
        help="sampled modes: fill untraced pixels bilinearly or by Catmull-Rom over the traced lattice",
    )
    p.add_argument(
        "--gaze",
        type=float,
        nargs=4,
        metavar=("LX", "LY", "RX", "RY"),
        help="foveated, matched: per-eye gaze tan-angles (y up); default the lens axes",
    )


@dataclass(frozen=True)
class RenderArgs:
    scene: SceneOptions
    mode: str
    chroma: str | None
    fov: str
    density: float
    baseline: str
    scale: int
    temporal: str
    frames: int
    tiers: tuple[float, float] | None
    fovea: float | None
    falloff: float | None
    quality: float | None
    reconstruct: str
    gaze: tuple[tuple[float, float], tuple[float, float]] | None
    pose: tuple[float, float, float, float] | None
    aov: str | None
    aov_frame: str
    out: Path
    stats: bool

    @classmethod
    def read(cls, ns: argparse.Namespace) -> RenderArgs:
        g = ns.gaze
        return cls(
            scene=SceneOptions.read(ns),
            mode=ns.mode,
            chroma=ns.chroma,
            fov=ns.fov,
            density=ns.density,
            baseline=ns.baseline,
            scale=ns.scale,
            temporal=ns.temporal,
            frames=ns.frames,
            tiers=(ns.tiers[0], ns.tiers[1]) if ns.tiers else None,
            fovea=ns.fovea,
            falloff=ns.falloff,
            quality=ns.quality,
            reconstruct=ns.reconstruct,
            gaze=((g[0], g[1]), (g[2], g[3])) if g else None,
            pose=(ns.pose[0], ns.pose[1], ns.pose[2], ns.pose[3]) if ns.pose else None,
            aov=ns.aov,
            aov_frame=ns.aov_frame,
            out=Path(ns.out),
            stats=ns.stats,
        )


def settings_from_args(args: RenderArgs) -> RenderSettings:
    from riftd.render.settings import RenderSettings

    settings = RenderSettings(
        mode=args.mode,
        chroma=args.chroma or "off",
        fov=args.fov,
        density=args.density,
        baseline=args.baseline,
        tiers=args.tiers,
        fovea_deg=args.fovea,
        falloff_deg=args.falloff,
        quality=args.quality,
        reconstruct=args.reconstruct,
        gaze=args.gaze,
        model=args.scene.model,
        spline=args.scene.spline,
        bvh=args.scene.bvh,
        scale=args.scale,
        temporal=args.temporal,
    )
    try:
        return settings.validate()
    except ValueError as exc:
        raise UserError(str(exc)) from None


def load_inputs(
    scene_name: str, hmd_path: str | None, config_path: str | None = None
) -> tuple[moderngl.Context, Hmd, Scene]:
    """(ctx, hmd, scene) or UserError naming what is wrong (scene file/line/key, the scene bounds of
    ``config_path`` or the user file, HMD config, no EGL)."""
    from riftd.core.paths import scene_file
    from riftd.render.context import GLUnavailable, create_context
    from riftd.render.hmd_config import HmdConfigError
    from riftd.render.optics import Hmd
    from riftd.render.scene import SceneError, load_scene

    try:
        scene = load_scene(scene_file(scene_name), scene_limits(config_path))
    except SceneError as exc:
        raise UserError(f"scene: {exc}") from None
    try:
        hmd = Hmd.load(hmd_path) if hmd_path else Hmd.load()
    except HmdConfigError as exc:
        raise UserError(f"hmd: {exc}") from None
    try:
        ctx = create_context()
    except GLUnavailable as exc:
        raise UserError(str(exc)) from None
    return ctx, hmd, scene


def aov_names(spec: str | None) -> tuple[str, ...]:
    """The --aov list, checked (UserError names the unknown one)."""
    from riftd.render.settings import AOVS

    if not spec:
        return ()
    names = tuple(n.strip() for n in spec.split(",") if n.strip())
    for n in names:
        if n not in AOVS:
            raise UserError(f"--aov: unknown AOV {n!r} (choose from {', '.join(AOVS)})")
    if not names:
        raise UserError("--aov: no AOV named")
    return tuple(dict.fromkeys(names))


def run(ns: argparse.Namespace) -> int:
    args = RenderArgs.read(ns)
    out = args.out
    names = aov_names(args.aov)
    suffix = out.suffix.lower()
    if not names and suffix != ".png":
        raise UserError(f"--out must end in .png for the image, got {out}")
    if names and suffix not in ((".npy", ".npz") if len(names) == 1 else (".npz",)):
        want = ".npy or .npz for an AOV" if len(names) == 1 else ".npz for several AOVs"
        raise UserError(f"--out must end in {want}, got {out}")
    if args.aov and args.mode == "conventional":
        raise UserError("AOVs are per display-pixel rays: use --mode full, adaptive, foveated or matched")
    if not 1 <= args.frames <= MAX_FRAMES:
        raise UserError(f"--frames must be 1..{MAX_FRAMES}, got {args.frames}")
    if args.chroma is None:
        args = dataclasses.replace(args, chroma="rgb" if args.aov else "off")
    settings = settings_from_args(args)
    ctx, hmd, scene = load_inputs(args.scene.scene, args.scene.hmd, args.scene.config)
    from riftd.core.paths import write_atomic
    from riftd.render.raycaster import Raycaster

    try:
        rc = Raycaster(ctx, hmd, scene, settings)
        stats = rc.render(head_q=args.pose)
        for _ in range(args.frames - 1):  # the same pose each frame: a temporal history converges
            stats = rc.render(head_q=args.pose)
        # Encoded in memory, then written atomically: a full disk leaves no truncated file at ``out``.
        encoded = io.BytesIO()
        if names:
            import numpy as np

            arrays = rc.aovs(names, frame=args.aov_frame)
            if suffix == ".npy":
                np.save(encoded, arrays[names[0]])
            else:
                np.savez(
                    encoded, allow_pickle=True, **arrays
                )  # the default, named: else numpy's stubs match it to **arrays
        else:
            from PIL import Image

            Image.fromarray(rc.read_image()).save(encoded, format="PNG")
        write_atomic(out, encoded.getvalue())
    except ValueError as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:
        msg = exc.strerror or str(exc)  # write_atomic's names the file already
        raise UserError(f"--out: {msg if str(out) in msg else f'cannot write {out}: {msg}'}") from None
    if args.stats:
        json.dump(stats.as_dict(), sys.stdout, indent=2)
        print()
    print(
        f"wrote {out} ({scene.name}, {settings.mode}, chroma {settings.chroma}, fov {settings.fov}; "
        f"{stats.rays['primary']:,} primary rays, {stats.wall_ms:.0f} ms)",
        file=sys.stderr,
    )
    return 0
