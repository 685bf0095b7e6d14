"""`riftd scene export SCENE --out tris.npy` and `riftd scene info SCENE`: a scene's triangles as an
outside ray tracer needs them, and what a scene's meshes hold.

``export`` writes float32 [N, 3 vertices, 3] in world space, after every node and scene transform, in the
order the `prim` AOV of `riftd render` indexes, so a tool can recast the AOV's rays against the same
triangles. ``info`` loads the scene as the renderer does (the same file rules, and the scene bounds of the
config: the user file or ``--config FILE``) and prints its bounds, each mesh's triangles, instances,
bounds and what its loader skipped, and the BVH's size and build time (built afresh, without the disk
cache).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from riftd.cli.args import Subparsers, show_help
from riftd.cli.commands.render import add_bounds_option, scene_limits
from riftd.core.errors import UserError

if TYPE_CHECKING:
    from riftd.render.scene import Scene


def add_parser(sub: Subparsers) -> None:
    p = sub.add_parser(
        "scene", help="scene tools: what a scene holds (info), the triangles the renderer traces (export)"
    )
    ssub = p.add_subparsers(dest="scene_command", metavar="ACTION")
    e = ssub.add_parser(
        "export",
        help="write the scene's world-space triangles, float32 [N, 3, 3], in prim-AOV order",
        description=(__doc__ or "").split("\n\n")[0],
    )
    e.add_argument("scene", help="bundled scene name or a .toml path")
    e.add_argument("--out", required=True, help="output .npy file")
    add_bounds_option(e)
    e.set_defaults(func=run_export)
    i = ssub.add_parser(
        "info",
        help="bounds, triangles and instances per mesh, what was skipped, the BVH's size and build time",
    )
    i.add_argument("scene", help="bundled scene name or a .toml path")
    add_bounds_option(i)
    i.set_defaults(func=run_info)
    p.set_defaults(func=show_help(p))


def _load(name: str, config_path: str | None) -> Scene:
    """The scene under the config's scene bounds, as the daemon loads it."""
    from riftd.core.paths import scene_file
    from riftd.render.scene import SceneError, load_scene

    try:
        return load_scene(scene_file(name), scene_limits(config_path))
    except SceneError as exc:
        raise UserError(f"scene: {exc}") from None


def _box(lo: Sequence[float], hi: Sequence[float]) -> str:
    return f"[{', '.join(f'{v:.4g}' for v in lo)}] .. [{', '.join(f'{v:.4g}' for v in hi)}]"


def run_info(ns: argparse.Namespace) -> int:
    import time

    from riftd.render import bvh

    scene = _load(ns.scene, ns.config)
    folder = Path(scene.path).parent
    print(f"scene {scene.name} ({scene.path})")
    print(
        f"  objects: {len(scene.spheres)} spheres, {len(scene.planes)} planes, {len(scene.boxes)} boxes, "
        f"{len(scene.meshes)} meshes ({scene.triangle_count:,} triangles), {len(scene.lights)} lights"
    )
    if scene.meshes:
        pts = scene.triangles().reshape(-1, 3)
        print(f"  mesh bounds (world, m): {_box(pts.min(axis=0), pts.max(axis=0))}")
    for k, m in enumerate(scene.meshes):
        p = m.data.triangles.reshape(-1, 3)
        rel = os.path.relpath(m.file, folder)
        print(
            f"  mesh[{k}] {rel}: {len(m.data.triangles):,} triangles, {m.data.instances} instances, "
            f"{len(m.data.colors)} colours, {sum(t is not None for t in m.data.textures)} textures, "
            f"bounds {_box(p.min(axis=0), p.max(axis=0))}"
        )
        for what, n in sorted(m.data.skipped.items()):
            print(f"    skipped: {n:,} {what}")
    lo, hi = bvh.primitive_bounds(scene)
    if len(lo) == 0:
        print("  BVH: none (no bounded primitives: planes only)")
        return 0
    t0 = time.perf_counter()
    tree = bvh.build(lo, hi)
    ms = (time.perf_counter() - t0) * 1e3
    print(
        f"  BVH: {len(lo):,} primitives, {tree.node_count:,} nodes, {tree.nbytes:,} bytes, "
        f"built in {ms:.0f} ms (this run, without the disk cache)"
    )
    return 0


def run_export(ns: argparse.Namespace) -> int:
    import numpy as np

    out = Path(ns.out)
    if out.suffix.lower() != ".npy":
        raise UserError(f"--out must end in .npy, got {out}")
    scene = _load(ns.scene, ns.config)
    tris = scene.triangles()
    try:
        np.save(out, tris)
    except OSError as exc:
        raise UserError(f"cannot write {out}: {exc.strerror or exc}") from None
    print(
        f"wrote {out} ({scene.name}: {len(tris):,} triangles from {len(scene.meshes)} meshes)",
        file=sys.stderr,
    )
    return 0
