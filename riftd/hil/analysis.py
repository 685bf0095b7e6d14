"""The HIL report's numbers, computed from a run's files only (so ``--replay`` gives the same report).

* Tracked orientation: the capture's IN reports through the stream decoder and the daemon's tracker
  (VQF, 6D); device times mapped to host time with the drift-tracking ``ClockEstimator`` that the FrameID
  latency uses.
* Ground truth: the rig's reported positions, linearly interpolated onto a 1 kHz grid.
* Lag: cross-correlation of the two angular-rate magnitudes (rotation invariant, so it needs no mounting
  fit), peak refined by a parabola through its neighbours. Positive = tracking late.
* Mounting: with tracked(t + lag) = A * rig(t) * B, where A aligns the tracker's world (its heading is
  arbitrary) with the rig's base and B is the fixed rotation from the rig's platform to the headset, A and
  B are fitted by alternating least squares (each step a quaternion average: the dominant eigenvector of
  sum q q^T, Markley et al., "Averaging Quaternions", J. Guidance 30(4), 2007).
* Errors after the fit: angle between tracked and A*rig*B per sample; RMSE and max per profile segment.
* Drift at rest: growth of that error over each rest (first 0.5 s skipped), deg/min.
* Latency: for each frame whose probe patch turned white, photodiode edge (probe clock mapped to host)
  minus the host time of the IMU sample the frame was rendered from; FrameID latency for the same frame
  is the first vsync that carried its FrameID minus that sample, on the device clock.
"""

from __future__ import annotations

import csv
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from riftd.core import quat
from riftd.hil.following import command_at, commanded, following
from riftd.hil.rig_angles import rig_quat, rpy_from_quat
from riftd.latency.clock import ClockEstimator
from riftd.latency.vsync import VsyncExtractor

log = logging.getLogger("riftd.hil")
GRID_HZ = 1000.0
MAX_LAG_S = 0.25
FIT_STRIDE = 10
#: rig reports closer than this arrived in one read burst (a starved reader): only the first is kept
BURST_S = 0.01  # fit on every 10th grid sample (100 Hz): plenty for three rotation parameters each


def offline_clock() -> ClockEstimator:
    """The drift-tracking estimator set up for a whole recorded run: one line over all of it (a window
    as long as any run, instead of the live default's last 20 s, which would extrapolate the early part
    of a long run from the end's fit)."""
    return ClockEstimator(window_s=3600.0, max_bins=16384)


class AnalysisError(ValueError):
    """A run folder that cannot give a report (missing or unreadable file): says which and why."""


@dataclass
class Tracked:
    t_host: np.ndarray
    q: np.ndarray
    t_device: np.ndarray
    clock: ClockEstimator
    reports: np.ndarray


def load_json(path: Path, default: Any = None) -> Any:
    if not path.exists():
        if default is not None:
            return default
        raise AnalysisError(f"{path}: missing")
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise AnalysisError(f"{path}: unreadable JSON: {exc}") from None


def load_rig(path: Path) -> tuple[np.ndarray, np.ndarray, list[str], int]:
    """(t_host [N], ypr [N, 3], states, skipped rows); reports of one read burst merged (``BURST_S``)."""
    t: list[float] = []
    ypr: list[list[float]] = []
    states: list[str] = []
    skipped = merged = 0
    if not path.exists():
        raise AnalysisError(f"{path}: missing")
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            try:
                vals = [float(row["t_host"]), float(row["yaw"]), float(row["pitch"]), float(row["roll"])]
            except (KeyError, TypeError, ValueError):
                skipped += 1
                continue
            if not all(math.isfinite(v) for v in vals) or (t and vals[0] <= t[-1]):
                skipped += 1
                continue
            if t and vals[0] - t[-1] < BURST_S:
                merged += 1  # same read burst as the previous report: the first is kept
                continue
            t.append(vals[0])
            ypr.append(vals[1:])
            states.append(row.get("state", ""))
    log.debug("%s: %d burst reports merged", path, merged)
    return np.array(t), np.array(ypr).reshape(-1, 3), states, skipped


