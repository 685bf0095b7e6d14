"""`riftd bench governor --scene S`: what each frame-time budget costs in image error.

For each budget in ``--budgets`` a fresh governor (riftd/daemon/governor.py) drives the raycaster for
``--frames`` frames of one pose, choosing its rung from the measured frame times; the rung it ends on is
then timed and scored. Next to those choices the fixed modes, and every rung of the governor's ladder,
are timed and scored the same way. Score: FLIP (at ~10 pixels per degree, inside the SDK FOV
rectangle) against the same reference as `riftd bench render` (direct, chroma rgb, N x N stratified
samples per pixel; riftd.render.metrics). Writes report.md, results.json and flip_vs_time.png to --out.
"""

from __future__ import annotations

import json
import platform
import statistics
import sys
from pathlib import Path
from typing import Any

from riftd.core.errors import UserError

DEFAULT_BUDGETS = "50,100,200,400,800"
FIXED = (
    ("conventional d=1 rgb", {"mode": "conventional", "density": 1.0, "chroma": "rgb"}),
    ("direct panel resample", {"mode": "full", "chroma": "resample"}),
    ("adaptive resample", {"mode": "adaptive", "chroma": "resample"}),
    ("foveated resample", {"mode": "foveated", "chroma": "resample"}),
)


def add_parser(bsub: Any) -> None:
    p = bsub.add_parser("governor", help="FLIP against frame time for the governor's choices per budget")
    p.add_argument("--scene", default="spheres", help="bundled scene name or scene TOML (default spheres)")
    p.add_argument("--mode", default="adaptive", help="the mode the governor governs (default adaptive)")
    p.add_argument("--chroma", default="resample", help="its configured chroma (default resample)")
    p.add_argument(
        "--budgets", default=DEFAULT_BUDGETS, help=f"ms, comma-separated (default {DEFAULT_BUDGETS})"
    )
    p.add_argument("--frames", type=int, default=12, help="frames the governor runs per budget (default 12)")
    p.add_argument("--timing", type=int, default=3, help="timed frames per scored configuration (default 3)")
    p.add_argument("--ref-spp", type=int, default=2, help="reference: N x N samples per pixel (default 2)")
    p.add_argument("--out", default="reports/bench-governor", help="report folder")
    p.set_defaults(func=run)


def _budgets(text: str) -> list[float]:
    try:
        out = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"--budgets: expected comma-separated ms, got {text!r}") from None
    if not out or any(not b > 0 for b in out):
        raise UserError(f"--budgets: every budget must be > 0 ms, got {text!r}")
    return out


def run(args: Any) -> int:
    import numpy as np

    from riftd.core import paths
    from riftd.daemon.governor import Floor, RenderGovernor
    from riftd.daemon.render_process import raycaster_limits
    from riftd.render import metrics
    from riftd.render.context import create_context
    from riftd.render.optics import Hmd
    from riftd.render.raycaster import Raycaster, RenderSettings
    from riftd.render.raycount import fov_mask
    from riftd.render.scene import load_scene

    budgets = _budgets(args.budgets)
    if args.frames < 2 or args.timing < 1:
        raise UserError("need --frames >= 2 and --timing >= 1")
    try:
        base = RenderSettings(mode=args.mode, chroma=args.chroma).validate()
    except ValueError as exc:
        raise UserError(str(exc)) from None
    ctx = create_context()
    hmd = Hmd.load(paths.config_file("hmd/dk2.toml"))
    scene = load_scene(paths.scene_file(args.scene))
    mask = np.concatenate([fov_mask(hmd, 0), fov_mask(hmd, 1)], axis=1)
    rc = Raycaster(ctx, hmd, scene, RenderSettings(mode="full", chroma="rgb", spp=args.ref_spp))
    log = sys.stderr

    def score(settings: Any) -> dict[str, Any]:
        rc.update_settings(settings)
        stats = rc.render()  # warm-up: compiles this variant's programs
        flip = metrics.flip(ref, rc.read_image(), ppd=10.0, mask=mask)
        walls = [rc.render().wall_ms for _ in range(args.timing)]
        return {
            "wall_ms": statistics.median(walls),
            "wall_ms_range": [min(walls), max(walls)],
            "flip": round(float(flip), 4),
            "primary_rays": stats.rays["primary"],
        }

    try:
        print(f"bench governor: reference ({args.ref_spp}x{args.ref_spp} spp, chroma rgb)", file=log)
        rc.render()
        ref = rc.read_image()
        fixed = []
        for label, s in FIXED:
            print(f"  fixed: {label}", file=log)
            fixed.append({"label": label, "settings": s, **score(RenderSettings(**s))})
        floor = Floor()
        limits = raycaster_limits()
        probe = RenderGovernor(base, hmd.config["sampling"], budgets[0], floor, limits=limits)
        ladder = []
        for level in range(len(probe.governor.ladder)):
            probe.governor.level = level
            print(f"  rung {level}: {probe.state()['choice']}", file=log)
            ladder.append({"level": level, "choice": probe.state()["choice"], **score(probe.settings())})
        choices = []
        for budget in budgets:
            g = RenderGovernor(base, hmd.config["sampling"], budget, floor, limits=limits)
            rc.update_settings(g.settings())
            trace = []
            for _ in range(args.frames):
                stats = rc.render()
                trace.append((g.governor.level, stats.wall_ms))
                if g.observe(stats.wall_ms):
                    rc.update_settings(g.settings())
            st = g.state()
            print(f"  budget {budget:g} ms: rung {st['level']} {st['choice']}", file=log)
            choices.append(
                {
                    "budget_ms": budget,
                    "level": st["level"],
                    "choice": st["choice"],
                    "at_floor": st["at_floor"],
                    "trace": trace,
                    **score(g.settings()),
                }
            )
    finally:
        rc.release()
        ctx.release()
    res = {
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, Python {platform.python_version()}",
        "scene": args.scene,
        "governed": {"mode": args.mode, "chroma": args.chroma},
        "reference": {"spp": args.ref_spp**2, "chroma": "rgb", "metric": "FLIP at 10 ppd, SDK FOV"},
        "fixed": fixed,
        "ladder": ladder,
        "choices": choices,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(res, indent=2))
    _plot(res, out / "flip_vs_time.png")
    md = _markdown(res)
    (out / "report.md").write_text(md)
    print(md)
    print(f"bench governor: wrote {out}/report.md, results.json, flip_vs_time.png", file=log)
    return 0


