"""``riftd bench render``'s moving-head sequence: temporal methods judged in motion.

A scripted head turn (``head_path``: yaw and pitch at constant rates from the identity, one pose per
display frame at 75 Hz, eyes +-IPD/2 along the head's x axis so they also translate) is rendered by
each configuration, interleaved frame by frame (frame k of every configuration, then frame k + 1).
After ``warmup`` unmeasured frames (a temporal history fills up), each of the next ``frames`` frames is
compared with the `box` reference rendered at that frame's pose: FLIP per frame (mean and worst), and
the flicker, the mean absolute frame-to-frame change of the signed error (image - reference, 8-bit
steps, inside the SDK FOV): a still image's aliasing that crawls as the head turns changes its error
every frame, a stable picture does not. CPU time per frame is process CPU time (llvmpipe's threads are
in-process), median [min-max] over the measured frames.
"""

from __future__ import annotations

import math
import statistics
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from riftd.core import quat

if TYPE_CHECKING:
    import moderngl

    from riftd.cli.bench.render import Progress
    from riftd.render.optics import Hmd
    from riftd.render.raycaster import Raycaster
    from riftd.render.scene import Scene

FPS = 75.0  # the DK2 panel (configs/hmd/dk2.toml [panel] refresh_hz)
YAW_DPS = 60.0  # a moderate head turn
PITCH_DPS = 15.0
#: The configurations rendered in motion (labels of riftd.cli.bench.render.configurations), where present.
MOTION_LABELS = (
    "conventional clamp d=0.75 rgb",
    "conventional clamp d=1 rgb",
    "direct panel resample",
    "direct panel resample taa",
    "direct panel off taa",
    "direct sdk-fov resample taa",
    "adaptive 30/45 resample",
    "adaptive 30/45 resample cubic",
    "adaptive 30/45 resample taa",
    "matched q=1 resample",
    "matched q=1 resample cubic",
    "matched q=1 resample taa",
    "matched q=4 resample",
)


def head_path(
    n: int, fps: float = FPS, yaw_dps: float = YAW_DPS, pitch_dps: float = PITCH_DPS
) -> NDArray[np.float64]:
    """Head orientations [n, 4] (w, x, y, z): yaw then pitch at constant rates from the identity."""
    t = np.arange(n) / fps
    q = quat.from_euler_yxz(np.radians(yaw_dps * t), np.radians(pitch_dps * t), np.zeros(n))
    return quat.normalize(q)


def measure_motion(
    ctx: moderngl.Context,
    hmd: Hmd,
    scene: Scene,
    rows: list[dict[str, Any]],
    masks: dict[str, NDArray[np.bool_]],
    warmup: int,
    frames: int,
    ref_spp: int,
    progress: Progress,
) -> dict[str, Any]:
    """The sequence for ``rows`` (configuration dicts); see the module docstring."""
    from riftd.render import metrics
    from riftd.render.raycaster import Raycaster
    from riftd.render.settings import RenderSettings

    poses = head_path(warmup + frames)
    ref_settings = RenderSettings(mode="full", chroma="rgb", spp=ref_spp)
    shared = Raycaster(ctx, hmd, scene, ref_settings)
    own: dict[str, Raycaster] = {}  # temporal configurations keep their history in their own renderer
    fov = masks["all"]
    per: dict[str, dict[str, Any]] = {
        r["label"]: {"flip": [], "flicker": [], "cpu": [], "_err": None} for r in rows
    }
    ref_ms: list[float] = []
    try:
        for r in rows:
            if r["settings"].get("temporal", "off") != "off":
                own[r["label"]] = Raycaster(ctx, hmd, scene, RenderSettings(**r["settings"]))
        for k, q in enumerate(poses):
            measured = k >= warmup
            progress.set_description(f"motion frame {k + 1}/{len(poses)}")
            ref = None
            if measured:
                shared.update_settings(ref_settings)
                t0 = time.perf_counter()
                shared.render(q)
                ref = shared.read_image()
                ref_ms.append((time.perf_counter() - t0) * 1e3)
            for r in rows:
                rc = own.get(r["label"])
                if rc is None:
                    rc = shared
                    rc.update_settings(RenderSettings(**r["settings"]))
                c0 = time.process_time()
                rc.render(q)
                cpu = (time.process_time() - c0) * 1e3
                if ref is None:
                    continue
                img = rc.read_image()
                p = per[r["label"]]
                p["cpu"].append(cpu)
                p["flip"].append(metrics.flip(ref, img, mask=fov))
                err = img.astype(np.float32) - ref.astype(np.float32)
                if p["_err"] is not None:
                    p["flicker"].append(float(np.abs(err - p["_err"])[fov].mean()))
                p["_err"] = err
            progress.update(1)
    finally:
        shared.release()
        for rc in own.values():
            rc.release()
    out = [_summary(r, per[r["label"]]) for r in rows]
    return {
        "fps": FPS,
        "yaw_dps": YAW_DPS,
        "pitch_dps": PITCH_DPS,
        "warmup": warmup,
        "frames": frames,
        "reference_ms": _spread(ref_ms) if ref_ms else None,
        "rows": out,
    }


