"""`riftd bench bvh`: what the bounding volume hierarchy buys, measured in one run.

Rows (each timed in interleaved rounds A B C ... A B C, median and spread of wall time per frame):
- the gallery scene with the BVH and without it (every ray tests every object), shading, shadows and
  mirror bounces included;
- the bundled mesh scene (mesh_room, 58k triangles) with the BVH;
- a generated closed mesh (render.meshes.generated_mesh) of 1k, 10k, 100k and 1M triangles filling the
  view, flat-shaded, with the BVH, and without it where rays x triangles stays under --brute-budget.
Every row traces the same rays: foveated sampling with a 2 deg fovea and 2 deg falloff (about 7 % of the
panel's 2.07 M pixels, all of it counted by the GPU), so the brute-force rows finish and the ratios are
fair; rays/s is primary rays over wall time. Also: BVH build time (cold, no disk cache), nodes, depth,
GPU bytes per triangle (nodes + references + triangle and normal buffers), and the exponent of a
least-squares fit of log(frame time) on log(triangles) over the generated sizes (1 = linear).
Writes report.md, results.json and bvh_scaling.png into --out (default reports/bvh).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import math
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from riftd.cli.args import Subparsers
from riftd.core.errors import UserError

if TYPE_CHECKING:
    import moderngl

    from riftd.render.optics import Hmd
    from riftd.render.scene import Scene

SIZES = (1_000, 10_000, 100_000, 1_000_000)
TIMING_FOVEA_DEG = 2.0  # every row traces foveated rays: this fovea, and falloff


def add_parser(bsub: Subparsers) -> None:
    p = bsub.add_parser(
        "bvh",
        help="BVH: rays/s with and without it, build time, memory, frame time against triangle count",
        description=(__doc__ or "").split("\n\n")[1],
    )
    p.add_argument("--out", default="reports/bvh", help="report folder (default reports/bvh)")
    p.add_argument("--rounds", type=int, default=5, help="interleaved timing rounds (default 5)")
    p.add_argument("--sizes", type=int, nargs="+", default=list(SIZES), help="generated mesh triangle counts")
    p.add_argument(
        "--brute-budget",
        type=float,
        default=2e8,
        help="time the no-BVH variant only where primary rays x triangles is below this (default 2e8)",
    )
    p.add_argument("--quick", action="store_true", help="CI-sized: sizes 1k and 10k, 2 rounds")
    p.set_defaults(func=run)


def _generated_scene(n: int, folder: Path) -> Scene:
    from riftd.render.meshes import generated_mesh, write_glb
    from riftd.render.scene import parse_scene

    mesh = generated_mesh(n, radius=1.0, bumps=0.2, seed=7)
    path = folder / f"generated_{n}.glb"
    write_glb(path, [("generated", mesh.triangles, (0.8, 0.8, 0.8))])
    text = (
        'name = "generated"\nviewer = [0.0, 0.0, 2.6]\n[materials.m]\ntype = "flat"\ncolor = [0.8, 0.8, 0.8]\n'
        f'[[mesh]]\nfile = "{path.name}"\nmaterial = "m"\n'
    )
    return parse_scene(text, folder / f"generated_{n}.toml")


def _tree_stats(scene: Scene) -> dict[str, Any]:
    """Build figures for one scene; run() points the disk cache at an empty folder, so builds are cold
    here and the renderers that follow load the trees from it."""
    from riftd.render.bvh import primitive_bounds, scene_tree

    t0 = time.perf_counter()
    tree, cached = scene_tree(scene)
    build_s = time.perf_counter() - t0
    assert not cached, "the bench's cache folder starts empty"
    lo, _ = primitive_bounds(scene)
    n_tris = scene.triangle_count
    tri_bytes = 48 + 48  # tris row (3 vec4) + three vec4 normals, per triangle
    return {
        "primitives": len(lo),
        "triangles": n_tris,
        "build_s": round(build_s, 3),
        "nodes": tree.node_count,
        "depth": tree.depth,
        "bytes_per_triangle": round((tree.nbytes + tri_bytes * n_tris) / n_tris, 1) if n_tris else None,
    }


def fit_exponent(n: list[float], ms: list[float]) -> float:
    """Slope of log(ms) against log(n) (least squares); nan with fewer than 2 points."""
    if len(n) < 2:
        return math.nan
    return float(np.polyfit(np.log(n), np.log(ms), 1)[0])


def measure(
    ctx: moderngl.Context, hmd: Hmd, rows: list[dict[str, Any]], rounds: int, progress: Callable[[str], None]
) -> None:
    """Fills each row's timing in place: one warm-up frame each, then ``rounds`` interleaved rounds."""
    from riftd.render.raycaster import Raycaster
    from riftd.render.settings import RenderSettings

    for row in rows:
        timing = RenderSettings(
            mode="foveated", fovea_deg=TIMING_FOVEA_DEG, falloff_deg=TIMING_FOVEA_DEG, bvh=row["bvh"]
        )
        rc = Raycaster(ctx, hmd, row["scene"], timing)
        row["rc"] = rc
        stats = rc.render()
        row["rays"] = stats.rays["primary"]
        row["walls"] = []
        row["cpus"] = []
        progress(f"warm-up {row['label']}: {stats.wall_ms:.0f} ms")
    for i in range(rounds):
        for row in rows:
            c0 = time.process_time()
            stats = row["rc"].render()
            row["cpus"].append((time.process_time() - c0) * 1e3)
            row["walls"].append(stats.wall_ms)
        progress(f"round {i + 1}/{rounds} done")
    for row in rows:
        w = row["walls"]
        row["wall_ms_median"] = round(statistics.median(w), 1)
        row["wall_ms_spread"] = [round(min(w), 1), round(max(w), 1)]
        row["cpu_ms_median"] = round(statistics.median(row["cpus"]), 1)
        row["mrays_per_s"] = round(row["rays"] / statistics.median(w) / 1e3, 3)
        row["rc"].release()
        del row["rc"]


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    gen = [r for r in res["rows"] if r["group"] == "generated"]
    for bvh, style, label in (("on", "o-", "with BVH"), ("off", "s--", "without BVH (every triangle)")):
        pts = sorted(
            (r["triangles"], r["wall_ms_median"], r["wall_ms_spread"]) for r in gen if r["bvh"] == bvh
        )
        if not pts:
            continue
        n = [p[0] for p in pts]
        ms = [p[1] for p in pts]
        err = [
            [m - p[2][0] for m, p in zip(ms, pts, strict=True)],
            [p[2][1] - m for m, p in zip(ms, pts, strict=True)],
        ]
        ax.errorbar(n, ms, yerr=err, fmt=style, capsize=3, label=label)
    k = res["fit_exponent"]
    if math.isfinite(k):
        n0 = [r["triangles"] for r in gen if r["bvh"] == "on"]
        ref = min(r["wall_ms_median"] for r in gen if r["bvh"] == "on")
        xs = np.array([min(n0), max(n0)], float)
        ax.plot(xs, ref * (xs / xs[0]) ** 1.0, ":", color="grey", label="linear (exponent 1)")
        ax.set_title(f"frame time vs triangles: fitted exponent {k:.2f} (BVH)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("triangles (generated closed mesh)")
    ax.set_ylabel(f"wall ms per frame ({res['rays_per_frame']:,} primary rays)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.text(0.01, 0.01, res["machine"]["renderer"], fontsize=7, color="grey")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(res: dict[str, Any]) -> str:
    m = res["machine"]
    lines = [
        "# riftd bench bvh",
        "",
        f"Machine: {m['cpus']} CPUs, {m['platform']}, {m['renderer']}. {res['rounds']} interleaved rounds; "
        f"every row traces the same {res['rays_per_frame']:,} primary rays (foveated 2/2 deg).",
        "",
        "| row | triangles | BVH | wall ms median [min, max] | process CPU ms | Mrays/s |",
        "|---|---:|:-:|---:|---:|---:|",
    ]
    for r in res["rows"]:
        lines.append(
            f"| {r['label']} | {r['triangles']:,} | {r['bvh']} | {r['wall_ms_median']} "
            f"[{r['wall_ms_spread'][0]}, {r['wall_ms_spread'][1]}] | {r['cpu_ms_median']} | {r['mrays_per_s']} |"
        )
    for s in res["skipped"]:
        lines.append(f"| {s['label']} | {s['triangles']:,} | off | not timed: {s['why']} | | |")
    g = res.get("gallery_speedup")
    if g:
        lines += [
            "",
            f"Gallery with the BVH / without: {g['ratio_median']:.2f}x the frame time "
            f"(per-round ratios {g['ratio_min']:.2f}-{g['ratio_max']:.2f}); faster in every round: {g['faster_every_round']}.",
        ]
    lines += [
        "",
        f"Frame time against triangle count (BVH, generated meshes): fitted exponent **{res['fit_exponent']:.2f}** "
        "(1 = linear in the triangle count).",
        "",
        "| scene | primitives | build s (cold) | nodes | depth | GPU bytes / triangle |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for t in res["trees"]:
        lines.append(
            f"| {t['label']} | {t['primitives']:,} | {t['build_s']} | {t['nodes']:,} | {t['depth']} | "
            f"{t['bytes_per_triangle'] if t['bytes_per_triangle'] is not None else '-'} |"
        )
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class BvhArgs:
    out: Path
    rounds: int
    sizes: list[int]
    brute_budget: float

    @classmethod
    def read(cls, ns: argparse.Namespace) -> BvhArgs:
        if ns.rounds < 1:
            raise UserError("--rounds must be >= 1")
        sizes = [1_000, 10_000] if ns.quick else sorted(set(ns.sizes))
        if any(n < 1 or n > 5_000_000 for n in sizes):
            raise UserError("--sizes must be in 1..5,000,000")
        return cls(Path(ns.out), 2 if ns.quick else ns.rounds, sizes, ns.brute_budget)


def _progress(msg: str) -> None:
    print(f"bench bvh: {msg}", file=sys.stderr, flush=True)


@contextlib.contextmanager
def _cold_cache(folder: Path) -> Iterator[None]:
    """The BVH disk cache pointed at an empty folder: cold builds, measured in this run."""
    saved = os.environ.get("XDG_CACHE_HOME")
    os.environ["XDG_CACHE_HOME"] = str(folder / "cache")
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop("XDG_CACHE_HOME", None)
        else:
            os.environ["XDG_CACHE_HOME"] = saved


#: A scene to time: (group, label, scene, BVH variants).
_Case = tuple[str, str, "Scene", tuple[str, ...]]


def _rows(
    args: BvhArgs, cases: list[_Case], trees: list[dict[str, Any]]
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Each case's tree figures into ``trees``; (the rows to time, the no-BVH rows over the budget)."""
    rows: list[dict[str, Any]] = []
    skipped: list[dict[str, Any]] = []
    for group, label, scene, variants in cases:
        stats = _tree_stats(scene)
        stats["label"] = label
        trees.append(stats)
        _progress(f"{label}: cold build {stats['build_s']} s, {stats['nodes']:,} nodes")
        for bvh in variants:
            cost = 150_000 * max(scene.triangle_count, 1)
            if bvh == "off" and scene.triangle_count and cost > args.brute_budget:
                skipped.append(
                    {
                        "label": label,
                        "triangles": scene.triangle_count,
                        "why": f"~{cost:.1e} ray-triangle tests per frame > --brute-budget {args.brute_budget:.0e}",
                    }
                )
                continue
            rows.append(
                {
                    "group": group,
                    "label": label,
                    "scene": scene,
                    "bvh": bvh,
                    "triangles": scene.triangle_count,
                }
            )
    return rows, skipped


def _summary(rows: list[dict[str, Any]], res: dict[str, Any]) -> None:
    """The gallery's with/without ratio per round and the fitted scaling exponent, into ``res``."""
    res["rays_per_frame"] = rows[0]["rays"] if rows else 0
    gal = {r["bvh"]: r for r in rows if r["group"] == "gallery"}
    if {"on", "off"} <= gal.keys():
        ratios = [a / b for a, b in zip(gal["on"]["walls"], gal["off"]["walls"], strict=True)]
        res["gallery_speedup"] = {
            "ratio_median": statistics.median(ratios),
            "ratio_min": min(ratios),
            "ratio_max": max(ratios),
            "faster_every_round": all(x < 1 for x in ratios),
        }
    gen = sorted(
        (r["triangles"], r["wall_ms_median"]) for r in rows if r["group"] == "generated" and r["bvh"] == "on"
    )
    res["fit_exponent"] = fit_exponent([g[0] for g in gen], [g[1] for g in gen])


def run(ns: argparse.Namespace) -> int:
    from riftd.cli.commands.render import load_inputs
    from riftd.core.paths import scene_file
    from riftd.render.context import describe
    from riftd.render.scene import SceneError, load_scene

    args = BvhArgs.read(ns)
    if importlib.util.find_spec("matplotlib") is None:
        raise UserError("riftd bench bvh needs the bench extra: pip install 'riftd[bench]'")
    out = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create {out}: {exc.strerror or exc}") from None
    ctx, hmd, gallery = load_inputs("gallery", None)
    try:
        mesh_room = load_scene(scene_file("mesh_room"))
    except SceneError as exc:
        raise UserError(f"scene: {exc}") from None
    trees: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp, _cold_cache(Path(tmp)):
        cases: list[_Case] = [
            ("gallery", "gallery", gallery, ("on", "off")),
            ("mesh_room", "mesh_room", mesh_room, ("on", "off")),
        ]
        for n in args.sizes:
            _progress(f"generating a {n:,}-triangle mesh")
            cases.append(("generated", f"generated {n:,}", _generated_scene(n, Path(tmp)), ("on", "off")))
        rows, skipped = _rows(args, cases, trees)
        measure(ctx, hmd, rows, args.rounds, _progress)
    for r in rows:
        del r["scene"]
    res: dict[str, Any] = {"rows": rows, "trees": trees, "skipped": skipped, "rounds": args.rounds}
    _summary(rows, res)
    info = describe(ctx)
    res["machine"] = {
        "renderer": info["GL_RENDERER"],
        "gl_version": info["GL_VERSION"],
        "cpus": os.cpu_count(),
        "platform": platform.platform(),
    }
    (out / "results.json").write_text(json.dumps(res, indent=2) + "\n")
    plot(res, out / "bvh_scaling.png")
    text = report(res)
    (out / "report.md").write_text(text)
    print(text)
    print(f"wrote {out / 'report.md'}, {out / 'results.json'}, {out / 'bvh_scaling.png'}", file=sys.stderr)
    return 0
