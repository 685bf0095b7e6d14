"""``riftd bench fusion``'s accuracy sections: BROAD (BROAD's metric, movement phase), synthetic head motion
with exact truth, the extreme cases, and accelerometer saturation."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from riftd.cli.bench.fusion_estimators import (
    F64,
    Estimator,
    broad_inputs,
    estimator_inputs,
    progress,
    saturation_estimators,
    timed,
)
from riftd.core import quat
from riftd.core.sensor import STANDARD_GRAVITY
from riftd.sim import motion as sy
from riftd.tracking import evaluation as ev
from riftd.tracking import frames, saturation

SAT_SYNTH_RANGE_G = 4  # the DK2's power-on Range
SAT_BROAD_RANGE_G = 2  # the MPU-6500's lowest range: BROAD's hand-held trials peak near 3 g


def _deg(x: float | None) -> str:
    return "NaN" if x is None or not np.isfinite(x) else f"{x:.2f}"


def bench_broad(broad_dir: Path, ests: list[Estimator], max_samples: int | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in ev.BROAD_TRIALS:
        path = broad_dir / f"{name}.hdf5"
        if not path.exists():
            progress(f"{path} missing, trial skipped")
            continue
        trial = ev.load_broad(path)
        gyr, acc, mag, t = broad_inputs(trial, max_samples)
        n = len(gyr)
        q_ref, mv = trial.q_ref[:n], trial.movement[:n]
        out[name] = {}
        for est in ests:
            q_head_enu, cpu = timed(est, gyr, acc, mag, t, trial.rate_hz)
            q_sensor = quat.mul(q_head_enu, ev.Q_HEAD_FROM_SENSOR)
            err = ev.broad_errors(q_sensor, q_ref, mv, est.heading_free)
            err["cpu_us_per_sample"] = 1e6 * cpu / n
            out[name][est.name] = err
            progress(
                f"BROAD {name[:2]} {est.name:18s} total {err['total']:.2f}° "
                f"(heading {err['heading']:.2f}, incl {err['inclination']:.2f}) {err['cpu_us_per_sample']:.2f} µs"
            )
    return out


def bench_synthetic(ests: list[Estimator], seconds: float) -> dict[str, Any]:
    st = sy.motion(seconds, 1000.0, seed=7)
    s = st.samples
    res: dict[str, Any] = {}
    for est in ests:
        q_enu, cpu = timed(est, *estimator_inputs(s), 1000.0)
        # BROAD's metric in ENU (truth head->world mapped to head->ENU), after a 3 s start-up
        q_ref = frames.enu_from_world(st.q_true)
        err = ev.broad_errors(q_enu, q_ref, st.t_true >= 3.0, est.heading_free)
        err["cpu_us_per_sample"] = 1e6 * cpu / len(s)
        res[est.name] = err
        progress(f"synthetic {est.name:18s} total {err['total']:.3f}° incl {err['inclination']:.3f}°")
    return res


def case_metrics(q_world: F64, stream: sy.Stream) -> dict[str, Any]:
    idx = stream.samples["sample_count"]
    t = stream.t_true[idx]
    qt = stream.q_true[idx]
    finite = bool(np.all(np.isfinite(q_world)))
    end = stream.event[1]
    res: dict[str, Any] = {"finite": finite}
    with np.errstate(invalid="ignore"):
        tot = np.degrees(quat.angle_between(q_world, qt))
        inc = np.degrees(sy.inclination_error(q_world, qt))
    for lag in (0.1, 1.0, 9.9):
        k = min(int(np.searchsorted(t, end + lag)), len(t) - 1)
        res[f"total_{lag:g}s"] = float(tot[k]) if np.isfinite(tot[k]) else None
    after = t >= end
    bad = ~(inc[after] < 5.0)  # NaN counts as bad
    if not np.any(bad):
        rec: float | None = 0.0
    elif bad[-1]:
        rec = None  # never recovered
    else:
        last_bad = np.flatnonzero(bad)[-1]
        rec = float(t[after][last_bad + 1] - end)
    res["recovery_s"] = rec
    res["survived"] = finite and rec is not None and rec <= 1.0
    return res


def bench_extreme(ests: list[Estimator], cases: tuple[str, ...]) -> dict[str, Any]:
    res: dict[str, Any] = {}
    for k, name in enumerate(cases):
        stream = sy.extreme_case(name)
        s = stream.samples
        res[name] = {}
        for est in ests:
            with np.errstate(all="ignore"):
                try:
                    q_enu, _ = timed(est, *estimator_inputs(s), 1000.0)
                    q_world = frames.world_from_enu(q_enu)
                except Exception as exc:  # batch peers (vqf) raising is a result too
                    progress(f"{est.name} raised on {name}: {exc}")
                    q_world = np.full((len(s), 4), np.nan)
            res[name][est.name] = case_metrics(q_world, stream)
        progress(
            f"extreme case {k + 1}/{len(cases)} {name}: "
            + ", ".join(f"{e}={'ok' if r['survived'] else 'FAIL'}" for e, r in res[name].items())
        )
    return res


def bench_saturation(
    broad_dir: Path | None, with_peers: bool, seconds: float, max_samples: int | None
) -> dict[str, Any]:
    """Inclination RMSE (°) on clipped and unclipped accelerometer data, every estimator side by side:
    synthetic jerky fast translation (exact truth, peaks near 10 g) clipped at +-4 g, and the BROAD trials
    clipped at +-2 g (BROAD's metric, movement phase)."""
    res: dict[str, Any] = {"synthetic": {}, "broad": {}}
    lim = SAT_SYNTH_RANGE_G * STANDARD_GRAVITY
    st = sy.fast_translation(seconds)
    s = st.samples
    clipped = s.copy()
    clipped["accel"] = np.clip(s["accel"], -lim, lim)
    n_clip = int(np.count_nonzero(saturation.clipped_axes(clipped["accel"], lim).any(axis=1)))
    res["synthetic"] = {
        "range_g": SAT_SYNTH_RANGE_G,
        "clipped_samples": n_clip,
        "samples": len(s),
        "rows": {},
    }
    keep = st.t_true >= 3.0
    for est in saturation_estimators(SAT_SYNTH_RANGE_G, with_peers):
        row: dict[str, float | None] = {}
        for label, data in (("clipped", clipped), ("unclipped", s)):
            with np.errstate(all="ignore"):
                q = frames.world_from_enu(timed(est, *estimator_inputs(data), 1000.0)[0])
                e = np.degrees(sy.inclination_error(q, st.q_true))[keep]
            row[label] = float(np.sqrt(np.mean(e * e))) if np.all(np.isfinite(e)) else None
        res["synthetic"]["rows"][est.name] = row
        progress(
            f"saturation synthetic {est.name:24s} clipped {_deg(row['clipped'])}° unclipped {_deg(row['unclipped'])}°"
        )
    if broad_dir is None:
        return res
    blim = SAT_BROAD_RANGE_G * STANDARD_GRAVITY
    ests = saturation_estimators(SAT_BROAD_RANGE_G, with_peers)
    for name in ev.BROAD_TRIALS:
        path = broad_dir / f"{name}.hdf5"
        if not path.exists():
            continue
        trial = ev.load_broad(path)
        gyr, acc, mag, t = broad_inputs(trial, max_samples)
        acc_c = np.clip(acc, -blim, blim)
        n = len(gyr)
        q_ref, mv = trial.q_ref[:n], trial.movement[:n]
        entry: dict[str, Any] = {
            "clipped_samples": int(np.count_nonzero(saturation.clipped_axes(acc_c, blim).any(axis=1)))
        }
        for est in ests:
            brow: dict[str, float] = {}
            for label, a in (("clipped", acc_c), ("unclipped", acc)):
                q_head_enu, _ = timed(est, gyr.copy(), a.copy(), mag.copy(), t.copy(), trial.rate_hz)
                q_sensor = quat.mul(q_head_enu, ev.Q_HEAD_FROM_SENSOR)
                brow[label] = ev.broad_errors(q_sensor, q_ref, mv, True)["inclination"]
            entry[est.name] = brow
        res["broad"][name] = entry
        progress(f"saturation BROAD {name[:2]} ({entry['clipped_samples']} clipped) done")
    res["broad_range_g"] = SAT_BROAD_RANGE_G
    return res
