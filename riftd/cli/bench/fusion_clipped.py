"""``riftd bench fusion --only clipped``: real fast translation through a clipped accelerometer, as a DK2
reports it.

Each fast-translation trial of BROAD found in the folder (trial 15 here; trials 16 and 18, fast translation
B with and without breaks, are picked up where present) is written as a 1 kHz DK2 capture with the
accelerometer clipped at 2, 2.5, 3 and 4 g before it is quantised to the report's 1e-4 m/s^2 (the ADC
saturates first), and once unclipped. At 2 and 4 g (DK2 ranges, docs/dk2-protocol.md §3.4) the capture's
Range report says so; 2.5 and 3 g stand for a sensor clipping there and the tracker is given the level.
The capture is decoded by ReplaySource; riftd's strategies, VQF and the peers then run on the decoded
samples (one batch: the tests hold the batch and per-sample paths to the same result). Scored with
BROAD's inclination RMSE over the movement phase.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from riftd.cli.bench.fusion_estimators import (
    F64,
    Estimator,
    EstimatorFn,
    estimator_inputs,
    estimators,
    progress,
    vqf_direct,
)
from riftd.cli.bench.fusion_replay import broad_to_capture
from riftd.core import quat
from riftd.core.device_info import DeviceInfo
from riftd.core.sensor import SAMPLE_DTYPE, STANDARD_GRAVITY
from riftd.tracking import Tracker, TrackerParams, saturation
from riftd.tracking import evaluation as ev
from riftd.tracking.params import BoolArray, SampleArray

#: Development trial first; the two unseen ones (not in the shared folder) run where someone provides them.
CLIP_TRIALS = (
    "15_undisturbed_fast_translation_A",
    "16_undisturbed_fast_translation_B",
    "18_undisturbed_fast_translation_with_breaks_B",
)
CLIP_LEVELS_G = (2.0, 2.5, 3.0, 4.0)
#: The gate candidate: the accelerometer withheld this long on either side of each clipped run (the
#: balancing deceleration of the stroke is unclipped and biases the low-pass as much as the clip).
GATE_S = 0.2
#: Error-over-time series are kept as means over windows of this many samples (0.1 s at 1 kHz).
SERIES_STEP = 100

#: riftd's strategies: (name, mode, rebuild short peaks, fill the impulse).
_RIFTD = (
    ("riftd 6D", "6d", True, True),
    ("riftd 9D", "9d", True, True),
    ("riftd 6D, short-peak rebuild only", "6d", True, False),
    ("riftd 6D, impulse fill only", "6d", False, True),
    ("riftd 6D, neither", "6d", False, False),
)


def _decode(cap: Path) -> tuple[SampleArray, DeviceInfo]:
    """Every sample of a capture, decoded by ReplaySource, and the device its feature reports describe."""
    from riftd.drivers.dk2.replay import ReplaySource
    from riftd.tracking.trace import batches_from

    src = ReplaySource(cap, speed=0)
    src.open()
    try:
        parts = [b.samples for b in batches_from(src)]
        device = src.device
    finally:
        src.close()
    return (np.concatenate(parts) if parts else np.zeros(0, SAMPLE_DTYPE)), device


def vqf_gated(range_ms2: float) -> EstimatorFn:
    """Plain VQF with the accelerometer withheld over each clipped run and ``GATE_S`` either side."""

    def run(gyr: F64, acc: F64, mag: F64, t: F64, rate_hz: float) -> F64:
        from scipy.ndimage import binary_dilation

        a = np.array(acc, dtype=float)
        clip = saturation.clipped_axes(a, range_ms2).any(axis=1)
        k = round(GATE_S * rate_hz)
        a[binary_dilation(clip, np.ones(2 * k + 1, bool)) if clip.any() else clip] = 0.0
        return vqf_direct("6d")(gyr, a, mag, t, rate_hz)

    return run


def _incl_series(q_sensor: F64, q_ref: F64, movement: BoolArray) -> list[float | None]:
    """Inclination error (°) per ``SERIES_STEP`` window, movement phase with truth only (None elsewhere)."""
    e = quat.normalize(quat.mul(q_sensor, quat.conj(q_ref)))
    with np.errstate(invalid="ignore"):
        inc = np.degrees(2.0 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + e[:, 3] ** 2), 0.0, 1.0)))
    inc[~(movement & np.all(np.isfinite(q_ref), axis=1))] = np.nan
    out: list[float | None] = []
    for i in range(0, len(inc) - SERIES_STEP + 1, SERIES_STEP):
        w = inc[i : i + SERIES_STEP]
        out.append(float(np.nanmean(w)) if np.any(np.isfinite(w)) else None)
    return out


def _one_capture(
    samples: SampleArray,
    device: DeviceInfo,
    truth: dict[str, F64],
    level_ms2: float | None,
    peers: list[Estimator],
) -> dict[str, Any]:
    idx = np.clip(np.rint(samples["t_device_s"] * 1000).astype(int), 0, len(truth["t"]) - 1)
    q_ref, mv = truth["q_ref"][idx], truth["movement"][idx].astype(bool)
    # unclipped: a sensor at the widest DK2 ramp (±16 g), so nothing reads as clipped
    rng = 16 * STANDARD_GRAVITY if level_ms2 is None else level_ms2
    res: dict[str, Any] = {"rows": {}, "series": {}}
    if level_ms2 is not None:
        res["clipped_samples"] = int(
            np.count_nonzero(saturation.clipped_axes(samples["accel"], level_ms2).any(1))
        )
    for name, mode, rebuild, fill in _RIFTD:
        if level_ms2 is None and name != "riftd 6D":
            continue
        p = TrackerParams(accel_range_ms2=rng, rebuild_clipped_accel=rebuild, fill_clipped_impulse=fill)
        trk = Tracker(mode, device=device, params=p)
        q = trk.process(samples)
        q_s = ev.enu_sensor_from_world_head(q)
        err = ev.broad_errors(q_s, q_ref, mv, remove_heading=True)
        c = trk.counters
        res["rows"][name] = {
            "inclination": err["inclination"],
            "refeed_delay_max_ms": c["refeed_delay_max_ms"],
            "refeed_correction_max_mdeg": c["refeed_correction_max_mdeg"],
            "accel_impulse_blocks": c["accel_impulse_blocks"],
        }
        if name in ("riftd 6D", "riftd 6D, short-peak rebuild only"):
            res["series"][name] = _incl_series(q_s, q_ref, mv)
    gyr, acc, mag, t = estimator_inputs(samples)
    others = [Estimator("vqf 6D (direct)", vqf_direct("6d"), True), *peers]
    if level_ms2 is not None:
        others.insert(1, Estimator("vqf 6D, clipped events gated", vqf_gated(level_ms2), True))
    for est in others:
        with np.errstate(all="ignore"):
            q_enu = est.run(gyr.copy(), acc.copy(), mag.copy(), t.copy(), 1000.0)
        q_s = quat.mul(q_enu, ev.Q_HEAD_FROM_SENSOR)
        res["rows"][est.name] = {"inclination": ev.broad_errors(q_s, q_ref, mv, True)["inclination"]}
        if est.name == "vqf 6D (direct)":
            res["series"][est.name] = _incl_series(q_s, q_ref, mv)
    return res


def bench_clipped(broad_dir: Path, with_peers: bool, max_samples: int | None) -> dict[str, Any]:
    """Each fast-translation trial present, unclipped and clipped at each of ``CLIP_LEVELS_G``."""
    peers = [e for e in estimators(with_peers) if not e.name.startswith(("riftd", "vqf"))]
    res: dict[str, Any] = {"levels_g": list(CLIP_LEVELS_G), "series_step_s": SERIES_STEP / 1000.0}
    with tempfile.TemporaryDirectory() as d:
        for name in CLIP_TRIALS:
            path = broad_dir / f"{name}.hdf5"
            if not path.exists():
                continue
            trial = ev.load_broad(path)
            if max_samples:
                trial = trial.head(max_samples)
            res[name] = {}
            for level in (None, *CLIP_LEVELS_G):
                cap = Path(d) / f"{name}_{level}.pcapng"
                truth = broad_to_capture(trial, cap, clip_g=level)
                samples, device = _decode(cap)
                key = "unclipped" if level is None else f"{level:g}g"
                lim = None if level is None else level * STANDARD_GRAVITY
                res[name][key] = r = _one_capture(samples, device, truth, lim, peers)
                rows = r["rows"]
                progress(
                    f"clipped {name[:2]} {key}: riftd 6D {rows['riftd 6D']['inclination']:.2f}°, "
                    f"vqf {rows['vqf 6D (direct)']['inclination']:.2f}°"
                    + (f" ({r['clipped_samples']} clipped)" if level is not None else "")
                )
    return res


def plot_clipped(results: dict[str, Any], out: Path) -> list[str]:
    """Inclination error over time on each trial's clipped captures: riftd, its short-peak rebuild alone,
    and VQF. Returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    clipped = results.get("clipped") or {}
    written = []
    for name in CLIP_TRIALS:
        trial = clipped.get(name)
        if not trial:
            continue
        levels = [k for k in trial if k != "unclipped"]
        fig, axes = plt.subplots(len(levels), 1, figsize=(10, 2.2 * len(levels)), sharex=True, squeeze=False)
        step = float(clipped["series_step_s"])
        for ax, key in zip(axes[:, 0], levels, strict=True):
            for est, series in trial[key]["series"].items():
                y = np.array([np.nan if v is None else v for v in series])
                rmse = trial[key]["rows"][est]["inclination"]
                ax.plot(np.arange(len(y)) * step, y, lw=0.8, label=f"{est} ({rmse:.2f}° RMSE)")
            ax.set_ylabel("incl. error (°)")
            ax.set_title(
                f"BROAD {name[:2]} as a 1 kHz DK2 capture, accelerometer clipped at ±{key}", fontsize=9
            )
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper left")
        axes[-1, 0].set_xlabel("time (s)")
        fig.tight_layout()
        p = out / f"clipped_error_vs_time_{name[:2]}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        written.append(str(p))
    return written


