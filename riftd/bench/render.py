"""`riftd bench render --scene S`: image error against run time for every sampling mode.

Reference: direct, chroma rgb, 4 x 4 stratified samples per pixel in display space. For each mode and a
sweep of its parameter (conventional pixel density, adaptive ring radii, foveated falloff, chroma off/rgb):
GPU-counted rays, GPU ms (timer queries; n/a where the driver cannot time compute, e.g. llvmpipe),
wall ms (median of --frames), and PSNR / SSIM / FLIP (at ~10 pixels per degree) against the reference,
inside the SDK FOV rectangle (the region every mode displays; the conventional eye buffer ends there).
Also: the same frame with every shader feature compiled in vs the scene-generated shader.
Writes report.md, results.json and error_vs_time.png into --out (default reports/render).
"""

from __future__ import annotations

import json
import math
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from riftd.commands.render import add_render_options, load_inputs
from riftd.errors import UserError

TARGET_DIRECT_TIME = 0.6  # direct full-panel frame time / conventional at density 1.0
TARGET_SPARSE_RAYS = 0.35  # adaptive / foveated primary rays / conventional
TARGET_SPARSE_FLIP = 0.03  # adaptive / foveated FLIP - direct FLIP


def add_parser(bsub):
    p = bsub.add_parser(
        "render",
        help="error (PSNR/SSIM/FLIP) against run time per sampling mode",
        description=__doc__.split("\n\n")[1],
    )
    add_render_options(p)
    p.add_argument("--out", default="reports/render", help="report folder (default reports/render)")
    p.add_argument("--frames", type=int, help="timing rounds over all configurations (default 3, --quick 1)")
    p.add_argument(
        "--ref-spp", type=int, default=4, help="reference: N x N stratified samples per pixel (default 4)"
    )
    p.add_argument(
        "--quick", action="store_true", help="CI-sized: fewer sweep points, 1 frame, 2 x 2 reference"
    )
    p.set_defaults(func=run)


def configurations(quick: bool, samp: dict) -> list[dict]:
    """The sweep: one dict of RenderSettings fields (+ a label and group) per row."""
    rows: list[dict] = []

    def add(group, label, **s):
        rows.append({"group": group, "label": label, "settings": s})

    densities = (0.5, 1.0, 1.5) if quick else (0.5, 0.75, 1.0, 1.25, 1.5)
    for d in densities:
        add("conventional", f"conventional d={d:g} rgb", mode="conventional", density=d, chroma="rgb")
    add("conventional", "conventional d=1 off", mode="conventional", density=1.0, chroma="off")
    for chroma in ("off", "resample", "rgb"):
        add("direct", f"direct panel {chroma}", mode="full", chroma=chroma)
    for chroma in ("off", "resample"):
        add("direct_sdk", f"direct sdk-fov {chroma}", mode="full", fov="sdk", chroma=chroma)
    r1, r2 = samp["adaptive_radii_deg"]
    tiers = [(r1, r2)] + ([] if quick else [(10.0, 25.0), (20.0, 35.0), (40.0, 50.0)])
    for t in tiers:
        for chroma in ("off", "resample", "rgb") if t == (r1, r2) else ("resample",):
            add("adaptive", f"adaptive {t[0]:g}/{t[1]:g} {chroma}", mode="adaptive", tiers=t, chroma=chroma)
    f0 = samp["falloff_deg"]
    falloffs = [f0] + ([] if quick else [4.0, 12.0, 16.0])
    for f in falloffs:
        for chroma in ("off", "resample", "rgb") if f == f0 else ("resample",):
            add("foveated", f"foveated falloff {f:g} {chroma}", mode="foveated", falloff_deg=f, chroma=chroma)
    add("shader_all", "direct panel off, all features compiled", mode="full", chroma="off", shader="all")
    return rows


