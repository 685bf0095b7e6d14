"""`riftd bench governor --scene S`: what each frame-time budget costs in image error.

For each budget in ``--budgets`` a fresh governor (riftd/daemon/governor.py) drives the raycaster for
``--frames`` frames of one pose, choosing its rung from the measured frame times; the rung it ends on is
then timed and scored. Next to those choices the fixed modes, and every rung of the governor's ladder,
are timed and scored the same way. Score: FLIP (at ~10 pixels per degree, inside the SDK FOV
rectangle) against the same reference as `riftd bench render` (direct, chroma rgb, N x N stratified
samples per pixel; riftd.render.metrics). Writes report.md, results.json and flip_vs_time.png to --out.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from riftd.cli.args import Subparsers
from riftd.core.errors import UserError

if TYPE_CHECKING:
    from riftd.daemon.governor import Floor
    from riftd.render.optics import Hmd
    from riftd.render.raycaster import Raycaster
    from riftd.render.settings import RenderSettings

DEFAULT_BUDGETS = "50,100,200,400,800"
FIXED: tuple[tuple[str, dict[str, Any]], ...] = (
    ("conventional d=1 rgb", {"mode": "conventional", "density": 1.0, "chroma": "rgb"}),
    ("direct panel resample", {"mode": "full", "chroma": "resample"}),
    ("adaptive resample", {"mode": "adaptive", "chroma": "resample"}),
    ("foveated resample", {"mode": "foveated", "chroma": "resample"}),
)


def add_parser(bsub: Subparsers) -> None:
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
    p.add_argument("--out", default=None, help="report folder (default reports/bench-governor[-background])")
    p.add_argument(
        "--background",
        type=int,
        metavar="N",
        help="instead: the render process as the daemon starts it, in adaptive and full, with no other "
        "load and beside N CPU-bound processes (ready time, first frame, fps; bench/governor_load.py)",
    )
    p.add_argument(
        "--seconds", type=float, default=5.0, help="with --background: seconds per run (default 5)"
    )
    p.add_argument(
        "--repeats", type=int, default=3, help="with --background: interleaved repeats (default 3)"
    )
    p.set_defaults(func=run)


def _budgets(text: str) -> list[float]:
    try:
        out = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"--budgets: expected comma-separated ms, got {text!r}") from None
    if not out or any(not b > 0 for b in out):
        raise UserError(f"--budgets: every budget must be > 0 ms, got {text!r}")
    return out


@dataclass(frozen=True)
class GovernorArgs:
    scene: str
    mode: str
    chroma: str
    budgets: list[float]
    frames: int
    timing: int
    ref_spp: int
    out: Path

    @classmethod
    def read(cls, ns: argparse.Namespace) -> GovernorArgs:
        args = cls(
            ns.scene, ns.mode, ns.chroma, _budgets(ns.budgets), ns.frames, ns.timing, ns.ref_spp, Path(ns.out)
        )
        if args.frames < 2 or args.timing < 1:
            raise UserError("need --frames >= 2 and --timing >= 1")
        return args


class _Scorer:
    """Times and scores settings on one raycaster against one reference image (FLIP in the SDK FOV)."""

    def __init__(self, rc: Raycaster, hmd: Hmd, timing: int) -> None:
        from riftd.render.raycount import fov_mask

        self.rc, self.timing = rc, timing
        self.mask = np.concatenate([fov_mask(hmd, 0), fov_mask(hmd, 1)], axis=1)
        rc.render()
        self.ref: NDArray[np.uint8] = rc.read_image()

    def score(self, settings: RenderSettings) -> dict[str, Any]:
        from riftd.render import metrics

        rc = self.rc
        rc.update_settings(settings)
        stats = rc.render()  # warm-up: compiles this variant's programs
        flip = metrics.flip(self.ref, rc.read_image(), ppd=10.0, mask=self.mask)
        walls = [rc.render().wall_ms for _ in range(self.timing)]
        return {
            "wall_ms": statistics.median(walls),
            "wall_ms_range": [min(walls), max(walls)],
            "flip": round(float(flip), 4),
            "primary_rays": stats.rays["primary"],
        }


def _ladder(s: _Scorer, base: RenderSettings, hmd: Hmd, budget: float, floor: Floor) -> list[dict[str, Any]]:
    """Every rung of the governor's ladder, scored."""
    from riftd.daemon.governor import RenderGovernor
    from riftd.daemon.render_process import raycaster_limits

    probe = RenderGovernor(base, hmd.config["sampling"], budget, floor, limits=raycaster_limits())
    ladder = []
    for level in range(len(probe.governor.ladder)):
        probe.governor.level = level
        print(f"  rung {level}: {probe.state()['choice']}", file=sys.stderr)
        ladder.append({"level": level, "choice": probe.state()["choice"], **s.score(probe.settings())})
    return ladder