def load_commands(path: Path) -> tuple[list[tuple[float, float, tuple[float, float, float], int]], int]:
    """commands.csv as (planned start, planned end, target, step) per leg, and the rows skipped (no
    schedule: written before it was recorded, or cut short)."""
    rows: list[tuple[float, float, tuple[float, float, float], int]] = []
    skipped = 0
    if not path.exists():
        return rows, 0
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            try:
                t0, t1 = float(row["t_plan_start"]), float(row["t_plan_end"])
                tgt = (float(row["yaw"]), float(row["pitch"]), float(row["roll"]))
                step = int(row["step"])
            except (KeyError, TypeError, ValueError):
                skipped += 1
                continue
            if not all(math.isfinite(v) for v in (t0, t1, *tgt)) or t1 < t0:
                skipped += 1
                continue
            rows.append((t0, t1, tgt, step))
    return rows, skipped


def load_frames(path: Path) -> tuple[list[dict[str, Any]], int]:
    frames: list[dict[str, Any]] = []
    skipped = 0
    if not path.exists():
        return frames, 0
    for line in path.read_text().splitlines():
        try:
            frames.append(json.loads(line))
        except ValueError:
            skipped += 1  # a line cut short by a crash
    return frames, skipped


def tracked_orientation(capture: Path, clock_offset_s: float) -> Tracked:
    from riftd.drivers.dk2.stream import SampleStream
    from riftd.drivers.usbmon import read_capture
    from riftd.tracking.tracker import Tracker

    if not capture.exists():
        raise AnalysisError(f"{capture}: missing (no headset data was recorded)")
    try:
        cap = read_capture(capture)
    except Exception as exc:
        raise AnalysisError(f"{capture}: unreadable capture: {exc}") from None
    if cap.n_in == 0:
        raise AnalysisError(f"{capture}: holds no IN reports")
    batch = SampleStream().feed_array(cap.in_data(), cap.in_t_host_s - clock_offset_s)
    if not len(batch.samples):
        raise AnalysisError(f"{capture}: no IMU samples decoded")
    est = offline_clock()
    est.update(batch.reports["t_device_s"], batch.reports["t_host_s"])
    s = batch.samples
    q = Tracker("6d").process(s)
    assert q is not None
    t_host = np.asarray(est.to_host(s["t_device_s"]), float)
    return Tracked(t_host, quat.normalize(q), s["t_device_s"].astype(float), est, batch.reports)


def _continuous(q: np.ndarray) -> np.ndarray:
    """Flip signs so consecutive quaternions lie in one hemisphere (q and -q are one rotation)."""
    q = q.copy()
    flip = np.sum(q[1:] * q[:-1], axis=1) < 0
    sign = np.cumprod(np.where(flip, -1.0, 1.0))
    q[1:] *= sign[:, None]
    return q