def measure(ctx, hmd, scene, quick: bool, frames: int, ref_spp: int, progress) -> dict:
    """Reference, then per configuration one warm-up frame (image + metrics), then ``frames`` timing rounds
    over all configurations in turn (round-robin, so load from other processes spreads over all rows)."""
    from riftd.render import metrics
    from riftd.render.raycaster import Raycaster, RenderSettings
    from riftd.render.raycount import fov_mask

    mask = np.concatenate([fov_mask(hmd, 0), fov_mask(hmd, 1)], axis=1)
    rc = Raycaster(ctx, hmd, scene, RenderSettings(mode="full", chroma="rgb", spp=ref_spp))
    rows = configurations(quick, hmd.config["sampling"])
    results = []
    try:
        t0 = time.perf_counter()
        ref_stats = rc.render()
        ref = rc.read_image()
        ref_ms = (time.perf_counter() - t0) * 1e3
        progress.update(1)
        for row in rows:
            progress.set_description(row["label"])
            rc.update_settings(RenderSettings(**row["settings"]))
            stats = rc.render()
            img = rc.read_image()
            results.append(
                {
                    **row,
                    "rays": stats.rays,
                    "pixels_reconstructed": stats.pixels_reconstructed,
                    "psnr": round(metrics.psnr(ref, img, mask=mask), 3),
                    "ssim": round(metrics.ssim(ref, img, mask=mask), 4),
                    "flip": round(metrics.flip(ref, img, ppd=10.0, mask=mask), 4),
                    "_wall": [],
                    "_gpu": [],
                }
            )
            progress.update(1)
        for i in range(frames):
            progress.set_description(f"timing round {i + 1}/{frames}")
            for r in results:
                rc.update_settings(RenderSettings(**r["settings"]))
                stats = rc.render()
                r["_wall"].append(stats.wall_ms)
                r["_gpu"].append(stats.gpu_ms)
            progress.update(1)
    finally:
        rc.release()
    for r in results:
        walls, gpus = r.pop("_wall"), r.pop("_gpu")
        r["wall_ms"] = round(min(walls), 2)
        r["wall_ms_median"] = round(statistics.median(walls), 2)
        r["gpu_ms"] = round(min(gpus), 3) if all(math.isfinite(g) for g in gpus) else None
    return {
        "reference": {
            "spp": ref_spp * ref_spp,
            "chroma": "rgb",
            "rays": ref_stats.rays,
            "wall_ms": round(ref_ms, 1),
        },
        "rows": results,
    }