def _choice_for(
    s: _Scorer, args: GovernorArgs, base: RenderSettings, hmd: Hmd, budget: float, floor: Floor
) -> dict[str, Any]:
    """A fresh governor run for ``frames`` frames at ``budget``; the rung it ends on, scored."""
    from riftd.daemon.governor import RenderGovernor
    from riftd.daemon.render_process import raycaster_limits

    rc = s.rc
    g = RenderGovernor(base, hmd.config["sampling"], budget, floor, limits=raycaster_limits())
    rc.update_settings(g.settings())
    trace = []
    for _ in range(args.frames):
        stats = rc.render()
        trace.append((g.governor.level, stats.wall_ms))
        if g.observe(stats.wall_ms):
            rc.update_settings(g.settings())
    st = g.state()
    print(f"  budget {budget:g} ms: rung {st['level']} {st['choice']}", file=sys.stderr)
    return {
        "budget_ms": budget,
        "level": st["level"],
        "choice": st["choice"],
        "at_floor": st["at_floor"],
        "trace": trace,
        **s.score(g.settings()),
    }


def _measure(args: GovernorArgs, base: RenderSettings) -> dict[str, Any]:
    from riftd.core import paths
    from riftd.daemon.governor import Floor
    from riftd.render.context import create_context
    from riftd.render.optics import Hmd
    from riftd.render.raycaster import Raycaster
    from riftd.render.scene import load_scene
    from riftd.render.settings import RenderSettings

    ctx = create_context()
    hmd = Hmd.load(paths.config_file("hmd/dk2.toml"))
    scene = load_scene(paths.scene_file(args.scene))
    rc = Raycaster(ctx, hmd, scene, RenderSettings(mode="full", chroma="rgb", spp=args.ref_spp))
    try:
        print(f"bench governor: reference ({args.ref_spp}x{args.ref_spp} spp, chroma rgb)", file=sys.stderr)
        s = _Scorer(rc, hmd, args.timing)
        fixed = []
        for label, fields in FIXED:
            print(f"  fixed: {label}", file=sys.stderr)
            fixed.append({"label": label, "settings": fields, **s.score(RenderSettings(**fields))})
        floor = Floor()
        ladder = _ladder(s, base, hmd, args.budgets[0], floor)
        choices = [_choice_for(s, args, base, hmd, budget, floor) for budget in args.budgets]
    finally:
        rc.release()
        ctx.release()
    return {"fixed": fixed, "ladder": ladder, "choices": choices}


def run(ns: argparse.Namespace) -> int:
    from riftd.render.settings import RenderSettings

    if ns.background is not None:
        from riftd.cli.bench import governor_load

        ns.out = ns.out or "reports/bench-governor-background"
        return governor_load.run(ns)
    ns.out = ns.out or "reports/bench-governor"
    args = GovernorArgs.read(ns)
    try:
        base = RenderSettings(mode=args.mode, chroma=args.chroma).validate()
    except ValueError as exc:
        raise UserError(str(exc)) from None
    measured = _measure(args, base)
    res = {
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, Python {platform.python_version()}",
        "scene": args.scene,
        "governed": {"mode": args.mode, "chroma": args.chroma},
        "reference": {"spp": args.ref_spp**2, "chroma": "rgb", "metric": "FLIP at 10 ppd, SDK FOV"},
        **measured,
    }
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(res, indent=2))
    _plot(res, out / "flip_vs_time.png")
    md = _markdown(res)
    (out / "report.md").write_text(md)
    print(md)
    print(f"bench governor: wrote {out}/report.md, results.json, flip_vs_time.png", file=sys.stderr)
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