def _summary(row: dict[str, Any], p: dict[str, Any]) -> dict[str, Any]:
    """One configuration's sequence: FLIP per frame, mean, worst, flicker, CPU ms per frame."""
    return {
        "label": row["label"],
        "group": row["group"],
        "settings": row["settings"],
        "flip_frames": [round(v, 5) for v in p["flip"]],
        "flip_mean": statistics.fmean(p["flip"]),
        "flip_worst": max(p["flip"]),
        "flicker": statistics.fmean(p["flicker"]) if p["flicker"] else math.nan,
        "cpu_ms_frames": [round(v, 2) for v in p["cpu"]],
        "cpu_ms": _spread(p["cpu"]),
    }


def _spread(v: list[float]) -> dict[str, float]:
    return {"median": statistics.median(v), "min": min(v), "max": max(v), "n": len(v)}


def motion_targets(motion: dict[str, Any], baseline: str) -> dict[str, Any]:
    """Which direct configurations beat ``baseline`` in motion: lower mean and worst-frame FLIP, no more
    flicker, and no more CPU time at the spread's worse end (slowest frame <= the baseline's fastest)."""
    rows = {r["label"]: r for r in motion["rows"]}
    if baseline not in rows:
        return {"baseline": baseline, "beaten_by": []}
    b = rows[baseline]
    wins = [
        r["label"]
        for r in motion["rows"]
        if not r["group"].startswith("conventional")
        and r["flip_mean"] < b["flip_mean"]
        and r["flip_worst"] < b["flip_worst"]
        and r["flicker"] <= b["flicker"]
        and r["cpu_ms"]["max"] <= b["cpu_ms"]["min"]
    ]
    return {"baseline": baseline, "beaten_by": wins}


def motion_report(motion: dict[str, Any], targets: dict[str, Any]) -> list[str]:
    """The sequence's table and its verdict (Markdown lines)."""
    lines = [
        "",
        f"## In motion: {motion['frames']} frames after {motion['warmup']} warm-up frames, yaw "
        f"{motion['yaw_dps']:g} deg/s and pitch {motion['pitch_dps']:g} deg/s at {motion['fps']:g} Hz",
        "",
        "FLIP against the `box` reference at each frame's pose; flicker = mean |change of the signed error| "
        "from frame to frame, 8-bit steps; CPU ms per frame, median [min-max] over the measured frames.",
        "",
        "| configuration | CPU ms | FLIP mean | FLIP worst frame | flicker |",
        "|---|---:|---:|---:|---:|",
    ]
    for r in motion["rows"]:
        c = r["cpu_ms"]
        lines.append(
            f"| {r['label']} | {c['median']:.0f} [{c['min']:.0f}-{c['max']:.0f}] | {r['flip_mean']:.4f} | "
            f"{r['flip_worst']:.4f} | {r['flicker']:.3f} |"
        )
    who = ", ".join(targets["beaten_by"]) or "**none**"
    lines += [
        "",
        f"Beating {targets['baseline']} in motion (lower mean and worst FLIP, no more flicker, slowest frame "
        f"no slower than its fastest): {who}.",
    ]
    return lines


def plot_motion(motion: dict[str, Any], path: Path) -> None:
    """Mean FLIP (bars: best to worst frame) against CPU ms per frame, one point per configuration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5.5))
    for r in motion["rows"]:
        conv = r["group"].startswith("conventional")
        c = r["cpu_ms"]
        lo = r["flip_mean"] - min(r["flip_frames"])
        hi = r["flip_worst"] - r["flip_mean"]
        ax.errorbar(
            [c["median"]],
            [r["flip_mean"]],
            xerr=[[c["median"] - c["min"]], [c["max"] - c["median"]]],
            yerr=[[lo], [hi]],
            fmt="o" if conv else "s",
            c="tab:red" if conv else ("tab:green" if "taa" in r["label"] else "tab:blue"),
            capsize=2,
            ms=5,
        )
        ax.annotate(
            f"{r['label']} (flicker {r['flicker']:.2f})",
            (c["median"], r["flip_mean"]),
            fontsize=6,
            xytext=(4, 3),
            textcoords="offset points",
        )
    ax.set_xlabel("CPU ms per frame (median, bars: min-max)")
    ax.set_ylabel("FLIP vs box reference, mean over frames (bars: best-worst frame)")
    ax.set_title(
        f"In motion ({motion['yaw_dps']:g} deg/s yaw), {motion['frames']} measured frames", fontsize=9
    )
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