def targets(res: dict) -> dict:
    rows = {r["label"]: r for r in res["rows"]}
    conv = next(
        r
        for r in res["rows"]
        if r["group"] == "conventional"
        and r["settings"]["density"] == 1.0
        and r["settings"]["chroma"] == "rgb"
    )
    out = {"baseline": conv["label"]}
    for chroma in ("off", "resample", "rgb"):
        d = rows[f"direct panel {chroma}"]
        out[f"direct_{chroma}_time_ratio"] = round(d["wall_ms"] / conv["wall_ms"], 3)
        out[f"direct_{chroma}_flip_minus_conventional"] = round(d["flip"] - conv["flip"], 4)
        out[f"direct_{chroma}_meets"] = (
            d["wall_ms"] / conv["wall_ms"] <= TARGET_DIRECT_TIME and d["flip"] < conv["flip"]
        )
    for group in ("adaptive", "foveated"):
        for chroma in ("off", "resample", "rgb"):
            r = next(x for x in res["rows"] if x["group"] == group and x["settings"]["chroma"] == chroma)
            d = rows[f"direct panel {chroma}"]
            ray_ratio = r["rays"]["primary"] / conv["rays"]["primary"]
            out[f"{group}_{chroma}_ray_ratio"] = round(ray_ratio, 3)
            out[f"{group}_{chroma}_flip_minus_direct"] = round(r["flip"] - d["flip"], 4)
            out[f"{group}_{chroma}_meets"] = (
                ray_ratio <= TARGET_SPARSE_RAYS and r["flip"] - d["flip"] <= TARGET_SPARSE_FLIP
            )
    gen, allf = rows["direct panel off"], rows["direct panel off, all features compiled"]
    out["generated_vs_all_features_wall_ratio"] = round(gen["wall_ms"] / allf["wall_ms"], 3)
    return out


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5))
    colours = {
        "conventional": "tab:red",
        "direct": "tab:blue",
        "direct_sdk": "tab:cyan",
        "adaptive": "tab:green",
        "foveated": "tab:purple",
        "shader_all": "tab:gray",
    }
    for group, colour in colours.items():
        rows = [r for r in res["rows"] if r["group"] == group]
        if not rows:
            continue
        for chroma, marker in (("off", "o"), ("resample", "s"), ("rgb", "^")):
            sel = [r for r in rows if r["settings"].get("chroma", "off") == chroma]
            if sel:
                ax.scatter(
                    [r["wall_ms"] for r in sel],
                    [r["flip"] for r in sel],
                    c=colour,
                    marker=marker,
                    label=f"{group} ({chroma})",
                )
        if group == "conventional":
            sel = sorted((r for r in rows if r["settings"]["chroma"] == "rgb"), key=lambda r: r["wall_ms"])
            ax.plot([r["wall_ms"] for r in sel], [r["flip"] for r in sel], c=colour, lw=0.8)
            for r in sel:
                ax.annotate(
                    f"d={r['settings']['density']:g}",
                    (r["wall_ms"], r["flip"]),
                    fontsize=7,
                    xytext=(3, 3),
                    textcoords="offset points",
                )
    ax.set_xlabel("frame wall time (ms, fastest of the timed frames)")
    ax.set_ylabel(f"FLIP vs {res['reference']['spp']}-spp reference (lower is better)")
    ax.set_title(f"Error vs time, scene {res['scene']} ({res['machine']['renderer']})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def report(res: dict) -> str:
    m, t = res["machine"], res["targets"]
    lines = [
        f"# Render benchmark: scene `{res['scene']}`",
        "",
        f"Machine: {m['renderer']} ({m['gl_version']}), {m['cpus']} CPUs, {m['platform']}. "
        f"Reference: direct, chroma rgb, {res['reference']['spp']} stratified samples per pixel "
        f"({res['reference']['rays']['primary']:,} rays, {res['reference']['wall_ms']:.0f} ms). "
        "Errors inside the SDK FOV rectangle (the region every mode displays); FLIP at 10 ppd. "
        f"Times: the fastest of {res['frames']} frame(s) per configuration, taken round-robin after a warm-up "
        "(the machine is shared; medians are in results.json); GPU ms "
        + (
            "from timer queries."
            if res["rows"] and res["rows"][0]["gpu_ms"] is not None
            else "n/a (the driver's timer queries do not cover compute work)."
        ),
        "",
        "| configuration | primary rays | x conv | shadow | reflection | wall ms | GPU ms | PSNR | SSIM | FLIP |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    conv = next(r for r in res["rows"] if r["label"] == t["baseline"])
    for r in res["rows"]:
        gpu = "n/a" if r["gpu_ms"] is None else f"{r['gpu_ms']:.1f}"
        lines.append(
            f"| {r['label']} | {r['rays']['primary']:,} | {r['rays']['primary'] / conv['rays']['primary']:.3f} | "
            f"{r['rays']['shadow']:,} | {r['rays']['reflection']:,} | {r['wall_ms']:.0f} | {gpu} | "
            f"{r['psnr']:.2f} | {r['ssim']:.4f} | {r['flip']:.4f} |"
        )
    yes = {True: "met", False: "**not met**"}
    lines += [
        "",
        "## Targets (ratios within this run)",
        "",
        f"Baseline: {t['baseline']}.",
        "",
    ]
    for chroma, what in (
        ("resample", "1 ray per pixel, R/B resampled"),
        ("off", "no CA correction"),
        ("rgb", "3 rays per pixel"),
    ):
        lines.append(
            f"- Direct full panel, chroma {chroma} ({what}): frame time {t[f'direct_{chroma}_time_ratio']:.3f}x "
            f"conventional (target <= {TARGET_DIRECT_TIME}), FLIP {t[f'direct_{chroma}_flip_minus_conventional']:+.4f} "
            f"vs conventional (target < 0): {yes[t[f'direct_{chroma}_meets']]}."
        )
    for group in ("adaptive", "foveated"):
        for chroma in ("off", "resample", "rgb"):
            lines.append(
                f"- {group.capitalize()}, chroma {chroma}: {t[f'{group}_{chroma}_ray_ratio']:.3f}x conventional "
                f"primary rays (target <= {TARGET_SPARSE_RAYS}), FLIP {t[f'{group}_{chroma}_flip_minus_direct']:+.4f} "
                f"vs direct {chroma} (target <= +{TARGET_SPARSE_FLIP}): {yes[t[f'{group}_{chroma}_meets']]}."
            )
    lines += [
        f"- Scene-generated shader vs every feature compiled in: {t['generated_vs_all_features_wall_ratio']:.3f}x "
        "the frame time.",
        "",
        "![error vs time](error_vs_time.png)",
        "",
    ]
    return "\n".join(lines)


def run(args) -> int:
    if (args.frames is not None and args.frames < 1) or not (1 <= args.ref_spp <= 8):
        raise UserError("--frames must be >= 1 and --ref-spp in 1..8")
    ctx, hmd, scene = load_inputs(args)
    if args.model or args.spline:
        hmd = hmd.replace(**{k: v for k, v in (("model", args.model), ("spline", args.spline)) if v})
    try:
        from tqdm import tqdm
    except ImportError:
        raise UserError("riftd bench render needs the bench extra: pip install 'riftd[bench]'") from None
    frames = args.frames or (1 if args.quick else 3)
    ref_spp = min(args.ref_spp, 2) if args.quick else args.ref_spp
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create {out}: {exc.strerror or exc}") from None
    n_rows = len(configurations(args.quick, hmd.config["sampling"])) + 1 + frames
    from riftd.render.context import describe

    info = describe(ctx)
    with tqdm(total=n_rows, desc="reference", file=sys.stderr, unit="cfg") as bar:
        res = measure(ctx, hmd, scene, args.quick, frames, ref_spp, bar)
    import os

    res.update(
        scene=scene.name,
        frames=frames,
        quick=args.quick,
        machine={
            "renderer": info["GL_RENDERER"],
            "gl_version": info["GL_VERSION"],
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
        },
    )
    res["targets"] = targets(res)
    (out / "results.json").write_text(json.dumps(res, indent=2) + "\n")
    plot(res, out / "error_vs_time.png")
    text = report(res)
    (out / "report.md").write_text(text)
    print(text)
    print(f"wrote {out / 'report.md'}, {out / 'results.json'}, {out / 'error_vs_time.png'}", file=sys.stderr)
    return 0