def clipped_md(results: dict[str, Any]) -> list[str]:
    """The clipped section of fusion.md: inclination RMSE (°) by trial and clip level."""
    clipped = results.get("clipped")
    if not clipped:
        return []
    lines = ["## Fast translation through a clipped accelerometer (1 kHz DK2 capture, inclination RMSE °)\n"]
    for name in CLIP_TRIALS:
        trial = clipped.get(name)
        if not trial:
            continue
        keys = [k for k in trial if k != "unclipped"]
        ests = list(trial[keys[0]]["rows"]) if keys else []
        lines.append(
            f"BROAD {name}; clipped samples: "
            + ", ".join(f"{k}: {trial[k]['clipped_samples']}" for k in keys)
        )
        lines.append("")
        lines.append("| estimator | unclipped | " + " | ".join(f"±{k}" for k in keys) + " |")
        lines.append("|---|---|" + "---|" * len(keys))
        for est in ests:
            unc = trial["unclipped"]["rows"].get(est, {}).get("inclination")
            cells = ["" if unc is None else f"{unc:.2f}"]
            cells += [f"{trial[k]['rows'][est]['inclination']:.2f}" for k in keys]
            lines.append(f"| {est} | " + " | ".join(cells) + " |")
        lines.append("")
        for k in keys:
            r = trial[k]["rows"]["riftd 6D"]
            lines.append(
                f"- riftd 6D at ±{k}: longest re-feed look-back {r['refeed_delay_max_ms']} ms, largest "
                f"correction {r['refeed_correction_max_mdeg'] / 1000:.2f}°, {r['accel_impulse_blocks']} blocks filled"
            )
        lines.append("")
    return lines
