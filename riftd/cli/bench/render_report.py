"""``riftd bench render``'s report: the Markdown tables and the Pareto plots (matplotlib, from the
``bench`` extra) of a run's results."""

from __future__ import annotations

import math
import statistics
from pathlib import Path
from typing import Any

import numpy as np

TARGET_DIRECT_TIME = 0.6  # direct full-panel frame time / conventional at density 1.0
TARGET_SPARSE_RAYS = 0.35  # adaptive / foveated primary rays / conventional
TARGET_SPARSE_FLIP = 0.03  # adaptive / foveated FLIP - direct FLIP
REFS = ("box", "exact")
BASELINE = "conventional clamp d=1 rgb"  # the targets' baseline: SDK sampling, no vignette penalty
GROUP_COLOURS = {
    "conventional": "tab:red",
    "conventional_variant": "tab:orange",
    "direct": "tab:blue",
    "direct_sdk": "tab:cyan",
    "adaptive": "tab:green",
    "foveated": "tab:purple",
    "shader_all": "tab:gray",
    "temporal": "tab:olive",
    "matched": "tab:brown",
    "lattice": "tab:pink",
    "cubic": "black",  # the cubic reconstruction of a sparse configuration (its bilinear twin: label - " cubic")
    "sparse_taa": "gold",  # a sparse configuration with temporal gap filling (its twin: label - " taa")
}
PLOT_COST = "cpu_ms"  # the Pareto plots' x axis (wall time is in the tables; on a shared machine it is noisy)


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


def _recon_table(res: dict[str, Any], group: str = "cubic", name: str = "cubic") -> list[str]:
    """A sparse configuration's ``group`` variant (label + " " + ``name``: the cubic reconstruction, the
    temporal gap filling) against its bilinear twin, per region (box reference)."""
    rows = {r["label"]: r for r in res["rows"]}
    suffix = " " + name
    pairs = [
        (rows[r["label"].removesuffix(suffix)], r)
        for r in res["rows"]
        if r["group"] == group and r["label"].removesuffix(suffix) in rows
    ]
    if not pairs:
        return []
    names = res["regions"][:-1]  # all and the eccentricity rings
    lines = [
        "",
        f"## Reconstruction by region: bilinear -> {name} (FLIP vs box, lower is better; PSNR vs box dB)",
        "",
        f"| configuration | CPU {name} / bilinear | "
        + " | ".join(f"FLIP {n}" for n in names)
        + " | "
        + " | ".join(f"PSNR {n}" for n in names)
        + " |",
        "|---|" + "---:|" * (1 + 2 * len(names)),
    ]
    for b, c in pairs:
        eb, ec = b["errors"]["box"], c["errors"]["box"]
        flips = [f"{eb[n]['flip']:.4f} -> {ec[n]['flip']:.4f}" for n in names]
        psnrs = [f"{_num(eb[n]['psnr'], '.2f')} -> {_num(ec[n]['psnr'], '.2f')}" for n in names]
        cpu = _ratio(paired_ratio(c, b, "cpu_ms_rounds"))
        lines.append(f"| {b['label']} | {cpu} | " + " | ".join(flips + psnrs) + " |")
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
        if f"direct_{chroma}_meets" not in t:
            continue
        lines.append(
            f"- Direct full panel, chroma {chroma} ({what}): wall {_ratio(t[f'direct_{chroma}_time_ratio'])}, "
            f"CPU {_ratio(t[f'direct_{chroma}_cpu_ratio'])} of conventional (target <= {TARGET_DIRECT_TIME} "
            f"at the max), FLIP {t[f'direct_{chroma}_flip_minus_conventional']:+.4f} vs conventional "
            f"(target < 0): {yes[t[f'direct_{chroma}_meets']]}."
        )
    for group in ("adaptive", "foveated"):
        if f"{group}_meets" not in t:
            continue
        lines.append(
            f"- {t[f'{group}_label']}: {t[f'{group}_ray_ratio']:.3f}x conventional primary rays (target <= "
            f"{TARGET_SPARSE_RAYS}), wall {_ratio(t[f'{group}_time_ratio'])}, FLIP "
            f"{t[f'{group}_flip_minus_direct']:+.4f} vs direct resample (target <= +{TARGET_SPARSE_FLIP}): "
            f"{yes[t[f'{group}_meets']]}."
        )
    for label, v in t.get("matched", {}).items():
        lines.append(
            f"- {label}: {v['ray_ratio']:.3f}x conventional primary rays, CPU {_ratio(v['cpu_ratio'])} of "
            f"{t['baseline']}, FLIP {v['flip_box_minus_conventional']:+.4f} (box) / "
            f"{v['flip_exact_minus_conventional']:+.4f} (exact) against it."
        )
    if "generated_vs_all_features" in t:
        lines.append(
            f"- Scene-generated shader vs every feature compiled in: {_ratio(t['generated_vs_all_features'])} "
            "the frame time."
        )
    for label, v in t.get("temporal", {}).items():
        lines.append(
            f"- {label}: CPU {_ratio(v['cpu_ratio'])} of {t['baseline']}, FLIP "
            f"{v['flip_box_minus_conventional']:+.4f} (box) / {v['flip_exact_minus_conventional']:+.4f} (exact) "
            "against it."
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
        + _recon_table(res)
        + _recon_table(res, "sparse_taa", "taa")
        + _target_lines(res["targets"])
        + _pareto_lines(res["targets"])
    )
    lines += ["![error vs CPU frame time](pareto.png)", ""]
    if "motion" in res:
        from riftd.cli.bench.render_motion import motion_report

        lines += motion_report(res["motion"], res["targets"]["motion"])
        lines += ["", "![error vs CPU frame time, in motion](pareto-motion.png)", ""]
    return "\n".join(lines)


