"""`riftd bench fusion`: orientation error against CPU time, prediction error against horizon, and the
extreme-case table, for riftd's tracker (6D, 9D) and the PyPI peers.

Data: the BROAD trials, found in --broad DIR or $RIFTD_BROAD_DIR (Laidig, Caruso, Cereatti, Seel 2021, CC BY 4.0; movement
phase only, BROAD's metric, frames as in riftd.tracking.evaluation) and synthetic 1 kHz head motion with
exact truth (riftd.sim.motion). Peers (bench extra, imported lazily): vqf used directly,
imufusion (x-io Fusion), ahrs Madgwick and Mahony, with their documented default settings.

Writes to --out (default reports/fusion): fusion.json, fusion.md, accuracy_vs_cpu.png,
prediction_vs_horizon.png. Progress goes to stderr.
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from riftd.core import quat
from riftd.core.sensor import SAMPLE_DTYPE
from riftd.sim import motion as sy
from riftd.tracking import DEFAULT_MODE, Tracker, TrackerParams, frames, prediction, saturation
from riftd.tracking import evaluation as ev

# The BROAD trials are not bundled (licence and size): $RIFTD_BROAD_DIR, else a shared/data/broad
# folder beside the checkout.
DEFAULT_BROAD = Path(
    os.environ.get("RIFTD_BROAD_DIR")
    or Path(__file__).resolve().parents[2].parent / "shared" / "data" / "broad"
)
PRED_METHODS = ("none", "constant_velocity", "constant_acceleration", "speed_scaled")


def _progress(msg: str) -> None:
    print(f"[bench fusion] {msg}", file=sys.stderr, flush=True)


# ---- estimators: riftd and peers, all returning q(sensor -> ENU) per input sample -------------------


@dataclass
class Estimator:
    name: str
    run: Callable  # (gyr, acc, mag_uT, t, rate_hz) -> [N, 4] q sensor->ENU (NaN rows once it failed)
    heading_free: bool  # 6D: heading offset removed before scoring


def _riftd(mode: str, params: TrackerParams | None = None) -> Callable:
    def run(gyr, acc, mag, t, rate_hz):
        s = np.zeros(len(gyr), SAMPLE_DTYPE)
        s["t_device_s"], s["gyro"], s["accel"], s["mag"] = t, gyr, acc, mag * ev.UT_TO_GAUSS
        trk = Tracker(mode, rate_hz=rate_hz, params=params)
        return frames.enu_from_world(trk.process(s))

    return run


def _vqf_direct(mode: str) -> Callable:
    def run(gyr, acc, mag, t, rate_hz):
        from vqf import VQF

        v = VQF(1.0 / rate_hz)
        c = np.ascontiguousarray
        if mode == "9d":
            return v.updateBatch(c(gyr, dtype=float), c(acc, dtype=float), c(mag, dtype=float))["quat9D"]
        return v.updateBatch(c(gyr, dtype=float), c(acc, dtype=float))["quat6D"]

    return run


def _guarded_loop(n: int, step: Callable[[int], np.ndarray]) -> np.ndarray:
    """Per-sample peer loop; an exception ends the peer (rows after it are NaN, i.e. 'failed')."""
    out = np.full((n, 4), np.nan)
    for k in range(n):
        try:
            out[k] = step(k)
        except Exception:  # a peer crashing on adversarial input is a result, not a bench error
            break
    return out


def _dts(t: np.ndarray, rate_hz: float) -> np.ndarray:
    d = np.diff(t, prepend=t[0] - 1.0 / rate_hz)
    return d


def _imufusion(gyr, acc, mag, t, rate_hz):
    import imufusion

    ahrs = imufusion.Ahrs()
    s = imufusion.AhrsSettings()
    s.convention = (
        imufusion.CONVENTION_ENU
    )  # set after construction (imufusion drops the constructor argument)
    s.gain, s.gyroscope_range = 0.5, 2000.0
    s.acceleration_rejection, s.magnetic_rejection = 10.0, 10.0
    s.sample_rate = round(rate_hz)
    s.rejection_timeout = int(5 * rate_hz)
    ahrs.set_settings(s)
    g = np.degrees(gyr)
    a = acc / 9.80665
    dt = _dts(t, rate_hz)

    def step(k):
        ahrs.set_sample_period(float(dt[k]))
        ahrs.update(g[k], a[k], mag[k])
        return np.asarray(ahrs.get_quaternion(), dtype=float)

    return _guarded_loop(len(gyr), step)


_Q_ENU_FROM_NWU = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), math.pi / 2)


def _madgwick(gyr, acc, mag, t, rate_hz):
    from ahrs.common.orientation import ecompass
    from ahrs.filters import Madgwick

    f = Madgwick(frequency=rate_hz, gain=0.041)
    dt = _dts(t, rate_hz)
    state = {"q": None}

    def step(k):
        if state["q"] is None:
            state["q"] = ecompass(acc[k], mag[k], frame="NED", representation="quaternion")
        else:
            state["q"] = f.updateMARG(state["q"], gyr[k], acc[k], mag[k], dt=float(dt[k]))
        return quat.mul(_Q_ENU_FROM_NWU, state["q"])

    return _guarded_loop(len(gyr), step)


def _mahony(gyr, acc, mag, t, rate_hz):
    from ahrs.common.orientation import am2q
    from ahrs.filters import Mahony

    f = Mahony(frequency=rate_hz, k_P=1.0, k_I=0.3)
    dt = _dts(t, rate_hz)
    state = {"q": None}

    def step(k):
        if state["q"] is None:
            state["q"] = am2q(acc[k], mag[k])
        else:
            state["q"] = f.updateMARG(state["q"], gyr[k], acc[k], mag[k], dt=float(dt[k]))
        return np.asarray(state["q"], dtype=float)

    return _guarded_loop(len(gyr), step)


def estimators(with_peers: bool = True) -> list[Estimator]:
    ests = [
        Estimator("riftd 6D", _riftd("6d"), True),
        Estimator("riftd 9D", _riftd("9d"), False),
        Estimator("vqf 6D (direct)", _vqf_direct("6d"), True),
        Estimator("vqf 9D (direct)", _vqf_direct("9d"), False),
    ]
    if with_peers:
        for name, fn, mod in (
            ("imufusion", _imufusion, "imufusion"),
            ("ahrs Madgwick", _madgwick, "ahrs"),
            ("ahrs Mahony", _mahony, "ahrs"),
        ):
            try:
                __import__(mod)
            except ImportError:
                _progress(f"{name}: not installed (pip install 'riftd[bench]'), skipped")
                continue
            ests.append(Estimator(name, fn, False))
    return ests


def _timed(est: Estimator, *args) -> tuple[np.ndarray, float]:
    c0 = time.process_time()
    q = est.run(*args)
    return q, time.process_time() - c0


# ---- accuracy ---------------------------------------------------------------------------------------


def _estimator_inputs(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """An estimator's (gyro, accel, mag, t) from SAMPLE_DTYPE rows: own copies (an estimator may write
    into them), the magnetometer converted from gauss to the µT the peers take."""
    return s["gyro"].copy(), s["accel"].copy(), s["mag"] / ev.UT_TO_GAUSS, s["t_device_s"].copy()


def _broad_inputs(trial: ev.Trial, stop: int | None):
    """Sensor-frame inputs in the head mounting of riftd.tracking.evaluation (riftd and peers alike get
    head-frame vectors; outputs are mapped back to sensor -> ENU for BROAD's metric)."""
    return _estimator_inputs(ev.to_head_samples(trial, stop))


def bench_broad(broad_dir: Path, ests: list[Estimator], max_samples: int | None) -> dict:
    out: dict = {}
    for name in ev.BROAD_TRIALS:
        path = broad_dir / f"{name}.hdf5"
        if not path.exists():
            _progress(f"{path} missing, trial skipped")
            continue
        trial = ev.load_broad(path)
        gyr, acc, mag, t = _broad_inputs(trial, max_samples)
        n = len(gyr)
        q_ref, mv = trial.q_ref[:n], trial.movement[:n]
        out[name] = {}
        for est in ests:
            q_head_enu, cpu = _timed(est, gyr, acc, mag, t, trial.rate_hz)
            q_sensor = quat.mul(q_head_enu, ev.Q_HEAD_FROM_SENSOR)
            err = ev.broad_errors(q_sensor, q_ref, mv, est.heading_free)
            err["cpu_us_per_sample"] = 1e6 * cpu / n
            out[name][est.name] = err
            _progress(
                f"BROAD {name[:2]} {est.name:18s} total {err['total']:.2f}° "
                f"(heading {err['heading']:.2f}, incl {err['inclination']:.2f}) {err['cpu_us_per_sample']:.2f} µs"
            )
    return out


def bench_synthetic(ests: list[Estimator], seconds: float) -> dict:
    st = sy.motion(seconds, 1000.0, seed=7)
    s = st.samples
    res = {}
    for est in ests:
        q_enu, cpu = _timed(est, *_estimator_inputs(s), 1000.0)
        # BROAD's metric in ENU (truth head->world mapped to head->ENU), after a 3 s start-up
        q_ref = frames.enu_from_world(st.q_true)
        err = ev.broad_errors(q_enu, q_ref, st.t_true >= 3.0, est.heading_free)
        err["cpu_us_per_sample"] = 1e6 * cpu / len(s)
        res[est.name] = err
        _progress(f"synthetic {est.name:18s} total {err['total']:.3f}° incl {err['inclination']:.3f}°")
    return res


# ---- prediction -------------------------------------------------------------------------------------


def prediction_errors(gyr: np.ndarray, rate_hz: float, mask: np.ndarray, horizons: list[int]) -> dict:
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
    out = {m: [] for m in PRED_METHODS}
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


def bench_prediction(broad_dir: Path, seconds: float, max_samples: int | None) -> dict:
    res: dict = {"broad": {}, "synthetic": None}
    for name in ev.BROAD_TRIALS:
        path = broad_dir / f"{name}.hdf5"
        if not path.exists():
            continue
        trial = ev.load_broad(path)
        n = len(trial) if max_samples is None else min(max_samples, len(trial))
        horizons = list(range(0, int(0.1 * trial.rate_hz) + 1))  # 0 .. 98 ms at 285.7 Hz
        res["broad"][name] = prediction_errors(trial.gyr[:n], trial.rate_hz, trial.movement[:n], horizons)
        _progress(f"prediction {name[:2]} done")
    if res["broad"]:
        trials = list(res["broad"].values())
        res["broad_mean"] = {"horizon_ms": trials[0]["horizon_ms"]}
        for m in PRED_METHODS:
            res["broad_mean"][m] = list(np.mean([tr[m] for tr in trials], axis=0))
    st = sy.motion(seconds, 1000.0, seed=11, scale_dps=120.0)
    res["synthetic"] = prediction_errors(st.samples["gyro"], 1000.0, st.t_true >= 1.0, list(range(0, 101, 5)))
    _progress("prediction synthetic done")
    return res


# ---- extreme cases ----------------------------------------------------------------------------------


def _case_metrics(q_world: np.ndarray, stream: sy.Stream) -> dict:
    idx = stream.samples["sample_count"]
    t = stream.t_true[idx]
    qt = stream.q_true[idx]
    finite = bool(np.all(np.isfinite(q_world)))
    end = stream.event[1]
    res = {"finite": finite}
    with np.errstate(invalid="ignore"):
        tot = np.degrees(quat.angle_between(q_world, qt))
        inc = np.degrees(sy.inclination_error(q_world, qt))
    for lag in (0.1, 1.0, 9.9):
        k = min(int(np.searchsorted(t, end + lag)), len(t) - 1)
        res[f"total_{lag:g}s"] = float(tot[k]) if np.isfinite(tot[k]) else None
    after = t >= end
    bad = ~(inc[after] < 5.0)  # NaN counts as bad
    if not np.any(bad):
        rec = 0.0
    elif bad[-1]:
        rec = None  # never recovered
    else:
        last_bad = np.flatnonzero(bad)[-1]
        rec = float(t[after][last_bad + 1] - end)
    res["recovery_s"] = rec
    res["survived"] = finite and rec is not None and rec <= 1.0
    return res


def bench_extreme(ests: list[Estimator], cases: tuple[str, ...]) -> dict:
    res: dict = {}
    for k, name in enumerate(cases):
        stream = sy.extreme_case(name)
        s = stream.samples
        res[name] = {}
        for est in ests:
            with np.errstate(all="ignore"):
                try:
                    q_enu, _ = _timed(est, *_estimator_inputs(s), 1000.0)
                    q_world = frames.world_from_enu(q_enu)
                except Exception as exc:  # batch peers (vqf) raising is a result too
                    _progress(f"{est.name} raised on {name}: {exc}")
                    q_world = np.full((len(s), 4), np.nan)
            res[name][est.name] = _case_metrics(q_world, stream)
        _progress(
            f"extreme case {k + 1}/{len(cases)} {name}: "
            + ", ".join(f"{e}={'ok' if r['survived'] else 'FAIL'}" for e, r in res[name].items())
        )
    return res


# ---- accelerometer saturation -----------------------------------------------------------------------

SAT_SYNTH_RANGE_G = 4  # the DK2's power-on Range
SAT_BROAD_RANGE_G = 2  # the MPU-6500's lowest range: BROAD's hand-held trials peak near 3 g


def _vqf_skip_clipped(range_ms2: float) -> Callable:
    """Plain VQF with clipped samples' accelerometer withheld: the naive guard, for comparison."""

    def run(gyr, acc, mag, t, rate_hz):
        from vqf import VQF

        a = np.array(acc, dtype=float)
        a[saturation.clipped_axes(a, range_ms2).any(axis=1)] = 0.0  # VQF's "no sample" marker
        return VQF(1.0 / rate_hz).updateBatch(np.ascontiguousarray(gyr, dtype=float), a)["quat6D"]

    return run


def saturation_estimators(range_g: float, with_peers: bool) -> list[Estimator]:
    """riftd told the range (as the Range report does), its switch off, the naive guard, then the peers."""
    on = TrackerParams(accel_range_ms2=range_g * 9.80665)
    off = TrackerParams(accel_range_ms2=range_g * 9.80665, rebuild_clipped_accel=False)
    return [
        Estimator("riftd 6D", _riftd("6d", on), True),
        Estimator("riftd 9D", _riftd("9d", on), False),
        Estimator("riftd 6D, no rebuild", _riftd("6d", off), True),
        Estimator("vqf 6D, clipped skipped", _vqf_skip_clipped(range_g * 9.80665), True),
        *(e for e in estimators(with_peers) if e.name not in ("riftd 6D", "riftd 9D")),
    ]


def bench_saturation(
    broad_dir: Path | None, with_peers: bool, seconds: float, max_samples: int | None
) -> dict:
    """Inclination RMSE (°) on clipped and unclipped accelerometer data, every estimator side by side:
    synthetic jerky fast translation (exact truth, peaks near 10 g) clipped at +-4 g, and the BROAD trials
    clipped at +-2 g (BROAD's metric, movement phase)."""
    res: dict = {"synthetic": {}, "broad": {}}
    lim = SAT_SYNTH_RANGE_G * 9.80665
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
        row = {}
        for label, data in (("clipped", clipped), ("unclipped", s)):
            with np.errstate(all="ignore"):
                q = frames.world_from_enu(_timed(est, *_estimator_inputs(data), 1000.0)[0])
                e = np.degrees(sy.inclination_error(q, st.q_true))[keep]
            row[label] = float(np.sqrt(np.mean(e * e))) if np.all(np.isfinite(e)) else None
        res["synthetic"]["rows"][est.name] = row
        _progress(
            f"saturation synthetic {est.name:24s} clipped {_fmt(row['clipped'])}° unclipped {_fmt(row['unclipped'])}°"
        )
    if broad_dir is None:
        return res
    blim = SAT_BROAD_RANGE_G * 9.80665
    ests = saturation_estimators(SAT_BROAD_RANGE_G, with_peers)
    for name in ev.BROAD_TRIALS:
        path = broad_dir / f"{name}.hdf5"
        if not path.exists():
            continue
        trial = ev.load_broad(path)
        gyr, acc, mag, t = _broad_inputs(trial, max_samples)
        acc_c = np.clip(acc, -blim, blim)
        n = len(gyr)
        q_ref, mv = trial.q_ref[:n], trial.movement[:n]
        entry: dict = {
            "clipped_samples": int(np.count_nonzero(saturation.clipped_axes(acc_c, blim).any(axis=1)))
        }
        for est in ests:
            row = {}
            for label, a in (("clipped", acc_c), ("unclipped", acc)):
                q_head_enu, _ = _timed(est, gyr.copy(), a.copy(), mag.copy(), t.copy(), trial.rate_hz)
                q_sensor = quat.mul(q_head_enu, ev.Q_HEAD_FROM_SENSOR)
                row[label] = ev.broad_errors(q_sensor, q_ref, mv, True)["inclination"]
            entry[est.name] = row
        res["broad"][name] = entry
        _progress(f"saturation BROAD {name[:2]} ({entry['clipped_samples']} clipped) done")
    res["broad_range_g"] = SAT_BROAD_RANGE_G
    return res


# ---- throughput -------------------------------------------------------------------------------------


def bench_throughput(seconds: float, repeats: int = 3) -> dict:
    """Replay path as fast as possible: capture decode (ReplaySource, speed 0) + fusion, 6D and 9D.
    Best of ``repeats`` (the machine is shared; the best run is the least disturbed one)."""
    from riftd.drivers.dk2.replay import ReplaySource
    from riftd.sim import dk2_capture as synth
    from riftd.tracking.trace import batches_from, write_trace

    def replay_once(cap, mode, trace: bool):
        src = ReplaySource(cap, speed=0)
        src.open()
        trk = Tracker(mode, device=src.device)
        n, t_fuse = 0, 0.0
        w0 = time.perf_counter()
        if trace:
            n = write_trace(batches_from(src), trk, os.devnull)
        else:
            for b in batches_from(src):
                f0 = time.perf_counter()
                trk.update(b.samples)
                t_fuse += time.perf_counter() - f0
                n += len(b)
        wall = time.perf_counter() - w0
        src.close()
        return n, wall, t_fuse

    out = {}
    with tempfile.TemporaryDirectory() as d:
        cap = Path(d) / "bench.pcapng"
        synth.synth_capture(cap, "demo", seconds, seed=2)
        replay_once(cap, "6d", False)  # warm-up: imports, page cache
        for mode in ("6d", "9d"):
            runs = [replay_once(cap, mode, False) for _ in range(repeats)]
            n = runs[0][0]
            wall = min(r[1] for r in runs)
            fuse = min(r[2] for r in runs)
            trace = min(replay_once(cap, mode, True)[1] for _ in range(repeats))
            out[mode] = {
                "samples": n,
                "decode_plus_fusion_samples_per_s": n / wall,
                "fusion_only_samples_per_s": n / fuse if fuse > 0 else None,
                "with_trace_csv_samples_per_s": n / trace,
            }
            _progress(
                f"throughput {mode}: decode+fusion {n / wall:,.0f} samples/s, "
                f"fusion alone {n / fuse:,.0f}/s, with CSV trace {n / trace:,.0f}/s"
            )
    return out


# ---- BROAD motion through the DK2 capture path --------------------------------------------------


def broad_to_capture(trial: ev.Trial, path: Path, rate_hz: float = 1000.0) -> dict:
    """Write BROAD's IMU motion as a DK2 usbmon capture at 1 kHz (head mounting, 1e-4 report units,
    one sample per report) and return the truth on that 1 kHz grid: {t, q_enu_sensor, movement}.

    The resampling interpolates gyro/acc/mag linearly and slerps the optical truth (NaN where either
    neighbour is untracked). This is riftd's own version of the "independently generated capture of
    real BROAD motion" check: the decoder, stream, replay and tracker all run as in ``riftd replay``."""
    from riftd.drivers.dk2 import codec
    from riftd.drivers.usbmon import CaptureWriter
    from riftd.sim.dk2_capture import HOST_EPOCH_NS, pack_tracker_reports

    t_src = np.arange(len(trial)) / trial.rate_hz
    n = int(t_src[-1] * rate_hz)
    t = np.arange(n) / rate_hz
    head = ev.to_head_samples(trial)

    def interp(x, at):
        return np.stack([np.interp(at, t_src, x[:, k]) for k in range(3)], axis=-1)

    # A gyro sample is integrated over the interval before it (VQF, LibOVR), so it stands for the rate
    # half a sample earlier: 1.75 ms in BROAD, 0.5 ms at 1 kHz. Resampling without this shift delays the
    # motion by 1.25 ms, which alone costs ~0.4° of inclination RMSE on the fast trials (measured).
    shift = 0.5 * (1.0 / trial.rate_hz - 1.0 / rate_hz)
    gyr = interp(head["gyro"], np.minimum(t + shift, t_src[-1]))
    acc, mag = interp(head["accel"], t), interp(head["mag"], t)
    k = np.minimum(np.searchsorted(t_src, t, side="right") - 1, len(t_src) - 2)
    u = (t - t_src[k]) / (t_src[k + 1] - t_src[k])
    q_ref = quat.slerp(trial.q_ref[k], trial.q_ref[k + 1], u)
    q_ref[~(np.all(np.isfinite(trial.q_ref[k]), 1) & np.all(np.isfinite(trial.q_ref[k + 1]), 1))] = np.nan
    movement = trial.movement[k] & trial.movement[k + 1]
    slot = np.zeros((n, 2, 3), np.int64)
    lim = (1 << 20) - 1
    fields = {
        "num_samples": np.ones(n, np.int64),
        "sample_count": np.arange(n) & 0xFFFF,
        "temperature": np.full(n, 3000),
        "timestamp": (1_000_000 + np.arange(n) * 1000) & 0xFFFFFFFF,
        "accel": slot.copy(),
        "gyro": slot.copy(),
        "mag": np.clip(np.rint(mag * 1e4), -32768, 32767).astype(np.int64),
    }
    fields["accel"][:, 0] = np.clip(np.rint(acc * 1e4), -lim - 1, lim)
    fields["gyro"][:, 0] = np.clip(np.rint(gyr * 1e4), -lim - 1, lim)
    reports = pack_tracker_reports(fields)
    with CaptureWriter(path, comment=f"BROAD {trial.name} resampled to 1 kHz ({ev.BROAD_ATTRIBUTION})") as w:
        w.write_get(t_ns=HOST_EPOCH_NS - 1_000_000, report_id=2, data=codec.encode_report(codec.Config()))
        for i in range(n):
            w.write_in(t_ns=HOST_EPOCH_NS + i * 1_000_000 + 350_000, data=reports[i].tobytes())
    return {"t": t, "q_ref": q_ref, "movement": movement}


def bench_broad_capture(broad_dir: Path, max_samples: int | None) -> dict:
    """Each BROAD trial as a 1 kHz DK2 capture -> ReplaySource -> Tracker (6D and 9D) -> trace."""
    from riftd.drivers.dk2.replay import ReplaySource
    from riftd.tracking.trace import batches_from, read_trace, write_trace

    res: dict = {}
    with tempfile.TemporaryDirectory() as d:
        for name in ev.BROAD_TRIALS:
            path = broad_dir / f"{name}.hdf5"
            if not path.exists():
                continue
            trial = ev.load_broad(path)
            if max_samples:
                trial = ev.Trial(
                    trial.name,
                    trial.rate_hz,
                    trial.gyr[:max_samples],
                    trial.acc[:max_samples],
                    trial.mag[:max_samples],
                    trial.q_ref[:max_samples],
                    trial.movement[:max_samples],
                )
            cap = Path(d) / f"{name}.pcapng"
            truth = broad_to_capture(trial, cap)
            res[name] = {}
            for mode in ("6d", "9d"):
                src = ReplaySource(cap, speed=0)
                src.open()
                trace = Path(d) / f"{name}_{mode}.csv"
                write_trace(batches_from(src), Tracker(mode, device=src.device), trace)
                src.close()
                data = read_trace(trace)
                idx = np.rint(data[:, 0] * 1000).astype(int)
                q = ev.enu_sensor_from_world_head(data[:, 1:])
                err = ev.broad_errors(q, truth["q_ref"][idx], truth["movement"][idx], remove_heading=True)
                res[name][mode] = err
                _progress(
                    f"BROAD-as-DK2-capture {name[:2]} {mode}: incl {err['inclination']:.2f}°, "
                    f"heading after offset {err['heading']:.2f}°, total {err['total']:.2f}°"
                )
    return res


# ---- report -----------------------------------------------------------------------------------------


def _mean_over(broad: dict, est: str, key: str, trials=None) -> float | None:
    vals = [broad[t][est][key] for t in broad if (trials is None or t in trials) and est in broad[t]]
    return float(np.mean(vals)) if vals else None


def _fmt(x, nd=2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "NaN"
    return f"{x:.{nd}f}"


def summarize(results: dict) -> dict:
    broad = results.get("broad") or {}
    summary: dict = {}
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


def markdown(results: dict) -> str:
    lines = [f"# riftd bench fusion\n\nMachine: {results['machine']}\n"]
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
    return "\n".join(lines) + "\n"


def plots(results: dict, out: Path) -> list[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        _progress("matplotlib not installed: plots skipped (pip install 'riftd[bench]')")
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


def _machine() -> str:
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, numpy {np.__version__}"


def run(args) -> int:
    from riftd.core.errors import UserError

    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot create the report folder ({exc.strerror})") from exc
    broad_dir = Path(args.broad)
    quick = args.quick
    ests = estimators(with_peers=not args.no_peers)
    max_samples = 12000 if quick else None
    results: dict = {"machine": _machine(), "quick": quick}
    have_broad = (broad_dir / f"{ev.BROAD_TRIALS[0]}.hdf5").exists()
    if not have_broad:
        _progress(f"BROAD trials not found in {broad_dir}: BROAD sections skipped (--broad DIR)")
    else:
        try:
            import h5py  # noqa: F401
        except ImportError as exc:
            raise UserError("reading BROAD needs h5py: pip install 'riftd[bench]'") from exc
    all_sections = {"broad", "synthetic", "prediction", "capture", "extreme", "saturation", "throughput"}
    sections = {x.strip() for x in args.only.split(",") if x.strip()} if args.only else all_sections
    if sections - all_sections:
        raise UserError(
            f"--only: unknown section(s) {sorted(sections - all_sections)}; choose from {sorted(all_sections)}"
        )
    if "broad" in sections and have_broad:
        results["broad"] = bench_broad(broad_dir, ests, max_samples)
    if "synthetic" in sections:
        results["synthetic"] = bench_synthetic(ests, 15.0 if quick else 60.0)
    if "prediction" in sections and have_broad:
        results["prediction"] = bench_prediction(broad_dir, 10.0 if quick else 60.0, max_samples)
    if "capture" in sections and have_broad:
        results["broad_capture"] = bench_broad_capture(broad_dir, max_samples)
    if "extreme" in sections:
        cases = ("baseline", "nan_gyro", "clipped_burst", "gap_long") if quick else sy.EXTREME_CASES
        results["extreme"] = bench_extreme(ests, cases)
    if "saturation" in sections:
        results["saturation"] = bench_saturation(
            broad_dir if have_broad else None, not args.no_peers, 20.0 if quick else 60.0, max_samples
        )
    if "throughput" in sections:
        results["throughput"] = bench_throughput(10.0 if quick else 60.0)
    results["summary"] = summarize(results)
    (out / "fusion.json").write_text(json.dumps(results, indent=1, default=float))
    md = markdown(results)
    (out / "fusion.md").write_text(md)
    files = plots(results, out)
    print(md)
    print("wrote " + ", ".join([str(out / "fusion.json"), str(out / "fusion.md"), *files]))
    return 0


def add_parser(bsub) -> None:
    p = bsub.add_parser(
        "fusion", help="orientation accuracy vs CPU time, prediction vs horizon, extreme cases"
    )
    p.add_argument("--out", default="reports/fusion", help="report folder (default reports/fusion)")
    p.add_argument("--broad", default=str(DEFAULT_BROAD), help="folder with the BROAD .hdf5 trials")
    p.add_argument("--quick", action="store_true", help="first 12k samples per trial, 4 extreme cases")
    p.add_argument("--no-peers", action="store_true", help="only riftd and vqf (skip imufusion/ahrs)")
    p.add_argument(
        "--only",
        default="",
        help="comma list of sections: broad,synthetic,prediction,capture,extreme,saturation,throughput",
    )
    p.set_defaults(func=run)
