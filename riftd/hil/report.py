"""RUN_DIR/report.json, report.md and (with matplotlib, the bench extra) plots, from ``analysis.analyse``."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from riftd.hil.analysis import analyse


def _f(v: Any, fmt: str = ".2f") -> str:
    return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def _json_safe(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_safe(x) for x in v]
    return v


def summary_lines(rep: dict[str, Any]) -> list[str]:
    m = rep["mounting"]
    lm = rep["latency_ms"]
    lines = [
        f"mounting rotation: rpy {_rpy(m['rpy_deg'])} deg, quat {_quat(m['quat'])}",
        f"orientation error after the fit: RMSE {_f(rep['orientation_rmse_deg'], '.3f')} deg, "
        f"max {_f(rep['orientation_max_deg'], '.3f')} deg",
        f"lag rig -> tracking: {_f(rep['lag_ms'])} ms; drift at rest {_f(rep['drift_deg_per_min'], '.3f')} deg/min",
    ]
    pd, fid = lm["photodiode"], lm["frameid"]
    if lm.get("photodiode_refused"):
        lines.append(lm["photodiode_refused"])
    if lm.get("frames"):
        lines.append(
            f"motion-to-photon over {lm['frames']} flashes: photodiode p50/p95/p99 {_f(pd['p50'])}/{_f(pd['p95'])}/"
            f"{_f(pd['p99'])} ms, FrameID (first vsync) {_f(fid['p50'])}/{_f(fid['p95'])}/{_f(fid['p99'])} ms, "
            f"difference p50 {_f(lm['photodiode_minus_frameid']['p50'])} ms"
            + (
                f" (scan-out reaches the patch {_f(lm['scan_to_patch_ms'])} ms after vsync)"
                if lm.get("scan_to_patch_ms") is not None
                else ""
            )
        )
    fol = rep.get("following")
    if fol is not None:
        share = fol["performed_share"]
        lines.append(
            f"rig following: {_f(None if share is None else 100 * share, '.1f')} % of {fol['commanded_deg']:.0f} deg "
            f"commanded travel performed; schedule slip max {_f(fol['slip_s']['max'])} s, at the end "
            f"{_f(fol['slip_s']['end'])} s; following error peak {_f(fol['error_deg']['peak'])} deg, "
            f"RMS {_f(fol['error_deg']['rms'])} deg"
        )
    rig = rep["rig"]
    lines.append(
        f"rig {rig['dialect']}: {rig['moves']} moves, {rig['errors']} errors, {rig['status_reports']} positions"
        + (f", {rig['discarded_lines']} over-long lines discarded" if rig.get("discarded_lines") else "")
    )
    return lines


def _rpy(v: Any) -> str:
    return "n/a" if v is None else "(" + ", ".join(f"{x:.3f}" for x in v) + ")"


def _quat(v: Any) -> str:
    return "n/a" if v is None else "[" + ", ".join(f"{x:.5f}" for x in v) + "]"


def write_report(run_dir: Path, plots: bool = True) -> dict[str, Any]:
    """report.json and report.md; with ``plots`` (and matplotlib) the plots too, which take longer
    than the analysis."""
    rep = analyse(run_dir)
    samples = rep.pop("_latency_samples", [])
    series = rep.pop("_series", None)
    fol_series = rep.pop("_following_series", None)
    (run_dir / "report.json").write_text(json.dumps(_json_safe(rep), indent=1))
    md = [f"# HIL report: {rep.get('profile')}", "", f"Outcome: {rep['outcome'].get('reason')}", ""]
    md += [f"- {line}" for line in summary_lines(rep)]
    if rep.get("simulation"):
        s = rep["simulation"]
        md += [
            "",
            f"Simulated headset: mount rpy {s.get('mount_rpy_deg')} deg, delay {s.get('delay_ms')} ms, "
            f"probe delay {s.get('probe_delay_ms')} ms.",
        ]
    md += ["", "| step | kind | s | RMSE deg | max deg | drift deg/min |", "|---|---|---|---|---|---|"]
    for seg in rep["segments"]:
        md.append(
            f"| {seg['index']} {seg['name']} | {seg['kind']} | {seg['seconds']:.1f} | {_f(seg['rmse_deg'], '.3f')} | "
            f"{_f(seg['max_deg'], '.3f')} | {_f(seg.get('drift_deg_per_min'), '.3f')} |"
        )
    md += _following_table(rep.get("following"))
    if rep["notes"]:
        md += ["", "Notes:"] + [f"- {n}" for n in rep["notes"]]
    if plots:
        written = _plots(run_dir, samples, series, rep["segments"])
        if fol_series is not None and _following_plot(run_dir, fol_series):
            written.append("following.png")
        if written:
            md += [""] + [f"![{p}]({p})" for p in written]
    (run_dir / "report.md").write_text("\n".join(md) + "\n")
    return rep


def _following_table(fol: dict[str, Any] | None) -> list[str]:
    if not fol or not fol["steps"]:
        return []
    md = [
        "",
        'Rig following (docs/hil.md, "The rig\'s following error"):',
        "",
        "| step | legs | commanded deg | slip at end s | slip max s | error peak deg | error RMS deg |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in fol["steps"]:
        md.append(
            f"| {row['index']} {row['name']} | {row['legs']} | {row['commanded_deg']:.1f} | {_f(row['slip_end_s'])} | "
            f"{_f(row['slip_max_s'])} | {_f(row['error_peak_deg'])} | {_f(row['error_rms_deg'])} |"
        )
    return md


def _following_plot(run_dir: Path, series: dict[str, Any]) -> bool:
    """following.png: commanded and reported position per axis over time (needs matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, axes = plt.subplots(3, 1, figsize=(8, 6), sharex=True)
    for i, (ax, label) in enumerate(zip(axes, ("yaw", "pitch", "roll"), strict=True)):
        ax.plot(series["t"], series["cmd"][:, i], lw=0.8, color="0.5", label="commanded")
        ax.plot(series["t"], series["rig"][:, i], lw=0.8, color="C0", label="reported")
        ax.set_ylabel(f"{label} (deg)")
    axes[0].legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("time from the first move (s)")
    fig.tight_layout()
    fig.savefig(run_dir / "following.png", dpi=100)
    plt.close(fig)
    return True


def _plots(
    run_dir: Path,
    samples: list[dict[str, Any]],
    series: dict[str, Any] | None,
    segments: list[dict[str, Any]],
) -> list[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []  # plots need the bench extra; the numbers do not
    names = []
    if series is not None:
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 4.5), sharex=True)
        for i, label in enumerate(("yaw", "pitch", "roll")):
            ax1.plot(series["t"], series["ypr"][:, i], lw=0.8, label=label)
        ax1.set_ylabel("rig (deg)")
        ax1.legend(loc="upper right", fontsize=7)
        ax2.plot(series["t"], series["err"], lw=0.8, color="k")
        ax2.set_ylabel("error after fit (deg)")
        ax2.set_xlabel("time (s)")
        for seg in segments:
            for ax in (ax1, ax2):
                ax.axvline(seg.get("t_start_s", 0.0), color="0.85", lw=0.5)
        fig.tight_layout()
        fig.savefig(run_dir / "orientation-error.png", dpi=100)
        plt.close(fig)
        names.append("orientation-error.png")
    pd = [s["photodiode_ms"] for s in samples if math.isfinite(s["photodiode_ms"])]
    fid = [s["frameid_ms"] for s in samples if math.isfinite(s["frameid_ms"])]
    if not pd and not fid:
        return names
    fig, ax = plt.subplots(figsize=(6, 3.2))
    if pd:
        ax.hist(pd, bins=30, alpha=0.7, label="photodiode")
    if fid:
        ax.hist(fid, bins=30, alpha=0.7, label="FrameID (first vsync)")
    ax.set_xlabel("motion-to-photon latency (ms)")
    ax.set_ylabel("flashes")
    ax.legend()
    fig.tight_layout()
    fig.savefig(run_dir / "latency-histogram.png", dpi=100)
    plt.close(fig)
    return [*names, "latency-histogram.png"]