def interp_quat(t: np.ndarray, tq: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Component-wise linear interpolation, renormalised (exact enough at 1 ms spacing)."""
    qc = _continuous(q)
    out = np.stack([np.interp(t, tq, qc[:, i]) for i in range(4)], axis=-1)
    return quat.normalize(out)


def rate_magnitude(q: np.ndarray, dt: float) -> np.ndarray:
    """|angular rate| (rad/s) between consecutive grid orientations."""
    return quat.angle_between(q[:-1], q[1:]) / dt


def xcorr_lag(a: np.ndarray, b: np.ndarray, dt: float, max_lag_s: float = MAX_LAG_S) -> tuple[float, float]:
    """Lag (s) of b behind a by cross-correlation, sub-sample by a parabola; and the peak's correlation."""
    m = int(max_lag_s / dt)
    n = a.size
    if n < 4 * m + 10:
        m = max(1, n // 4)
    lags = np.arange(-m, m + 1)
    core = a[m : n - m]  # the same samples of a for every lag; each lag's b slice normalised on its own
    core = (core - core.mean()) / (np.linalg.norm(core - core.mean()) or 1.0)
    c = np.empty(lags.size)
    for i, k in enumerate(lags):
        bk = b[m + k : n - m + k]
        bk = bk - bk.mean()
        c[i] = np.dot(core, bk) / (np.linalg.norm(bk) or 1.0)  # Pearson correlation at this lag
    j = int(np.argmax(c))
    frac = 0.0
    if 0 < j < c.size - 1:
        den = c[j - 1] - 2 * c[j] + c[j + 1]
        if den < 0:
            frac = 0.5 * (c[j - 1] - c[j + 1]) / den
    return (float(lags[j]) + frac) * dt, float(c[j])


def _yaw(angle_rad: np.ndarray) -> np.ndarray:
    """Rotation(s) about world +Y (heading)."""
    return quat.about_axis(angle_rad, 1)


def fit_mounting(
    q_trk: np.ndarray, q_rig: np.ndarray, tau: np.ndarray | None = None, iters: int = 50
) -> tuple[np.ndarray, np.ndarray, float]:
    """A, B and a heading drift rate w (rad/s) minimising the angles between q_trk and
    Ry(w tau) A q_rig B. The drift term is there because a 6D tracker's heading (about world +Y, which
    gravity cannot observe) drifts with the gyro bias: without it that drift would leak into B."""
    tau = np.zeros(len(q_trk)) if tau is None else np.asarray(tau, float)
    b = np.array([1.0, 0.0, 0.0, 0.0])
    w = 0.0
    a = quat.average(quat.mul(q_trk, quat.conj(q_rig)))
    for _ in range(iters):
        q_c = quat.mul(_yaw(-w * tau), q_trk)
        b_new = quat.average(quat.mul(quat.conj(quat.mul(a, q_rig)), q_c))
        a_new = quat.average(quat.mul(q_c, quat.conj(quat.mul(q_rig, b_new))))
        # heading residual about world +Y, regressed on tau
        r = quat.mul(q_trk, quat.conj(quat.mul(quat.mul(a_new, q_rig), b_new)))
        yaw = quat.log_map(r)[:, 1]
        den = float(np.dot(tau, tau))
        w_new = float(np.dot(tau, yaw) / den) if den > 0 else 0.0
        done = (
            float(quat.angle_between(b, b_new)) < 1e-10
            and float(quat.angle_between(a, a_new)) < 1e-10
            and abs(w_new - w) < 1e-10
        )
        a, b, w = a_new, b_new, w_new
        if done:
            break
    return _refine(q_trk, q_rig, tau, a, b, w)


def _model(q_rig: np.ndarray, tau: np.ndarray, a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    return quat.mul(_yaw(w * tau), quat.mul(quat.mul(a, q_rig), b))


def _refine(
    q_trk: np.ndarray, q_rig: np.ndarray, tau: np.ndarray, a: np.ndarray, b: np.ndarray, w: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """Levenberg-Marquardt on the rotation-vector residuals, from the alternating solution (which can
    stall in a shallow valley where A and B trade rotation): 7 parameters, numeric Jacobian."""

    def resid(p: np.ndarray) -> np.ndarray:
        aa = quat.mul(a, quat.exp_map(p[0:3]))
        bb = quat.mul(b, quat.exp_map(p[3:6]))
        return quat.log_map(quat.mul(quat.conj(_model(q_rig, tau, aa, bb, w + p[6])), q_trk)).ravel()

    lam = 1e-3
    scale = np.array([1, 1, 1, 1, 1, 1, 1.0 / max(1e-9, float(np.max(np.abs(tau))) if tau.size else 1.0)])
    for _ in range(30):
        r0 = resid(np.zeros(7))
        cost = float(r0 @ r0)
        jac = np.empty((r0.size, 7))
        for j in range(7):
            dp = np.zeros(7)
            dp[j] = 1e-6 * scale[j]
            jac[:, j] = (resid(dp) - r0) / dp[j]
        jtj, jtr = jac.T @ jac, jac.T @ r0
        step = None
        for _try in range(8):
            try:
                cand = -np.linalg.solve(jtj + lam * np.diag(np.diag(jtj) + 1e-12), jtr)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            r1 = resid(cand)
            if float(r1 @ r1) < cost:
                step, lam = cand, max(lam / 10, 1e-9)
                break
            lam *= 10
        if step is None:
            break
        a = quat.normalize(quat.mul(a, quat.exp_map(step[0:3])))
        b = quat.normalize(quat.mul(b, quat.exp_map(step[3:6])))
        w += float(step[6])
        if float(np.max(np.abs(step[:6]))) < 1e-9:
            break
    return a, b, w


def percentiles_ms(values: np.ndarray) -> dict[str, float | None]:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if not v.size:
        return {"p50": None, "p95": None, "p99": None}
    p = np.percentile(v * 1e3, [50, 95, 99])
    return {"p50": float(p[0]), "p95": float(p[1]), "p99": float(p[2])}


def probe_edges(t: np.ndarray, level: np.ndarray, dark_s: float = 0.03) -> tuple[np.ndarray, float]:
    """Rising edges after at least ``dark_s`` of dark, timed where the level crosses half-way between
    dark and lit (linear between the samples either side). Returns (edge times, threshold)."""
    if level.size < 4:
        return np.zeros(0), math.nan
    lo = float(np.percentile(level, 2))
    # lit samples can be well under 1 % of a run (2 ms flashes): the top is the 3-sample median's max
    med3 = np.median(np.stack([level[:-2], level[1:-1], level[2:]]), axis=0)
    hi = float(np.max(med3))
    if hi - lo < 100:  # no light seen (ADC counts): no edges, not noise edges
        return np.zeros(0), math.nan
    thr = 0.5 * (lo + hi)
    above = level >= thr
    rise = np.flatnonzero(~above[:-1] & above[1:]) + 1
    edges = []
    last_lit = -math.inf
    lit_idx = np.flatnonzero(above)
    for i in rise:
        k = np.searchsorted(lit_idx, i) - 1
        last_lit = t[lit_idx[k]] if k >= 0 else -math.inf
        if t[i] - last_lit < dark_s:
            continue
        y0, y1 = level[i - 1], level[i]
        w = (thr - y0) / (y1 - y0) if y1 != y0 else 0.0
        edges.append(t[i - 1] + w * (t[i] - t[i - 1]))
    return np.array(edges), float(thr)


def analyse(run_dir: Path) -> dict[str, Any]:
    meta = load_json(run_dir / "run.json")
    segments = load_json(run_dir / "segments.json", default=[])
    t_rig, ypr, _states, rig_skipped = load_rig(run_dir / "rig.csv")
    frames, frames_skipped = load_frames(run_dir / "frames.jsonl")
    out: dict[str, Any] = {
        "run": str(run_dir),
        "profile": meta.get("profile_name"),
        "outcome": meta.get("outcome", {"ok": False, "reason": "run did not finish writing run.json"}),
        "rig": {
            "dialect": meta.get("rig_dialect", str(meta.get("rig", "?")).split(":")[0]),
            "moves": meta.get("rig_counters", {}).get("moves", 0),
            "errors": meta.get("rig_counters", {}).get("errors", 0),
            "status_reports": int(t_rig.size),
            "skipped_rows": rig_skipped,
            "discarded_lines": meta.get("rig_counters", {}).get("discarded_lines", 0),
        },
        "mounting": {"quat": None, "rpy_deg": None},
        "orientation_rmse_deg": None,
        "orientation_max_deg": None,
        "lag_ms": None,
        "drift_deg_per_min": None,
        "latency_ms": {"photodiode": percentiles_ms(np.zeros(0)), "frameid": percentiles_ms(np.zeros(0))},
        "segments": [],
        "notes": [],
    }
    if "sim" in meta:
        out["simulation"] = meta["sim"]
    _following(out, run_dir, meta, t_rig, ypr, segments)
    tracked = None
    try:
        tracked = tracked_orientation(run_dir / "dk2.pcapng", float(meta.get("capture_clock_offset_s", 0.0)))
    except AnalysisError as exc:
        out["notes"].append(str(exc))
    if tracked is not None and t_rig.size >= 10:
        _tracking(out, tracked, t_rig, ypr, segments)
    elif tracked is not None:
        out["notes"].append(f"only {t_rig.size} rig positions recorded: no tracking comparison")
    if tracked is not None:
        _latency(out, run_dir, tracked, frames)
    if isinstance(meta.get("patch"), dict):  # the window's patch: where it was, when scan-out reaches it
        out["patch"] = meta["patch"]
        out["latency_ms"]["scan_to_patch_ms"] = meta["patch"].get("scan_to_patch_ms")
    if frames_skipped:
        out["notes"].append(f"{frames_skipped} unreadable lines in frames.jsonl skipped")
    return out


def _following(
    out: dict[str, Any],
    run_dir: Path,
    meta: dict[str, Any],
    t_rig: np.ndarray,
    ypr: np.ndarray,
    segments: list[dict[str, Any]],
) -> None:
    """The rig against its commands (``riftd.hil.following``): slip, following error, share performed."""
    legs, skipped = load_commands(run_dir / "commands.csv")
    if skipped:
        out["notes"].append(f"{skipped} rows of commands.csv without a schedule skipped")
    if not legs:
        return
    start = meta.get("rig_start_deg") or [0.0, 0.0, 0.0]
    cmd = commanded(legs, (float(start[0]), float(start[1]), float(start[2])))
    out["following"] = following(cmd, t_rig, ypr, segments)
    t_plot = t_rig[t_rig >= cmd.t0[0] - 0.5]
    if t_plot.size:
        out["_following_series"] = {
            "t": t_plot - t_plot[0],
            "rig": ypr[t_rig >= cmd.t0[0] - 0.5],
            "cmd": command_at(cmd, t_plot),
        }


def _tracking(
    out: dict[str, Any], tr: Tracked, t_rig: np.ndarray, ypr: np.ndarray, segments: list[dict[str, Any]]
) -> None:
    dt = 1.0 / GRID_HZ
    t0 = max(t_rig[0], tr.t_host[0]) + MAX_LAG_S
    t1 = min(t_rig[-1], tr.t_host[-1]) - MAX_LAG_S
    if t1 - t0 < 2.0:
        out["notes"].append(
            f"rig and headset overlap for {max(0.0, t1 - t0):.1f} s only: no tracking comparison"
        )
        return
    grid = np.arange(t0, t1, dt)
    rig_ypr = np.stack([np.interp(grid, t_rig, ypr[:, i]) for i in range(3)], axis=-1)
    q_rig = rig_quat(rig_ypr[:, 0], rig_ypr[:, 1], rig_ypr[:, 2])
    q_trk = interp_quat(grid, tr.t_host, tr.q)
    lag, corr = xcorr_lag(rate_magnitude(q_rig, dt), rate_magnitude(q_trk, dt), dt)
    out["lag_ms"] = lag * 1e3
    out["lag_correlation"] = corr
    q_trk_shift = interp_quat(grid + lag, tr.t_host, tr.q)
    tau = grid - 0.5 * (grid[0] + grid[-1])
    a, b, w = fit_mounting(q_trk_shift[::FIT_STRIDE], q_rig[::FIT_STRIDE], tau[::FIT_STRIDE])
    b = b if b[0] >= 0 else -b
    out["heading_drift_deg_per_min"] = math.degrees(w) * 60.0
    out["mounting"] = {"quat": [float(v) for v in b], "rpy_deg": [float(v) for v in rpy_from_quat(b)]}
    out["world_alignment_rpy_deg"] = [float(v) for v in rpy_from_quat(a)]
    q_model = quat.mul(_yaw(w * tau), quat.mul(quat.mul(a, q_rig), b))
    err = np.degrees(quat.angle_between(q_model, q_trk_shift))
    out["_series"] = {"t": grid[::10] - grid[0], "err": err[::10], "ypr": rig_ypr[::10], "t0": float(grid[0])}
    out["orientation_rmse_deg"] = float(np.sqrt(np.mean(err**2)))
    out["orientation_max_deg"] = float(np.max(err))
    e_q = quat.mul(quat.conj(q_model), q_trk_shift)
    drifts = []
    for seg in segments:
        s0, s1 = seg.get("t_start"), seg.get("t_end")
        if s0 is None or s1 is None:
            continue
        m = (grid >= s0) & (grid <= s1)
        row: dict[str, Any] = {
            "index": seg.get("index"),
            "name": seg.get("name"),
            "kind": seg.get("kind"),
            "seconds": float(s1 - s0),
            "t_start_s": float(s0 - grid[0]),  # from the start of the compared span
            "rmse_deg": None,
            "max_deg": None,
        }
        if np.count_nonzero(m) > 10:
            row["rmse_deg"] = float(np.sqrt(np.mean(err[m] ** 2)))
            row["max_deg"] = float(np.max(err[m]))
        if seg.get("kind") == "rest" and s1 - s0 >= 2.0:
            r = (grid >= s0 + 0.5) & (grid <= s1)
            idx = np.flatnonzero(r)
            if idx.size > 100:
                ang = float(np.degrees(quat.angle_between(e_q[idx[0]], e_q[idx[-1]])))
                row["drift_deg_per_min"] = ang / ((grid[idx[-1]] - grid[idx[0]]) / 60.0)
                drifts.append(row["drift_deg_per_min"])
        out["segments"].append(row)
    if drifts:
        out["drift_deg_per_min"] = float(np.median(drifts))
    else:
        out["notes"].append("no rest of 2 s or more: drift at rest not measured")


#: the probe's light must follow the flashes: this share of its light edges must come within
#: ``FOLLOW_WINDOW_S`` after a flash was presented, and this share of the flashes must have an edge
FOLLOW_SHARE = 0.8
FOLLOW_WINDOW_S = 0.2


def _light_follows_panel(
    edges: np.ndarray, onsets: list[dict[str, Any]], t_begin: float, t_end: float, used: int
) -> str | None:
    """Why the photodiode figure is refused (the probe's light does not follow what the panel showed:
    a probe on another screen, on its own timer, or seeing room light), or None. Edges inside the span
    both streams cover are counted; a flash explains an edge that comes within ``FOLLOW_WINDOW_S``."""
    e = edges[(edges >= t_begin) & (edges <= t_end + FOLLOW_WINDOW_S)] if edges.size else edges
    if not onsets or e.size == 0:
        return None  # nothing to compare: the matched counts say so
    t_on = np.array(sorted(float(f["t_present"]) for f in onsets))
    k = np.searchsorted(t_on, e, side="right") - 1
    explained = int(np.count_nonzero((k >= 0) & (e - t_on[np.maximum(k, 0)] <= FOLLOW_WINDOW_S)))
    share_e, share_f = explained / e.size, used / len(onsets)
    if share_e >= FOLLOW_SHARE and share_f >= FOLLOW_SHARE:
        return None
    return (
        f"photodiode latency refused: the probe's light does not follow the panel ({explained} of {e.size} "
        f"light edges came within {FOLLOW_WINDOW_S * 1e3:.0f} ms after a flash, {used} of {len(onsets)} "
        f"flashes were seen; at least {FOLLOW_SHARE:.0%} of each needed): check that the probe watches "
        "the patch on this headset's panel"
    )


def _latency(out: dict[str, Any], run_dir: Path, tr: Tracked, frames: list[dict[str, Any]]) -> None:
    onsets = [f for f in frames if f.get("onset")]
    probe_path = run_dir / "probe.npz"
    if not onsets:
        return
    rep = tr.reports
    # FrameID: first vsync whose FrameID is the frame's, after the frame was presented. One row per vsync
    # with the FrameID of the last report that carried it: the DK2 reads the pixel during the scan, so
    # the first reports after a vsync may still carry the previous frame's ID (docs/presentation.md).
    vsyncs = VsyncExtractor()
    vs = np.concatenate([vsyncs.feed(rep), vsyncs.flush()])
    v_t_dev = vs["t_vsync_device_s"]
    v_fid = vs["frame_id"]
    v_t_host = np.asarray(tr.clock.to_host(v_t_dev), float)
    fid_lat, pd_lat, diffs = [], [], []
    edges = np.zeros(0)
    if probe_path.exists():
        try:
            z = np.load(probe_path)
            pest = offline_clock()
            pest.update(z["block_t_probe"], z["block_t_host"])
            t_probe_host = np.asarray(pest.to_host(z["t_probe_s"]), float)
            edges, thr = probe_edges(t_probe_host, z["level"].astype(float))
            out["probe"] = {
                "samples": int(z["level"].size),
                "edges": int(edges.size),
                "threshold": thr,
                "clock": pest.as_dict(),
            }
        except (OSError, KeyError, ValueError) as exc:
            out["notes"].append(f"{probe_path}: unreadable: {exc}")
    # flashes outside the span both streams cover cannot be matched: left out and counted
    t_begin, t_end = float(tr.t_host[0]), float(tr.t_host[-1]) - 0.2
    if probe_path.exists() and "probe" in out:
        t_begin = max(t_begin, float(np.min(t_probe_host)))
        t_end = min(t_end, float(np.max(t_probe_host)) - 0.2)
    late = [f for f in onsets if not t_begin <= float(f["t_present"]) <= t_end]
    onsets = [f for f in onsets if t_begin <= float(f["t_present"]) <= t_end]
    per_frame = []
    used_edge = -1
    onsets.sort(key=lambda f: float(f["t_present"]))
    for n, f in enumerate(onsets):
        t_p, t_s_dev = float(f["t_present"]), float(f["t_sample_device"])
        t_s_host = float(tr.clock.to_host(t_s_dev))
        j = np.flatnonzero(
            (v_fid == (int(f["frame_id"]) & 0xFF)) & (v_t_host >= t_p - 0.002) & (v_t_host < t_p + 0.5)
        )
        lat_fid = float(v_t_dev[j[0]] - t_s_dev) if j.size else math.nan
        # a flash's edge comes after it was presented and before the next flash was: a flash whose edge
        # is missing must not take the next one's (that would shift every later match by a flash)
        t_next = float(onsets[n + 1]["t_present"]) if n + 1 < len(onsets) else math.inf
        k = max(int(np.searchsorted(edges, t_p)), used_edge + 1)
        lat_pd = math.nan
        if k < edges.size and edges[k] < min(t_p + 0.2, t_next):
            lat_pd, used_edge = float(edges[k] - t_s_host), k
        fid_lat.append(lat_fid)
        pd_lat.append(lat_pd)
        diffs.append(lat_pd - lat_fid)
        per_frame.append({"frame": f["index"], "frameid_ms": lat_fid * 1e3, "photodiode_ms": lat_pd * 1e3})
    lm = out["latency_ms"]
    refused = _light_follows_panel(
        edges, onsets, t_begin, t_end, used=int(np.count_nonzero(np.isfinite(pd_lat)))
    )
    if refused is not None:
        out["notes"].append(refused)
        lm["photodiode_refused"] = refused
        pd_lat = [math.nan] * len(pd_lat)
        diffs = [math.nan] * len(diffs)
        per_frame = [dict(row, photodiode_ms=math.nan) for row in per_frame]
    lm["photodiode"] = percentiles_ms(np.array(pd_lat))
    lm["frameid"] = percentiles_ms(np.array(fid_lat))
    lm["photodiode_minus_frameid"] = percentiles_ms(np.array(diffs))
    lm["frames"] = len(onsets)
    lm["left_out"] = len(late)  # presented before one stream began or after it ended
    lm["matched_photodiode"] = int(np.count_nonzero(np.isfinite(pd_lat)))
    lm["matched_frameid"] = int(np.count_nonzero(np.isfinite(fid_lat)))
    out["_latency_samples"] = per_frame
