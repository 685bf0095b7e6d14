"""``riftd bench fusion``'s report: the summary, fusion.md (one section per part of the bench that ran) and
the plots."""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from riftd.cli.bench.fusion_accuracy import SAT_BROAD_RANGE_G
from riftd.cli.bench.fusion_estimators import progress
from riftd.cli.bench.fusion_prediction import PRED_METHODS
from riftd.tracking import DEFAULT_MODE
from riftd.tracking import evaluation as ev


def _mean_over(
    broad: dict[str, Any], est: str, key: str, trials: tuple[str, ...] | None = None
) -> float | None:
    vals = [broad[t][est][key] for t in broad if (trials is None or t in trials) and est in broad[t]]
    return float(np.mean(vals)) if vals else None


def _fmt(x: float | None, nd: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "NaN"
    return f"{x:.{nd}f}"


def summarize(results: dict[str, Any]) -> dict[str, Any]:
    broad = results.get("broad") or {}
    summary: dict[str, Any] = {}
    if broad:
        names = list(next(iter(broad.values())).keys())
        for e in names:
            summary[e] = {
                "mean_total": _mean_over(broad, e, "total"),
                "mean_heading": _mean_over(broad, e, "heading"),
                "mean_inclination": _mean_over(broad, e, "inclination"),
                "mean_total_disturbed": _mean_over(broad, e, "total", ev.DISTURBED),
                "cpu_us_per_sample": _mean_over(broad, e, "cpu_us_per_sample"),
            }
        d6 = summary.get("riftd 6D", {}).get("mean_total_disturbed")
        d9 = summary.get("riftd 9D", {}).get("mean_total_disturbed")
        if d6 is not None and d9 is not None:
            summary["measured_default_mode"] = "6d" if d6 <= d9 else "9d"
            summary["configured_default_mode"] = DEFAULT_MODE
    return summary


def _table(header: list[str], rows: Iterable[list[str]]) -> list[str]:
    """Lines of a markdown table: the header cells, then one list of cells per row."""
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


def _broad_md(results: dict[str, Any]) -> list[str]:
    """BROAD accuracy per trial, means, the measured default mode."""
    lines: list[str] = []
    broad = results.get("broad") or {}
    summ = results.get("summary") or {}
    if broad:
        trials = list(broad)
        names = list(broad[trials[0]])
        lines.append("## BROAD accuracy (total RMSE °, heading/inclination in brackets; movement phase)\n")
        lines.append(f"Data: {ev.BROAD_ATTRIBUTION}. 6D rows: constant heading offset removed.\n")
        header = [
            "estimator",
            *(t[:2] + " " + t[3:].split("_")[0] for t in trials),
            "mean",
            "mean disturbed (30, 32)",
            "CPU µs/sample",
        ]
        rows = []
        for e in names:
            s = summ[e]
            rows.append(
                [
                    e,
                    *(
                        f"{_fmt(broad[t][e]['total'])} ({_fmt(broad[t][e]['heading'])}/{_fmt(broad[t][e]['inclination'])})"
                        for t in trials
                    ),
                    f"**{_fmt(s['mean_total'])}** ({_fmt(s['mean_heading'])}/{_fmt(s['mean_inclination'])})",
                    _fmt(s["mean_total_disturbed"]),
                    _fmt(s["cpu_us_per_sample"]),
                ]
            )
        lines += _table(header, rows)
        if "measured_default_mode" in summ:
            lines.append(
                f"\nLower error on the disturbed trials: **{summ['measured_default_mode']}** "
                f"(configured default: {summ['configured_default_mode']}).\n"
            )
    return lines


def _synthetic_md(results: dict[str, Any]) -> list[str]:
    """Synthetic head motion with exact truth."""
    lines: list[str] = []
    syn = results.get("synthetic")
    if syn:
        lines.append("## Synthetic 1 kHz head motion, exact truth (RMSE °, after 3 s)\n")
        lines += _table(
            ["estimator", "total", "heading", "inclination", "CPU µs/sample"],
            (
                [
                    e,
                    _fmt(r["total"], 3),
                    _fmt(r["heading"], 3),
                    _fmt(r["inclination"], 3),
                    _fmt(r["cpu_us_per_sample"]),
                ]
                for e, r in syn.items()
            ),
        )
        lines.append("")
    return lines


def _prediction_md(results: dict[str, Any]) -> list[str]:
    """Prediction error against horizon."""
    lines: list[str] = []
    pred = results.get("prediction")
    if pred:
        lines.append("## Prediction error against horizon (mean °)\n")
        for label, tab in (
            ("BROAD mean of trials (285.7 Hz)", pred.get("broad_mean")),
            ("synthetic 1 kHz head motion", pred.get("synthetic")),
        ):
            if not tab:
                continue
            lines.append(f"{label}:\n")
            hs = tab["horizon_ms"]
            pick = [k for k, h in enumerate(hs) if k % max(1, len(hs) // 8) == 0 or k == len(hs) - 1]
            lines += _table(
                ["horizon ms", *PRED_METHODS],
                ([f"{hs[k]:.1f}", *(_fmt(tab[m][k], 2) for m in PRED_METHODS)] for k in pick),
            )
            lines.append("")
    return lines


def _capture_md(results: dict[str, Any]) -> list[str]:
    """BROAD replayed as a DK2 capture."""
    lines: list[str] = []
    capr = results.get("broad_capture")
    if capr:
        lines.append(
            "## BROAD motion replayed as a 1 kHz DK2 capture (decoder + stream + replay + tracker)\n"
        )
        lines.append(
            "Heading after removing the constant offset (both modes); target: inclination < 1.5°, heading < 5°.\n"
        )
        lines += _table(
            ["trial", "6D incl", "6D heading", "9D incl", "9D heading"],
            (
                [t, *(_fmt(r[mode][k]) for mode in ("6d", "9d") for k in ("inclination", "heading"))]
                for t, r in capr.items()
            ),
        )
        lines.append("")
    return lines


def _extreme_md(results: dict[str, Any]) -> list[str]:
    """The extreme cases."""
    lines: list[str] = []
    ext = results.get("extreme")
    if ext:
        names = list(next(iter(ext.values())).keys())
        lines.append(
            "## Extreme cases (total error ° at +0.1/+1/+10 s after the event; survived = finite and "
            "inclination < 5° within 1 s; recovery s)\n"
        )
        rows = []
        for case, row in ext.items():
            cells = [case]
            for e in names:
                r = row[e]
                tot = "/".join(_fmt(r[f"total_{lag}s"], 1) for lag in ("0.1", "1", "9.9"))
                verdict = "ok" if r["survived"] else "**FAIL**"
                rec = _fmt(r["recovery_s"], 2) if r["recovery_s"] is not None else "never"
                cells.append(f"{verdict} {tot} (rec {rec})")
            rows.append(cells)
        lines += _table(["case", *names], rows)
        lines.append("")
    return lines


def _saturation_md(results: dict[str, Any]) -> list[str]:
    """Accelerometer saturation."""
    lines: list[str] = []
    sat = results.get("saturation")
    if sat:
        syn = sat["synthetic"]
        lines.append(
            f"## Accelerometer saturation (inclination RMSE °, clipped / unclipped)\n\n"
            f"Synthetic jerky fast translation ({syn['samples'] / 1000:.0f} s, peaks near 10 g, exact truth) "
            f"clipped at ±{syn['range_g']} g: {syn['clipped_samples']} samples have an axis at the limit. "
            f"BROAD trials clipped at ±{sat.get('broad_range_g', SAT_BROAD_RANGE_G)} g (movement phase).\n"
        )
        names = list(syn["rows"])
        broad_s = sat.get("broad") or {}
        header = ["estimator", f"synthetic ±{syn['range_g']} g"]
        header += [f"BROAD {t[:2]} ({broad_s[t]['clipped_samples']} clipped)" for t in broad_s]
        rows = []
        for e in names:
            cells = [e, f"{_fmt(syn['rows'][e]['clipped'])} / {_fmt(syn['rows'][e]['unclipped'])}"]
            cells += [
                f"{_fmt(broad_s[t][e]['clipped'])} / {_fmt(broad_s[t][e]['unclipped'])}" for t in broad_s
            ]
            rows.append(cells)
        lines += _table(header, rows)
        lines.append("")
    return lines


def _throughput_md(results: dict[str, Any]) -> list[str]:
    """Replay-path throughput."""
    lines: list[str] = []
    thr = results.get("throughput")
    if thr:
        lines.append("## Replay-path throughput (synthetic DK2 capture, ReplaySource speed 0)\n")
        keys = (
            "decode_plus_fusion_samples_per_s",
            "fusion_only_samples_per_s",
            "with_trace_csv_samples_per_s",
        )
        lines += _table(
            ["mode", "decode+fusion samples/s", "fusion only", "with CSV trace"],
            ([mode, *(f"{r[k]:,.0f}" for k in keys)] for mode, r in thr.items()),
        )
    return lines


def markdown(results: dict[str, Any]) -> str:
    lines = [f"# riftd bench fusion\n\nMachine: {results['machine']}\n"]
    for section in (
        _broad_md,
        _synthetic_md,
        _prediction_md,
        _capture_md,
        _extreme_md,
        _saturation_md,
        _throughput_md,
    ):
        lines += section(results)
    return "\n".join(lines) + "\n"


def plots(results: dict[str, Any], out: Path) -> list[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        progress("matplotlib not installed: plots skipped (pip install 'riftd[bench]')")
        return []
    written = []
    summ = results.get("summary") or {}
    pts = [(e, s["cpu_us_per_sample"], s["mean_total"]) for e, s in summ.items() if isinstance(s, dict)]
    if pts:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for e, cpu, err in pts:
            if cpu and err is not None and math.isfinite(err):
                ax.scatter(cpu, err, s=40)
                ax.annotate(e, (cpu, err), textcoords="offset points", xytext=(5, 4), fontsize=8)
        ax.set_xscale("log")
        ax.set_xlabel("CPU time per sample (µs, log)")
        ax.set_ylabel("mean total RMSE on 4 BROAD trials (°)")
        ax.set_title("Orientation error against run time")
        ax.axhline(3.35, ls=":", c="grey", lw=1)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        p = out / "accuracy_vs_cpu.png"
        fig.savefig(p, dpi=120)
        plt.close(fig)
        written.append(str(p))
    pred = results.get("prediction")
    if pred:
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
        for ax, (label, tab) in zip(
            axes,
            (
                ("BROAD (mean of 4 trials, 285.7 Hz)", pred.get("broad_mean")),
                ("synthetic head motion (1 kHz)", pred.get("synthetic")),
            ),
            strict=True,
        ):
            if not tab:
                continue
            for m in PRED_METHODS:
                ax.plot(tab["horizon_ms"], tab[m], label=m)
            ax.set_xlabel("prediction horizon (ms)")
            ax.set_ylabel("mean angular error (°)")
            ax.set_title(label)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        fig.tight_layout()
        p = out / "prediction_vs_horizon.png"
        fig.savefig(p, dpi=120)
        plt.close(fig)
        written.append(str(p))
    return written
