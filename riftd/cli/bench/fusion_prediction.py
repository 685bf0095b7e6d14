"""``riftd bench fusion``'s prediction section: each predictor's error against the horizon."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from riftd.cli.bench.fusion_estimators import F64, progress
from riftd.core import quat
from riftd.sim import motion as sy
from riftd.tracking import evaluation as ev
from riftd.tracking import prediction

PRED_METHODS = ("none", "constant_velocity", "constant_acceleration", "speed_scaled")


def prediction_errors(
    gyr: F64, rate_hz: float, mask: NDArray[np.bool_], horizons: list[int]
) -> dict[str, Any]:
    """Mean angular error (deg) of each predictor against the strapdown integral of the measured gyro
    over the horizon (filter- and frame-independent; predictors see samples <= t)."""
    ts = 1.0 / rate_hz
    hmax = max(horizons)
    idx = np.flatnonzero(mask[: len(gyr) - hmax - 1])
    steps = quat.exp_map(gyr * ts)
    n_alpha = max(3, round(0.014 * rate_hz) + 1)
    alpha = prediction.rolling_slope(gyr, n_alpha, ts)[idx]
    w = gyr[idx]
    truth = np.tile([1.0, 0.0, 0.0, 0.0], (len(idx), 1))
    out: dict[str, list[float]] = {m: [] for m in PRED_METHODS}
    for hstep in range(0, hmax + 1):
        if hstep > 0:
            truth = quat.mul(truth, steps[idx + hstep])
        if hstep not in horizons:
            continue
        h = hstep * ts
        hs = prediction.clamp_horizon(np.full(len(idx), h), w, speed_scaled=True)
        preds = {
            "none": np.tile([1.0, 0.0, 0.0, 0.0], (len(idx), 1)),
            "constant_velocity": prediction.delta_constant_velocity(w, h),
            "constant_acceleration": prediction.delta_constant_acceleration(w, alpha, h),
            "speed_scaled": prediction.delta_constant_velocity(w, hs),
        }
        for m, p in preds.items():
            out[m].append(float(np.degrees(np.mean(quat.angle_between(p, truth)))))
    return {"horizon_ms": [1e3 * k * ts for k in horizons], **out}


def bench_prediction(broad_dir: Path, seconds: float, max_samples: int | None) -> dict[str, Any]:
    res: dict[str, Any] = {"broad": {}, "synthetic": None}
    for name in ev.BROAD_TRIALS:
        path = broad_dir / f"{name}.hdf5"
        if not path.exists():
            continue
        trial = ev.load_broad(path)
        n = len(trial) if max_samples is None else min(max_samples, len(trial))
        horizons = list(range(0, int(0.1 * trial.rate_hz) + 1))  # 0 .. 98 ms at 285.7 Hz
        res["broad"][name] = prediction_errors(trial.gyr[:n], trial.rate_hz, trial.movement[:n], horizons)
        progress(f"prediction {name[:2]} done")
    if res["broad"]:
        trials = list(res["broad"].values())
        res["broad_mean"] = {"horizon_ms": trials[0]["horizon_ms"]}
        for m in PRED_METHODS:
            res["broad_mean"][m] = list(np.mean([tr[m] for tr in trials], axis=0))
    st = sy.motion(seconds, 1000.0, seed=11, scale_dps=120.0)
    res["synthetic"] = prediction_errors(st.samples["gyro"], 1000.0, st.t_true >= 1.0, list(range(0, 101, 5)))
    progress("prediction synthetic done")
    return res
