"""`riftd bench rays [--json] [--scene S]`: the ray-count table for one stereo frame, counted by the GPU.

Rows: conventional at density 1.0 (2364 x 1461 = 3,453,804 eye-buffer rays), direct over the full panel
(2,073,600), direct inside the SDK FOV, adaptive with the default tiers, foveated, matched at the HMD
config's quality; each with chroma off,
rgb (one ray per channel) and resample (one green ray per pixel plus the guard band's own blue rays),
plus the scene's shadow and reflection rays for each chroma (they follow the primaries). Every figure is
read from the GPU's atomic counters and checked against render/raycount.py's analytic count (`match`).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from riftd.cli.args import Subparsers
from riftd.cli.commands.render import SceneOptions, add_render_options, load_inputs
from riftd.core.errors import UserError

if TYPE_CHECKING:
    import moderngl

    from riftd.render.optics import Hmd
    from riftd.render.scene import Scene

ROWS = {
    "conventional": ("conventional", "panel"),
    "direct_panel": ("full", "panel"),
    "direct_sdk_fov": ("full", "sdk"),
    "adaptive": ("adaptive", "panel"),
    "foveated": ("foveated", "panel"),
    "matched": ("matched", "panel"),
}


def add_parser(bsub: Subparsers) -> None:
    p = bsub.add_parser(
        "rays",
        help="ray counts per sampling mode for one stereo frame (GPU-counted)",
        description=(__doc__ or "").split("\n\n")[1],
    )
    add_render_options(p)
    p.add_argument("--density", type=float, default=1.0, help="conventional pixel density (default 1.0)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.set_defaults(func=run)


def count_table(
    ctx: moderngl.Context,
    hmd: Hmd,
    scene: Scene,
    density: float = 1.0,
    progress: Callable[[str], None] | None = None,
) -> dict[str, dict[str, Any]]:
    """{row: {primary, primary_rgb, shadow, shadow_rgb, reflection, reflection_rgb, analytic_*, match}}."""
    from riftd.render.raycaster import Raycaster
    from riftd.render.raycount import count_rays
    from riftd.render.settings import RenderSettings

    rc = Raycaster(ctx, hmd, scene, RenderSettings())
    out: dict[str, dict[str, Any]] = {}
    try:
        for key, (mode, fov) in ROWS.items():
            row: dict[str, Any] = {}
            for chroma in ("off", "rgb", "resample"):
                rc.update_settings(RenderSettings(mode=mode, fov=fov, chroma=chroma, density=density))
                stats = rc.render()
                suffix = "" if chroma == "off" else f"_{chroma}"
                # conventional: CA is the warp's three taps, so every chroma traces the same eye buffer
                expected = count_rays(
                    rc.hmd, mode, "off" if mode == "conventional" else chroma, fov, density
                )["primary"]
                row[f"primary{suffix}"] = stats.rays["primary"]
                row[f"shadow{suffix}"] = stats.rays["shadow"]
                row[f"reflection{suffix}"] = stats.rays["reflection"]
                row[f"analytic_primary{suffix}"] = expected
                row[f"wall_ms{suffix}"] = round(stats.wall_ms, 1)
                if progress:
                    progress(f"{key} chroma {chroma}: {stats.rays['primary']:,} rays")
            row["match"] = all(
                row[f"primary{x}"] == row[f"analytic_primary{x}"] for x in ("", "_rgb", "_resample")
            )
            out[key] = row
    finally:
        rc.release()
    return out


def format_table(table: dict[str, dict[str, Any]], scene_name: str) -> str:
    conv = table["conventional"]["primary"]
    lines = [
        f"Primary rays for one stereo frame (scene {scene_name}; counted by GPU atomics, checked against the analytic count)",
        "",
        f"{'mode':<16}{'chroma':>10}{'primary':>12}{'x conv':>8}{'shadow':>12}{'reflection':>12}{'match':>7}",
    ]
    for key, r in table.items():
        for chroma, x in (("off", ""), ("rgb", "_rgb"), ("resample", "_resample")):
            lines.append(
                f"{key:<16}{chroma:>10}{r[f'primary{x}']:>12,}{r[f'primary{x}'] / conv:>8.3f}"
                f"{r[f'shadow{x}']:>12,}{r[f'reflection{x}']:>12,}{'yes' if r['match'] else 'NO':>7}"
            )
    lines.append("")
    lines.append("conventional: the same eye buffer for every chroma (CA is done by the warp's three taps).")
    lines.append(
        "resample: one green ray per pixel + the guard band's own R/B rays where a source is off-image."
    )
    return "\n".join(lines)


def run(ns: argparse.Namespace) -> int:
    opts = SceneOptions.read(ns)
    density: float = ns.density
    as_json: bool = ns.json
    ctx, hmd, scene = load_inputs(opts.scene, opts.hmd, opts.config)
    if opts.lens_overrides():
        hmd = hmd.replace(**opts.lens_overrides())
    from riftd.render.settings import DENSITY_RANGE

    lo, hi = DENSITY_RANGE
    if not (lo <= density <= hi):
        raise UserError(f"--density must be in [{lo:g}, {hi:g}], got {density}")
    table = count_table(ctx, hmd, scene, density, progress=lambda m: print(m, file=sys.stderr))
    if as_json:
        json.dump(table, sys.stdout, indent=2)
        print()
    else:
        print(format_table(table, scene.name))
    return 0 if all(r["match"] for r in table.values()) else 1
