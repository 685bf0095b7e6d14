"""`riftd scene export SCENE --out tris.npy`: a scene's triangles as an outside ray tracer needs them.

Writes float32 [N, 3 vertices, 3] in world space, after every node and scene transform, in the order the
`prim` AOV of `riftd render` indexes, so a tool can recast the AOV's rays against the same triangles.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from riftd.cli.args import Subparsers, show_help
from riftd.core.errors import UserError


def add_parser(sub: Subparsers) -> None:
    p = sub.add_parser("scene", help="scene tools: export the triangles the renderer traces")
    ssub = p.add_subparsers(dest="scene_command", metavar="ACTION")
    e = ssub.add_parser(
        "export",
        help="write the scene's world-space triangles, float32 [N, 3, 3], in prim-AOV order",
        description=(__doc__ or "").split("\n\n")[0],
    )
    e.add_argument("scene", help="bundled scene name or a .toml path")
    e.add_argument("--out", required=True, help="output .npy file")
    e.set_defaults(func=run_export)
    p.set_defaults(func=show_help(p))


def run_export(ns: argparse.Namespace) -> int:
    import numpy as np

    from riftd.core.paths import scene_file
    from riftd.render.scene import SceneError, load_scene

    scene_name: str = ns.scene
    out = Path(ns.out)
    if out.suffix.lower() != ".npy":
        raise UserError(f"--out must end in .npy, got {out}")
    try:
        scene = load_scene(scene_file(scene_name))
    except SceneError as exc:
        raise UserError(f"scene: {exc}") from None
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