def _plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5))
    lad = res["ladder"]
    ax.plot(
        [r["wall_ms"] for r in lad],
        [r["flip"] for r in lad],
        "-o",
        c="tab:green",
        alpha=0.5,
        label=f"governor ladder ({res['governed']['mode']}), rung 0 = configured",
    )
    for r in res["fixed"]:
        ax.scatter(r["wall_ms"], r["flip"], marker="s", c="tab:gray")
        ax.annotate(
            r["label"], (r["wall_ms"], r["flip"]), fontsize=7, xytext=(4, 4), textcoords="offset points"
        )
    for c in res["choices"]:
        ax.scatter(c["wall_ms"], c["flip"], marker="*", s=160, c="tab:red", zorder=3)
        ax.annotate(
            f"budget {c['budget_ms']:g} ms",
            (c["wall_ms"], c["flip"]),
            fontsize=7,
            color="tab:red",
            xytext=(4, -10),
            textcoords="offset points",
        )
        ax.axvline(c["budget_ms"], c="tab:red", alpha=0.15)
    ax.scatter([], [], marker="*", c="tab:red", label="governor's choice per budget (budget: faint line)")
    ax.scatter([], [], marker="s", c="tab:gray", label="fixed modes")
    ax.set_xscale("log")
    ax.set_xlabel("frame wall time, ms (median; log)")
    ax.set_ylabel(f"FLIP vs {res['reference']['spp']}-spp rgb reference (lower is better)")
    ax.set_title(f"riftd bench governor: {res['scene']} ({res['machine']})", fontsize=9)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _markdown(res: dict[str, Any]) -> str:
    lines = [
        f"# riftd bench governor: {res['scene']}",
        "",
        f"Machine: {res['machine']}. Reference: {res['reference']['spp']} spp, chroma rgb; "
        f"{res['reference']['metric']}. Governed: {res['governed']['mode']} / {res['governed']['chroma']}.",
        "",
        "| budget ms | rung | chosen | frame ms (median, range) | FLIP | at floor |",
        "|---:|---:|---|---|---:|---|",
    ]
    for c in res["choices"]:
        lines.append(
            f"| {c['budget_ms']:g} | {c['level']} | {_choice(c['choice'])} | {c['wall_ms']:.0f} "
            f"({c['wall_ms_range'][0]:.0f}-{c['wall_ms_range'][1]:.0f}) | {c['flip']:.4f} | {c['at_floor']} |"
        )
    lines += ["", "| fixed / rung | frame ms (median, range) | FLIP | primary rays |", "|---|---|---:|---:|"]
    for r in res["fixed"]:
        lines.append(
            f"| {r['label']} | {r['wall_ms']:.0f} ({r['wall_ms_range'][0]:.0f}-{r['wall_ms_range'][1]:.0f}) | "
            f"{r['flip']:.4f} | {r['primary_rays']:,} |"
        )
    for r in res["ladder"]:
        lines.append(
            f"| rung {r['level']}: {_choice(r['choice'])} | {r['wall_ms']:.0f} "
            f"({r['wall_ms_range'][0]:.0f}-{r['wall_ms_range'][1]:.0f}) | {r['flip']:.4f} | {r['primary_rays']:,} |"
        )
    return "\n".join(lines) + "\n"


def _choice(c: dict[str, Any]) -> str:
    keep = ("chroma", "scale", "min_spacing", "density", "tiers", "fovea_deg")
    return ", ".join(f"{k} {c[k]}" for k in keep if c.get(k) is not None)
