"""`riftd bench render --scene S`: image error against frame time for every sampling mode, as Pareto plots.

Configurations: conventional (the SDK pipeline) at several eye-buffer densities with clamp-to-edge taps,
plus its `sdk` (clamp + the SDK's edge vignette) and `black` (0 outside the eye buffer) variants at density 1; direct
full panel with chroma off / resample / rgb; direct inside the SDK FOV; adaptive at several ring radii and
foveated at several falloffs (the sparse modes' ray budgets). Two references, both direct through the
lens model: `box` = chroma rgb with N x N stratified sub-samples per pixel averaged (a box filter, which
rewards blur), and `exact` = each channel's own ray through the pixel centre (point-sampled, no filter;
direct rgb scores 0 against it by construction). Errors are PSNR / SSIM / FLIP (10 pixels per degree)
inside the SDK FOV rectangle (what every mode shows), overall and by region: eccentricity < 30 deg,
30-45, > 45, and the 12 px panel-edge band. Timing: every configuration once per round, rounds
interleaved (A B C ... A B C ...), >= 5 rounds after a warm-up frame; per configuration the median and
the min-max spread of wall time and process CPU time (llvmpipe's threads are in-process), GPU time from
timer queries where the driver times compute (not llvmpipe). Ratios are paired per round (same round,
same load) and reported as median [min, max]; a target counts as met only at the spread's worse end.
Writes report.md, results.json and pareto.png into --out (default reports/render).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from riftd.cli.args import Subparsers
from riftd.cli.commands.render import SceneOptions, add_render_options, load_inputs
from riftd.core.errors import UserError

if TYPE_CHECKING:
    import moderngl

    from riftd.render.optics import Hmd
    from riftd.render.scene import Scene

TARGET_DIRECT_TIME = 0.6  # direct full-panel frame time / conventional at density 1.0
TARGET_SPARSE_RAYS = 0.35  # adaptive / foveated primary rays / conventional
TARGET_SPARSE_FLIP = 0.03  # adaptive / foveated FLIP - direct FLIP
EDGE_BAND_PX = 12
MIN_ROUNDS = 5
REFS = ("box", "exact")
BASELINE = "conventional clamp d=1 rgb"  # the targets' baseline: SDK sampling, no vignette penalty
PLOT_COST = "cpu_ms"  # the Pareto plots' x axis (wall time is in the tables; on a shared machine it is noisy)
GROUP_COLOURS = {
    "conventional": "tab:red",
    "conventional_variant": "tab:orange",
    "direct": "tab:blue",
    "direct_sdk": "tab:cyan",
    "adaptive": "tab:green",
    "foveated": "tab:purple",
    "shader_all": "tab:gray",
}


def add_parser(bsub: Subparsers) -> None:
    p = bsub.add_parser(
        "render",
        help="error (PSNR/SSIM/FLIP) against frame time per sampling mode, Pareto plots",
        description=(__doc__ or "").split("\n\n")[1],
    )
    add_render_options(p)
    p.add_argument("--out", default="reports/render", help="report folder (default reports/render)")
    p.add_argument(
        "--rounds", type=int, help=f"interleaved timing rounds (default {MIN_ROUNDS}; at least {MIN_ROUNDS})"
    )
    p.add_argument(
        "--ref-spp", type=int, default=4, help="box reference: N x N stratified samples per pixel (default 4)"
    )
    p.add_argument(
        "--replot",
        metavar="RESULTS_JSON",
        help="rewrite report.md and pareto.png from an earlier run's results.json (no rendering)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="CI-sized: fewer sweep points, 2 rounds, 2 x 2 reference (figures not for reports)",
    )
    p.set_defaults(func=run)


def configurations(quick: bool, samp: dict[str, Any]) -> list[dict[str, Any]]:
    """The sweep: one dict of RenderSettings fields (+ a label and group) per row."""
    rows: list[dict[str, Any]] = []

    def add(group: str, label: str, **s: Any) -> None:
        rows.append({"group": group, "label": label, "settings": s})

    densities = (0.5, 1.0) if quick else (0.5, 0.75, 1.0, 1.5)
    for d in densities:
        add(
            "conventional",
            f"conventional clamp d={d:g} rgb",
            mode="conventional",
            density=d,
            chroma="rgb",
            baseline="clamp",
        )
    for edge in ("sdk",) if quick else ("sdk", "black"):
        add(
            "conventional_variant",
            f"conventional {edge} d=1 rgb",
            mode="conventional",
            density=1.0,
            chroma="rgb",
            baseline=edge,
        )
    for chroma in ("off", "resample", "rgb"):
        add("direct", f"direct panel {chroma}", mode="full", chroma=chroma)
    add("direct_sdk", "direct sdk-fov resample", mode="full", fov="sdk", chroma="resample")
    r1, r2 = samp["adaptive_radii_deg"]
    tiers = [(float(r1), float(r2))] + ([] if quick else [(10.0, 25.0), (20.0, 35.0)])
    for t in tiers:
        for chroma in ("resample", "rgb") if t == tiers[0] else ("resample",):
            add("adaptive", f"adaptive {t[0]:g}/{t[1]:g} {chroma}", mode="adaptive", tiers=t, chroma=chroma)
    f0 = float(samp["falloff_deg"])
    falloffs = [f0] + ([] if quick else [4.0, 16.0])
    for f in falloffs:
        add("foveated", f"foveated falloff {f:g} resample", mode="foveated", falloff_deg=f, chroma="resample")
    add("shader_all", "direct panel off, all features compiled", mode="full", chroma="off", shader="all")
    return rows


def regions(hmd: Hmd) -> dict[str, NDArray[np.bool_]]:
    """Pixel masks [1080, 1920] inside the SDK FOV: all, by green-ray eccentricity, the panel-edge band."""
    from riftd.render.raycount import fov_mask

    fov = np.concatenate([fov_mask(hmd, 0), fov_mask(hmd, 1)], axis=1)
    d = hmd.raydir()[..., 1, :]  # green, eye frame, -Z forward
    ecc = np.degrees(np.arctan2(np.hypot(d[..., 0], d[..., 1]), -d[..., 2]))
    vw, vh = hmd.viewport_size
    x = np.arange(2 * vw) % vw
    y = np.arange(vh)
    edge = np.minimum.outer(np.minimum(y, vh - 1 - y), np.minimum(x, vw - 1 - x)) < EDGE_BAND_PX
    return {
        "all": fov,
        "ecc<30": fov & (ecc < 30),
        "ecc30-45": fov & (ecc >= 30) & (ecc < 45),
        "ecc>45": fov & (ecc >= 45),
        f"edge{EDGE_BAND_PX}px": fov & edge,
    }


def spread(values: list[float]) -> dict[str, float] | None:
    """Median and min / max of repeated measurements (None if any is not finite)."""
    if not values or not all(math.isfinite(v) for v in values):
        return None
    return {"median": statistics.median(values), "min": min(values), "max": max(values), "n": len(values)}


class Progress(Protocol):
    """A progress bar (tqdm's): what step runs, and one more step done."""

    def set_description(self, desc: str) -> None: ...
    def update(self, n: float | None = 1) -> bool | None: ...


def measure(
    ctx: moderngl.Context, hmd: Hmd, scene: Scene, quick: bool, rounds: int, ref_spp: int, progress: Progress
) -> dict[str, Any]:
    """References, one warm-up frame per configuration (image + errors), then the interleaved rounds."""
    from riftd.render import metrics
    from riftd.render.raycaster import Raycaster
    from riftd.render.settings import RenderSettings

    masks = regions(hmd)
    rc = Raycaster(ctx, hmd, scene, RenderSettings(mode="full", chroma="rgb", spp=ref_spp))
    rows = configurations(quick, hmd.config["sampling"])
    results: list[dict[str, Any]] = []
    refs: dict[str, NDArray[np.uint8]] = {}
    ref_info: dict[str, dict[str, Any]] = {}
    try:
        for key, settings in (
            ("box", RenderSettings(mode="full", chroma="rgb", spp=ref_spp)),
            ("exact", RenderSettings(mode="full", chroma="rgb")),
        ):
            progress.set_description(f"reference {key}")
            rc.update_settings(settings)
            t0 = time.perf_counter()
            stats = rc.render()
            refs[key] = rc.read_image()
            ref_info[key] = {"rays": stats.rays, "wall_ms": round((time.perf_counter() - t0) * 1e3, 1)}
            progress.update(1)
        ref_info["box"]["spp"] = ref_spp * ref_spp
        ref_info["exact"]["spp"] = 1
        for row in rows:
            progress.set_description(row["label"])
            rc.update_settings(RenderSettings(**row["settings"]))
            stats = rc.render()
            img = rc.read_image()
            errors = {k: metrics.region_errors(refs[k], img, masks) for k in REFS}
            results.append(
                {
                    **row,
                    "rays": stats.rays,
                    "pixels_reconstructed": stats.pixels_reconstructed,
                    "errors": errors,
                    "flip": errors["box"]["all"]["flip"],
                    "psnr": errors["box"]["all"]["psnr"],
                    "ssim": errors["box"]["all"]["ssim"],
                    "_wall": [],
                    "_cpu": [],
                    "_gpu": [],
                }
            )
            progress.update(1)
        for i in range(rounds):
            progress.set_description(f"timing round {i + 1}/{rounds}")
            for r in results:
                rc.update_settings(RenderSettings(**r["settings"]))
                c0 = time.process_time()
                stats = rc.render()
                r["_cpu"].append((time.process_time() - c0) * 1e3)
                r["_wall"].append(stats.wall_ms)
                r["_gpu"].append(stats.gpu_ms)
            progress.update(1)
        gpu_timer = rc.gpu_timer
    finally:
        rc.release()
    for r in results:
        r["wall_ms_rounds"] = [round(v, 2) for v in r.pop("_wall")]
        r["cpu_ms_rounds"] = [round(v, 2) for v in r.pop("_cpu")]
        gpus = r.pop("_gpu")
        r["wall_ms"] = spread(r["wall_ms_rounds"])
        r["cpu_ms"] = spread(r["cpu_ms_rounds"])
        r["gpu_ms"] = spread(gpus)
    return {"reference": ref_info, "rows": results, "gpu_timer": gpu_timer, "regions": list(masks)}


def paired_ratio(a: dict[str, Any], b: dict[str, Any], key: str = "wall_ms_rounds") -> dict[str, float]:
    """Per-round ratios a / b (same round, same load): median, min, max."""
    ratios = [x / y for x, y in zip(a[key], b[key], strict=True) if y > 0]
    return {"median": statistics.median(ratios), "min": min(ratios), "max": max(ratios)}


def beaten_by(res: dict[str, Any], ref: str, cost: str = "wall_ms") -> list[dict[str, Any]]:
    """For each conventional row: the direct rows with lower FLIP that are no slower even at the spread's
    worse end (their slowest round <= the conventional row's fastest), cheapest first. ``cost``: wall_ms or
    cpu_ms (process CPU time: on llvmpipe all GL work is CPU work, and it is far less disturbed by other
    processes on a shared machine than wall time)."""
    conv = [r for r in res["rows"] if r["group"].startswith("conventional")]
    direct = [
        r for r in res["rows"] if not r["group"].startswith("conventional") and r["group"] != "shader_all"
    ]
    out = []
    for c in conv:
        cf = c["errors"][ref]["all"]["flip"]
        wins = [
            d for d in direct if d["errors"][ref]["all"]["flip"] < cf and d[cost]["max"] <= c[cost]["min"]
        ]
        wins.sort(key=lambda d: d[cost]["median"])
        out.append(
            {"conventional": c["label"], "flip": cf, cost: c[cost], "beaten_by": [d["label"] for d in wins]}
        )
    return out


def targets(res: dict[str, Any]) -> dict[str, Any]:
    rows = {r["label"]: r for r in res["rows"]}
    conv = rows[BASELINE]
    out: dict[str, Any] = {"baseline": BASELINE}
    for chroma in ("off", "resample", "rgb"):
        d = rows[f"direct panel {chroma}"]
        ratio = paired_ratio(d, conv)
        cpu = paired_ratio(d, conv, "cpu_ms_rounds")
        out[f"direct_{chroma}_time_ratio"] = ratio
        out[f"direct_{chroma}_cpu_ratio"] = cpu
        out[f"direct_{chroma}_flip_minus_conventional"] = d["flip"] - conv["flip"]
        out[f"direct_{chroma}_meets"] = ratio["max"] <= TARGET_DIRECT_TIME and d["flip"] < conv["flip"]
    for group in ("adaptive", "foveated"):
        r = next(x for x in res["rows"] if x["group"] == group and x["settings"]["chroma"] == "resample")
        d = rows["direct panel resample"]
        ray_ratio = r["rays"]["primary"] / conv["rays"]["primary"]
        out[f"{group}_label"] = r["label"]
        out[f"{group}_ray_ratio"] = ray_ratio
        out[f"{group}_time_ratio"] = paired_ratio(r, conv)
        out[f"{group}_flip_minus_direct"] = r["flip"] - d["flip"]
        out[f"{group}_meets"] = (
            ray_ratio <= TARGET_SPARSE_RAYS and r["flip"] - d["flip"] <= TARGET_SPARSE_FLIP
        )
    out["generated_vs_all_features"] = paired_ratio(
        rows["direct panel off"], rows["direct panel off, all features compiled"]
    )
    out["beaten"] = {ref: beaten_by(res, ref) for ref in REFS}
    out["beaten_cpu"] = {ref: beaten_by(res, ref, "cpu_ms") for ref in REFS}
    return out


def _front(points: list[tuple[float, float]], higher_is_better: bool) -> list[tuple[float, float]]:
    """Pareto front (time ascending) of (time, error) points."""
    front: list[tuple[float, float]] = []
    for t, e in sorted(points):
        if not front or (e > front[-1][1] if higher_is_better else e < front[-1][1]):
            front.append((t, e))
    return front


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = (("flip", "FLIP (lower is better)", False), ("psnr", "PSNR dB", True), ("ssim", "SSIM", True))
    cost = PLOT_COST
    fig, axes = plt.subplots(len(REFS), 3, figsize=(16, 9.5), squeeze=False)
    for i, ref in enumerate(REFS):
        for j, (key, name, higher) in enumerate(metrics):
            ax = axes[i][j]
            for group, colour in GROUP_COLOURS.items():
                sel = [r for r in res["rows"] if r["group"] == group]
                if not sel:
                    continue
                for chroma, marker in (("off", "o"), ("resample", "s"), ("rgb", "^")):
                    pts = [r for r in sel if r["settings"].get("chroma", "off") == chroma]
                    if not pts:
                        continue
                    x = np.array([r[cost]["median"] for r in pts])
                    lo = x - np.array([r[cost]["min"] for r in pts])
                    hi = np.array([r[cost]["max"] for r in pts]) - x
                    y = [_finite(r["errors"][ref]["all"][key]) for r in pts]
                    ax.errorbar(
                        x,
                        y,
                        xerr=[lo, hi],
                        fmt=marker,
                        c=colour,
                        ms=5,
                        lw=0.8,
                        capsize=2,
                        label=f"{group} ({chroma})" if i == 0 and j == 0 else None,
                    )
            for fam, colour, style in (("conventional", "tab:red", "--"), ("direct", "tab:blue", "-")):
                pts = [
                    (r[cost]["median"], r["errors"][ref]["all"][key])
                    for r in res["rows"]
                    if (r["group"].startswith("conventional")) == (fam == "conventional")
                    and r["group"] != "shader_all"
                    and math.isfinite(_finite(r["errors"][ref]["all"][key]))
                ]
                front = _front(pts, higher)
                if front:
                    ax.step(*zip(*front, strict=True), where="post", c=colour, ls=style, lw=1.0, alpha=0.7)
            for r in res["rows"]:
                if r["group"] == "conventional":
                    ax.annotate(
                        f"d={r['settings']['density']:g}",
                        (r[cost]["median"], _finite(r["errors"][ref]["all"][key])),
                        fontsize=6,
                        xytext=(3, 3),
                        textcoords="offset points",
                    )
            ax.set_xlabel("frame time, process CPU ms (median, bars: min-max over rounds)")
            ax.set_ylabel(f"{name} vs {ref} reference")
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=6, ncol=2)
    fig.suptitle(
        f"Error vs frame time, scene {res['scene']} ({res['machine']['renderer']}, {res['rounds']} rounds); "
        "lines: Pareto fronts (red dashed conventional, blue direct)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _finite(v: float | None) -> float:
    """results.json stores inf (identical images: PSNR) as null."""
    return math.nan if v is None else float(v)


def _num(v: float | None, fmt: str) -> str:
    return "inf" if v is None else format(v, fmt)


def _ms(s: dict[str, Any] | None, digits: int = 0) -> str:
    if s is None:
        return "n/a"
    return f"{s['median']:.{digits}f} [{s['min']:.{digits}f}-{s['max']:.{digits}f}]"


def _ratio(s: dict[str, Any]) -> str:
    return f"{s['median']:.3f}x [{s['min']:.3f}-{s['max']:.3f}]"


def _config_table(res: dict[str, Any]) -> list[str]:
    m, ref, rows = res["machine"], res["reference"], res["rows"]
    conv = next(r for r in rows if r["label"] == res["targets"]["baseline"])
    gpu_note = (
        "GPU ms from timer queries."
        if res["gpu_timer"]
        else "GPU ms: n/a, the driver's timer queries do not time compute work (llvmpipe runs it on the CPU)."
    )
    lines = [
        f"# Render benchmark: scene `{res['scene']}`",
        "",
        f"Machine: {m['renderer']} ({m['gl_version']}), {m['cpus']} CPUs, {m['platform']}. "
        f"References: `box` = direct rgb, {ref['box']['spp']} stratified samples per pixel averaged "
        f"({ref['box']['rays']['primary']:,} rays); `exact` = direct rgb, each channel's own ray through the "
        "pixel centre (direct rgb scores 0 against it by construction). Errors inside the SDK FOV "
        "rectangle; FLIP at 10 ppd. "
        f"Times: {res['rounds']} interleaved rounds after a warm-up frame, median [min-max]; wall = render() "
        f"including the counter read-back (a full sync), CPU = this process's CPU time. {gpu_note}",
        "",
        "| configuration | primary rays | x conv | wall ms | CPU ms | GPU ms | FLIP box | PSNR box | "
        "SSIM box | FLIP exact | PSNR exact |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        e, x = r["errors"]["box"]["all"], r["errors"]["exact"]["all"]
        lines.append(
            f"| {r['label']} | {r['rays']['primary']:,} | {r['rays']['primary'] / conv['rays']['primary']:.3f} | "
            f"{_ms(r['wall_ms'])} | {_ms(r['cpu_ms'])} | {_ms(r['gpu_ms'], 1)} | {e['flip']:.4f} | "
            f"{_num(e['psnr'], '.2f')} | {e['ssim']:.4f} | {x['flip']:.4f} | {_num(x['psnr'], '.2f')} |"
        )
    return lines


def _region_table(res: dict[str, Any]) -> list[str]:
    names = res["regions"][1:]
    lines = [
        "",
        "## Error by region (FLIP vs box / vs exact; blue MAE in 8-bit steps vs box)",
        "",
        "| configuration | " + " | ".join(names) + " | blue MAE " + names[-1] + " |",
        "|---|" + "---:|" * (len(names) + 1),
    ]
    for r in res["rows"]:
        cells = [
            f"{r['errors']['box'][n]['flip']:.4f} / {r['errors']['exact'][n]['flip']:.4f}" for n in names
        ]
        blue = r["errors"]["box"][names[-1]]["mae_rgb"][2]
        lines.append(f"| {r['label']} | " + " | ".join(cells) + f" | {blue:.2f} |")
    return lines


def _target_lines(t: dict[str, Any]) -> list[str]:
    yes = {True: "met", False: "**not met**"}
    lines = ["", "## Targets (paired per-round ratios, median [min-max]; met only at the worse end)", ""]
    lines.append(f"Baseline: {t['baseline']}.")
    lines.append("")
    for chroma, what in (
        ("resample", "1 green ray per pixel + guard rays, R/B resampled"),
        ("off", "no CA correction"),
        ("rgb", "3 rays per pixel"),
    ):
        lines.append(
            f"- Direct full panel, chroma {chroma} ({what}): wall {_ratio(t[f'direct_{chroma}_time_ratio'])}, "
            f"CPU {_ratio(t[f'direct_{chroma}_cpu_ratio'])} of conventional (target <= {TARGET_DIRECT_TIME} "
            f"at the max), FLIP {t[f'direct_{chroma}_flip_minus_conventional']:+.4f} vs conventional "
            f"(target < 0): {yes[t[f'direct_{chroma}_meets']]}."
        )
    for group in ("adaptive", "foveated"):
        lines.append(
            f"- {t[f'{group}_label']}: {t[f'{group}_ray_ratio']:.3f}x conventional primary rays (target <= "
            f"{TARGET_SPARSE_RAYS}), wall {_ratio(t[f'{group}_time_ratio'])}, FLIP "
            f"{t[f'{group}_flip_minus_direct']:+.4f} vs direct resample (target <= +{TARGET_SPARSE_FLIP}): "
            f"{yes[t[f'{group}_meets']]}."
        )
    lines.append(
        f"- Scene-generated shader vs every feature compiled in: {_ratio(t['generated_vs_all_features'])} "
        "the frame time."
    )
    return lines


def _pareto_lines(t: dict[str, Any]) -> list[str]:
    lines = [
        "",
        "## Pareto: which conventional points a direct mode beats (lower FLIP, no slower at the "
        "spread's worse end: its slowest round <= the conventional point's fastest)",
        "",
    ]
    for what, key, cost in (("CPU time", "beaten_cpu", "cpu_ms"), ("wall time", "beaten", "wall_ms")):
        for refname in REFS:
            lines.append(f"By {what}, against the `{refname}` reference:")
            lines.append("")
            for b in t[key][refname]:
                who = ", ".join(b["beaten_by"]) if b["beaten_by"] else "**none**"
                lines.append(
                    f"- {b['conventional']} (FLIP {b['flip']:.4f}, {_ms(b[cost])} ms): beaten by {who}."
                )
            lines.append("")
    return lines


def report(res: dict[str, Any]) -> str:
    lines = (
        _config_table(res)
        + _region_table(res)
        + _target_lines(res["targets"])
        + _pareto_lines(res["targets"])
    )
    lines += ["![error vs CPU frame time](pareto.png)", ""]
    return "\n".join(lines)


def replot(path: Path, out: Path) -> int:
    """Targets, report and plot again from a stored results.json (e.g. after changing the report)."""
    try:
        res = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"{path}: cannot read bench results ({exc})") from None
    if not isinstance(res, dict) or "rows" not in res or "reference" not in res:
        raise UserError(f"{path}: not a results.json of riftd bench render")
    res["targets"] = targets(res)
    out.mkdir(parents=True, exist_ok=True)
    from riftd.api.rpc import json_safe

    (out / "results.json").write_text(json.dumps(json_safe(res), indent=2) + "\n")
    plot(res, out / "pareto.png")
    (out / "report.md").write_text(report(res))
    print(f"wrote {out / 'report.md'}, {out / 'pareto.png'}", file=sys.stderr)
    return 0


@dataclass(frozen=True)
class BenchRenderArgs:
    scene: SceneOptions
    out: Path
    rounds: int
    ref_spp: int
    replot: Path | None
    quick: bool

    @classmethod
    def read(cls, ns: argparse.Namespace) -> BenchRenderArgs:
        rounds = ns.rounds if ns.rounds is not None else (2 if ns.quick else MIN_ROUNDS)
        return cls(
            SceneOptions.read(ns),
            Path(ns.out),
            rounds,
            ns.ref_spp,
            Path(ns.replot) if ns.replot else None,
            ns.quick,
        )


def run(ns: argparse.Namespace) -> int:
    args = BenchRenderArgs.read(ns)
    if args.replot:
        return replot(args.replot, args.out)
    rounds = args.rounds
    if rounds < 1 or (rounds < MIN_ROUNDS and not args.quick) or not (1 <= args.ref_spp <= 8):
        raise UserError(f"--rounds must be >= {MIN_ROUNDS} (any >= 1 with --quick) and --ref-spp in 1..8")
    ctx, hmd, scene = load_inputs(args.scene.scene, args.scene.hmd)
    if args.scene.lens_overrides():
        hmd = hmd.replace(**args.scene.lens_overrides())
    try:
        from tqdm import tqdm
    except ImportError:
        raise UserError("riftd bench render needs the bench extra: pip install 'riftd[bench]'") from None
    ref_spp = min(args.ref_spp, 2) if args.quick else args.ref_spp
    out = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create {out}: {exc.strerror or exc}") from None
    n_rows = len(configurations(args.quick, hmd.config["sampling"])) + len(REFS) + rounds
    from riftd.render.context import describe

    info = describe(ctx)
    with tqdm(total=n_rows, desc="reference", file=sys.stderr, unit="step") as bar:
        res = measure(ctx, hmd, scene, args.quick, rounds, ref_spp, bar)
    res.update(
        scene=scene.name,
        rounds=rounds,
        quick=args.quick,
        machine={
            "renderer": info["GL_RENDERER"],
            "gl_version": info["GL_VERSION"],
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
        },
    )
    res["targets"] = targets(res)
    from riftd.api.rpc import json_safe

    (out / "results.json").write_text(json.dumps(json_safe(res), indent=2, default=_json_default) + "\n")
    plot(res, out / "pareto.png")
    text = report(res)
    (out / "report.md").write_text(text)
    print(text)
    print(f"wrote {out / 'report.md'}, {out / 'results.json'}, {out / 'pareto.png'}", file=sys.stderr)
    return 0


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")