def spread(values: list[float]) -> dict[str, float] | None:
    """Median and min / max of repeated measurements (None if any is not finite)."""
    if not values or not all(math.isfinite(v) for v in values):
        return None
    return {"median": statistics.median(values), "min": min(values), "max": max(values), "n": len(values)}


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


def _against(r: dict[str, Any], conv: dict[str, Any]) -> dict[str, Any]:
    """Row ``r`` against conventional clamp d=1: paired CPU ratio and FLIP difference on each reference."""
    return {
        "cpu_ratio": paired_ratio(r, conv, "cpu_ms_rounds"),
        **{
            f"flip_{ref}_minus_conventional": r["errors"][ref]["all"]["flip"]
            - conv["errors"][ref]["all"]["flip"]
            for ref in ("box", "exact")
        },
    }


def targets(res: dict[str, Any]) -> dict[str, Any]:
    """The targets of a run (rows a ``--only`` run left out are skipped)."""
    from riftd.cli.bench.render_motion import motion_targets

    rows = {r["label"]: r for r in res["rows"]}
    conv = rows[BASELINE]
    out: dict[str, Any] = {"baseline": BASELINE}
    for chroma in ("off", "resample", "rgb"):
        d = rows.get(f"direct panel {chroma}")
        if d is None:
            continue
        ratio = paired_ratio(d, conv)
        cpu = paired_ratio(d, conv, "cpu_ms_rounds")
        out[f"direct_{chroma}_time_ratio"] = ratio
        out[f"direct_{chroma}_cpu_ratio"] = cpu
        out[f"direct_{chroma}_flip_minus_conventional"] = d["flip"] - conv["flip"]
        out[f"direct_{chroma}_meets"] = ratio["max"] <= TARGET_DIRECT_TIME and d["flip"] < conv["flip"]
    for group in ("adaptive", "foveated"):
        r = next(
            (x for x in res["rows"] if x["group"] == group and x["settings"]["chroma"] == "resample"), None
        )
        d = rows.get("direct panel resample")
        if r is None or d is None:
            continue
        ray_ratio = r["rays"]["primary"] / conv["rays"]["primary"]
        out[f"{group}_label"] = r["label"]
        out[f"{group}_ray_ratio"] = ray_ratio
        out[f"{group}_time_ratio"] = paired_ratio(r, conv)
        out[f"{group}_flip_minus_direct"] = r["flip"] - d["flip"]
        out[f"{group}_meets"] = (
            ray_ratio <= TARGET_SPARSE_RAYS and r["flip"] - d["flip"] <= TARGET_SPARSE_FLIP
        )
    if "direct panel off" in rows and "direct panel off, all features compiled" in rows:
        out["generated_vs_all_features"] = paired_ratio(
            rows["direct panel off"], rows["direct panel off, all features compiled"]
        )
    out["matched"] = {
        r["label"]: {"ray_ratio": r["rays"]["primary"] / conv["rays"]["primary"], **_against(r, conv)}
        for r in res["rows"]
        if r["group"] == "matched" or (r["group"] == "cubic" and r["settings"]["mode"] == "matched")
    }
    out["temporal"] = {
        r["label"]: _against(r, conv) for r in res["rows"] if r["group"] in ("temporal", "sparse_taa")
    }
    out["beaten"] = {ref: beaten_by(res, ref) for ref in REFS}
    out["beaten_cpu"] = {ref: beaten_by(res, ref, "cpu_ms") for ref in REFS}
    if "motion" in res:
        out["motion"] = motion_targets(res["motion"], BASELINE)
    return out
