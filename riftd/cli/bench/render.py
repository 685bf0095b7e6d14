"""`riftd bench render --scene S`: image error against frame time for every sampling mode, as Pareto plots.

Configurations: conventional (the SDK pipeline) at several eye-buffer densities with clamp-to-edge taps,
plus its `sdk` (clamp + the SDK's edge vignette) and `black` (0 outside the eye buffer) variants at density 1; direct
full panel with chroma off / resample / rgb; direct inside the SDK FOV; adaptive at several ring radii and
foveated at several falloffs (the sparse modes' ray budgets); matched (rays per pixel from the lens and
the eye's acuity) at three quality knobs; the governor's 2x2 / 4x4 lattices; each sparse configuration
again with the cubic reconstruction (`cubic`) and with temporal gap filling (`sparse_taa`: each cell's
traced pixel moves every frame, the reprojected history fills the rest); direct with temporal
accumulation (`taa`: jittered rays, reprojected history); temporal rows after --warmup still frames. Two references, both direct through the
lens model: `box` = chroma rgb with N x N stratified sub-samples per pixel averaged (a box filter, which
rewards blur), and `exact` = each channel's own ray through the pixel centre (point-sampled, no filter;
direct rgb scores 0 against it by construction). Errors are PSNR / SSIM / FLIP (10 pixels per degree)
inside the SDK FOV rectangle (what every mode shows), overall and by region: eccentricity < 30 deg,
30-45, > 45, and the 12 px panel-edge band. Timing: every configuration once per round, rounds
interleaved (A B C ... A B C ...), >= 5 rounds after a warm-up frame; per configuration the median and
the min-max spread of wall time and process CPU time (llvmpipe's threads are in-process), GPU time from
timer queries where the driver times compute (not llvmpipe). Ratios are paired per round (same round,
same load) and reported as median [min, max]; a target counts as met only at the spread's worse end.
Then a moving-head sequence (render_motion.py: a scripted head turn, FLIP per frame against the `box`
reference at each frame's pose, its mean and worst frame, and the flicker). Writes report.md,
results.json, pareto.png and pareto-motion.png into --out (default reports/render).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from riftd.cli.args import Subparsers
from riftd.cli.bench.render_motion import MOTION_LABELS, measure_motion, plot_motion
from riftd.cli.bench.render_report import BASELINE, REFS, plot, report, spread, targets
from riftd.cli.commands.render import SceneOptions, add_render_options, load_inputs
from riftd.core.errors import UserError

if TYPE_CHECKING:
    import moderngl

    from riftd.render.optics import Hmd
    from riftd.render.raycaster import Raycaster
    from riftd.render.scene import Scene

EDGE_BAND_PX = 12
MIN_ROUNDS = 5
STILL_WARMUP = 20  # still frames before a temporal configuration is measured (its history caps at 16)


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
        "--warmup",
        type=int,
        default=STILL_WARMUP,
        help=f"still frames rendered before a temporal configuration is measured (default {STILL_WARMUP})",
    )
    p.add_argument(
        "--motion-frames",
        type=int,
        default=6,
        help="measured frames of the moving-head sequence (default 6; 0: no sequence)",
    )
    p.add_argument("--motion-warmup", type=int, default=8, help="unmeasured frames before them (default 8)")
    p.add_argument(
        "--only",
        action="append",
        metavar="TEXT",
        help="keep only configurations whose label contains TEXT (repeatable; the baseline always stays)",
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
    q0 = float(samp["matched_quality"])
    for q in (q0,) if quick else (q0 / 4, q0, q0 * 4):
        add("matched", f"matched q={q:g} resample", mode="matched", quality=q, chroma="resample")
    for k in () if quick else (2, 4):
        add("lattice", f"direct lattice {k}x{k} resample", mode="full", min_spacing=k, chroma="resample")
    # the cubic reconstruction beside the default sparse configurations' bilinear ones (label + " cubic")
    twins = {
        f"adaptive {r1:g}/{r2:g} resample",
        f"foveated falloff {f0:g} resample",
        f"matched q={q0:g} resample",
        "direct lattice 2x2 resample",
        "direct lattice 4x4 resample",
    }
    for row in [r for r in rows if r["label"] in twins]:
        add("cubic", row["label"] + " cubic", **row["settings"], reconstruct="cubic")
    # the same default sparse configurations with temporal gap filling (label + " taa"; fov panel only)
    for row in [r for r in rows if r["label"] in twins and r["group"] != "lattice"]:
        add("sparse_taa", row["label"] + " taa", **row["settings"], temporal="accumulate")
    add("shader_all", "direct panel off, all features compiled", mode="full", chroma="off", shader="all")
    for chroma, fov in (("resample", "panel"), ("off", "panel"), ("resample", "sdk")):
        where = "panel" if fov == "panel" else "sdk-fov"
        add(
            "temporal",
            f"direct {where} {chroma} taa",
            mode="full",
            chroma=chroma,
            fov=fov,
            temporal="accumulate",
        )
    return rows


def select(rows: list[dict[str, Any]], only: list[str] | None) -> list[dict[str, Any]]:
    """The rows whose label contains one of ``only`` (all rows for None), and always the baseline."""
    if not only:
        return rows
    return [r for r in rows if r["label"] == BASELINE or any(o in r["label"] for o in only)]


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


class Progress(Protocol):
    """A progress bar (tqdm's): what step runs, and one more step done."""

    def set_description(self, desc: str) -> None: ...
    def update(self, n: float | None = 1) -> bool | None: ...


def measure(
    ctx: moderngl.Context,
    hmd: Hmd,
    scene: Scene,
    rows: list[dict[str, Any]],
    rounds: int,
    ref_spp: int,
    warmup: int,
    progress: Progress,
) -> dict[str, Any]:
    """References, one warm-up frame per configuration (``warmup`` for a temporal one, in a renderer of
    its own that keeps its history) with its image and errors, then the interleaved rounds."""
    from riftd.render import metrics
    from riftd.render.raycaster import Raycaster
    from riftd.render.settings import RenderSettings

    masks = regions(hmd)
    rc = Raycaster(ctx, hmd, scene, RenderSettings(mode="full", chroma="rgb", spp=ref_spp))
    own: dict[str, Raycaster] = {}  # temporal rows: their history survives the other rows' frames
    results: list[dict[str, Any]] = []
    try:
        refs, ref_info = _references(rc, ref_spp, progress)
        for row in rows:
            progress.set_description(row["label"])
            r_rc = rc
            if row["settings"].get("temporal", "off") != "off":
                r_rc = own[row["label"]] = Raycaster(ctx, hmd, scene, RenderSettings(**row["settings"]))
                for _ in range(max(0, warmup - 1)):
                    r_rc.render()
            else:
                rc.update_settings(RenderSettings(**row["settings"]))
            stats = r_rc.render()
            img = r_rc.read_image()
            errors = {k: metrics.region_errors(refs[k], img, masks) for k in REFS}
            results.append(
                {
                    **row,
                    "rays": stats.rays,
                    "pixels_reconstructed": stats.pixels_reconstructed,
                    "errors": errors,
                    "temporal": stats.temporal,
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
                r_rc = own.get(r["label"], rc)
                r_rc.update_settings(RenderSettings(**r["settings"]))  # the same settings keep a history
                c0 = time.process_time()
                stats = r_rc.render()
                r["_cpu"].append((time.process_time() - c0) * 1e3)
                r["_wall"].append(stats.wall_ms)
                r["_gpu"].append(stats.gpu_ms)
            progress.update(1)
        gpu_timer = rc.gpu_timer
    finally:
        rc.release()
        for o in own.values():
            o.release()
    for r in results:
        r["wall_ms_rounds"] = [round(v, 2) for v in r.pop("_wall")]
        r["cpu_ms_rounds"] = [round(v, 2) for v in r.pop("_cpu")]
        gpus = r.pop("_gpu")
        r["wall_ms"] = spread(r["wall_ms_rounds"])
        r["cpu_ms"] = spread(r["cpu_ms_rounds"])
        r["gpu_ms"] = spread(gpus)
    return {"reference": ref_info, "rows": results, "gpu_timer": gpu_timer, "regions": list(masks)}


def _references(
    rc: Raycaster, ref_spp: int, progress: Progress
) -> tuple[dict[str, NDArray[np.uint8]], dict[str, dict[str, Any]]]:
    """The `box` and `exact` reference images at the identity pose, and what they cost."""
    from riftd.render.settings import RenderSettings

    refs: dict[str, NDArray[np.uint8]] = {}
    info: dict[str, dict[str, Any]] = {}
    for key, settings in (
        ("box", RenderSettings(mode="full", chroma="rgb", spp=ref_spp)),
        ("exact", RenderSettings(mode="full", chroma="rgb")),
    ):
        progress.set_description(f"reference {key}")
        rc.update_settings(settings)
        t0 = time.perf_counter()
        stats = rc.render()
        refs[key] = rc.read_image()
        info[key] = {"rays": stats.rays, "wall_ms": round((time.perf_counter() - t0) * 1e3, 1)}
        progress.update(1)
    info["box"]["spp"] = ref_spp * ref_spp
    info["exact"]["spp"] = 1
    return refs, info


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
    if "motion" in res:
        plot_motion(res["motion"], out / "pareto-motion.png")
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
    warmup: int
    motion_frames: int
    motion_warmup: int
    only: list[str] | None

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
            ns.warmup,
            ns.motion_frames,
            ns.motion_warmup,
            ns.only,
        )


def run(ns: argparse.Namespace) -> int:
    args = BenchRenderArgs.read(ns)
    if args.replot:
        return replot(args.replot, args.out)
    rounds = args.rounds
    if rounds < 1 or (rounds < MIN_ROUNDS and not args.quick) or not (1 <= args.ref_spp <= 8):
        raise UserError(f"--rounds must be >= {MIN_ROUNDS} (any >= 1 with --quick) and --ref-spp in 1..8")
    if not (1 <= args.warmup <= 1000 and 0 <= args.motion_frames <= 1000 and 0 <= args.motion_warmup <= 1000):
        raise UserError("--warmup must be in 1..1000, --motion-frames and --motion-warmup in 0..1000")
    ctx, hmd, scene = load_inputs(args.scene.scene, args.scene.hmd, args.scene.config)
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
    rows = select(configurations(args.quick, hmd.config["sampling"]), args.only)
    motion_rows = [r for r in rows if r["label"] in MOTION_LABELS] if args.motion_frames else []
    n_motion = args.motion_warmup + args.motion_frames if motion_rows else 0
    n_rows = len(rows) + len(REFS) + rounds + n_motion
    from riftd.render.context import describe

    info = describe(ctx)
    with tqdm(total=n_rows, desc="reference", file=sys.stderr, unit="step") as bar:
        res = measure(ctx, hmd, scene, rows, rounds, ref_spp, args.warmup, bar)
        if motion_rows:
            masks = regions(hmd)
            res["motion"] = measure_motion(
                ctx, hmd, scene, motion_rows, masks, args.motion_warmup, args.motion_frames, ref_spp, bar
            )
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
    if "motion" in res:
        plot_motion(res["motion"], out / "pareto-motion.png")
    text = report(res)
    (out / "report.md").write_text(text)
    print(text)
    print(f"wrote {out / 'report.md'}, {out / 'results.json'}, {out / 'pareto.png'}", file=sys.stderr)
    return 0


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")
