"""The rig's following error: how the positions the rig reported compare with what the profile commanded.

The commanded trajectory is the profile's schedule: each leg goes in a straight line from the previous
leg's target to its own, between its planned start and end (host times the runner recorded in
commands.csv; a step's schedule starts when the step does). Three figures come from it:

* **Schedule slip** per leg: when the rig reached the leg's target minus when the schedule said it
  would. "Reached" is measured along the path: each report is placed at the nearest point of the
  commanded path (searching forward from where the rig was, so a path that passes the same place twice
  is followed in order), progress never goes back, and a leg is reached when progress passes its end.
* **Following error**: the distance (deg, over the three axes) between each reported position and the
  commanded position at the same time; peak and RMS per step. A rig slower than planned has a large
  following error and a growing slip while it still performs the whole profile.
* **Performed share**: the path length the rig's progress covered over the path length commanded. A
  rig that acknowledged moves it did not make covers little of it; under ``MIN_PERFORMED_SHARE`` the
  run fails with that reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: a rig whose progress covered less of the commanded path than this did not perform the profile
MIN_PERFORMED_SHARE = 0.9
#: a rig at rest farther than this from the step's last target did not reach it (Grbl reports 3 decimals;
#: a stepper at 20 steps/deg resolves 0.05 deg)
ARRIVE_TOL_DEG = 0.5
#: how many legs ahead of the rig's progress a report is looked for on the path
SEARCH_LEGS = 64
#: a report matches the earliest leg within this of the nearest one (the path's first pass, not a later one)
MATCH_SLACK_DEG = 0.25


@dataclass(frozen=True)
class Commanded:
    """The legs sent, in order: start and end points (deg) [N, 3], planned start and end host times [N],
    and the step each belongs to [N]."""

    p0: NDArray[np.float64]
    p1: NDArray[np.float64]
    t0: NDArray[np.float64]
    t1: NDArray[np.float64]
    step: NDArray[np.int64]

    @property
    def lengths(self) -> NDArray[np.float64]:
        return np.asarray(np.linalg.norm(self.p1 - self.p0, axis=1), float)


def commanded(
    rows: list[tuple[float, float, tuple[float, float, float], int]], start: tuple[float, float, float]
) -> Commanded:
    """``rows``: (planned start, planned end, target, step index) per leg in the order sent; ``start``:
    where the rig stood before the first."""
    n = len(rows)
    p1 = np.array([r[2] for r in rows], float).reshape(n, 3)
    p0 = np.vstack([np.array(start, float).reshape(1, 3), p1[:-1]]) if n else p1.copy()
    return Commanded(
        p0,
        p1,
        np.array([r[0] for r in rows], float),
        np.array([r[1] for r in rows], float),
        np.array([r[3] for r in rows], np.int64),
    )


def command_at(cmd: Commanded, t: NDArray[np.float64]) -> NDArray[np.float64]:
    """The commanded position [M, 3] at host times ``t`` [M]: along the leg being run, held between legs."""
    # knots: each leg's (t0, p0) and (t1, p1); np.interp needs increasing times, ties keep the later knot
    tk = np.column_stack([cmd.t0, cmd.t1]).ravel()
    pk = np.stack([cmd.p0, cmd.p1], axis=1).reshape(-1, 3)
    tk = np.maximum.accumulate(tk)
    return np.stack([np.interp(t, tk, pk[:, i]) for i in range(3)], axis=-1)


def progress(cmd: Commanded, pos: NDArray[np.float64]) -> NDArray[np.float64]:
    """Arc length along the commanded path (deg) reached at each report [M], never decreasing."""
    seg = cmd.p1 - cmd.p0
    ln = cmd.lengths
    s_start = np.concatenate([[0.0], np.cumsum(ln)[:-1]]) if ln.size else np.zeros(0)
    out = np.zeros(len(pos))
    cur, best = 0, 0.0
    for i, p in enumerate(pos):
        j1 = min(len(ln), cur + SEARCH_LEGS)
        if j1 <= cur:
            out[i] = best
            continue
        d = seg[cur:j1]
        ll = ln[cur:j1]
        with np.errstate(invalid="ignore", divide="ignore"):
            u = np.where(
                ll > 1e-9, np.einsum("ij,ij->i", p - cmd.p0[cur:j1], d) / np.maximum(ll**2, 1e-18), 1.0
            )
        u = np.clip(u, 0.0, 1.0)
        if ll[0] > 1e-9:  # on the leg reached so far, only from where the rig already was: forward
            u[0] = max(u[0], min(1.0, (best - s_start[cur]) / ll[0]))
        near = cmd.p0[cur:j1] + u[:, None] * d
        dist = np.linalg.norm(near - p, axis=1)
        k = int(np.flatnonzero(dist <= dist.min() + MATCH_SLACK_DEG)[0])
        s = float(s_start[cur + k] + u[k] * ll[k])
        if s > best:
            best, cur = s, cur + k
        out[i] = best
    return out


def _reached_times(cmd: Commanded, t: NDArray[np.float64], prog: NDArray[np.float64]) -> NDArray[np.float64]:
    """Host time progress first passed each leg's end (NaN: never), interpolated between reports."""
    s_end = np.cumsum(cmd.lengths)
    out = np.full(s_end.size, math.nan)
    if not t.size:
        return out
    for k, s in enumerate(s_end):
        target = s - min(ARRIVE_TOL_DEG, 0.5 * float(cmd.lengths[k]) if cmd.lengths[k] > 0 else 0.0)
        i = int(np.searchsorted(prog, target - 1e-9))
        if i >= prog.size:
            continue
        if i == 0 or prog[i] == prog[i - 1]:
            out[k] = t[i]
        else:
            w = (target - prog[i - 1]) / (prog[i] - prog[i - 1])
            out[k] = t[i - 1] + min(max(w, 0.0), 1.0) * (t[i] - t[i - 1])
    return out


def following(
    cmd: Commanded,
    t: NDArray[np.float64],
    pos: NDArray[np.float64],
    steps: list[dict[str, Any]],
) -> dict[str, Any]:
    """The report's ``following`` section: totals and one row per step (see the module's docstring).
    ``t`` [M] and ``pos`` [M, 3]: the rig's reports; ``steps``: segments.json's rows."""
    total = float(cmd.lengths.sum())
    out: dict[str, Any] = {
        "commanded_deg": total,
        "performed_deg": 0.0,
        "performed_share": None,
        "slip_s": {"max": None, "end": None},
        "error_deg": {"peak": None, "rms": None},
        "steps": [],
    }
    if not len(cmd.t0) or not t.size:
        return out
    m = t >= cmd.t0[0] - 0.5  # from just before the first move
    t, pos = t[m], pos[m]
    prog = progress(cmd, pos)
    performed = float(prog[-1]) if prog.size else 0.0
    out["performed_deg"] = performed
    out["performed_share"] = performed / total if total > 1e-9 else 1.0
    slip = _reached_times(cmd, t, prog) - cmd.t1
    err = np.linalg.norm(pos - command_at(cmd, t), axis=1) if t.size else np.zeros(0)
    if err.size:
        out["error_deg"] = {"peak": float(err.max()), "rms": float(np.sqrt(np.mean(err**2)))}
    if np.any(np.isfinite(slip)):
        out["slip_s"] = {"max": float(np.nanmax(slip)), "end": _last_finite(slip)}
    for seg in steps:
        idx = seg.get("index")
        legs = np.flatnonzero(cmd.step == idx) if isinstance(idx, int) else np.zeros(0, np.int64)
        if not legs.size:
            continue
        s0, s1 = seg.get("t_start"), seg.get("t_end")
        row: dict[str, Any] = {
            "index": idx,
            "name": seg.get("name"),
            "legs": int(legs.size),
            "commanded_deg": float(cmd.lengths[legs].sum()),
            "slip_end_s": None,
            "slip_max_s": None,
            "error_peak_deg": None,
            "error_rms_deg": None,
        }
        sl = slip[legs]
        if np.any(np.isfinite(sl)):
            row["slip_end_s"], row["slip_max_s"] = _last_finite(sl), float(np.nanmax(sl))
        if isinstance(s0, int | float) and isinstance(s1, int | float):
            w = (t >= s0) & (t <= s1)
            if np.any(w):
                row["error_peak_deg"] = float(err[w].max())
                row["error_rms_deg"] = float(np.sqrt(np.mean(err[w] ** 2)))
        out["steps"].append(row)
    return out


def _last_finite(v: NDArray[np.float64]) -> float | None:
    f = v[np.isfinite(v)]
    return float(f[-1]) if f.size else None


def not_performed(fol: dict[str, Any]) -> str | None:
    """The reason a run whose rig did not perform the profile fails, or None."""
    share = fol.get("performed_share")
    if share is None or share >= MIN_PERFORMED_SHARE:
        return None
    return (
        f"the rig performed {100 * share:.0f} % of the commanded travel ({fol['performed_deg']:.1f} of "
        f"{fol['commanded_deg']:.1f} deg; at least {100 * MIN_PERFORMED_SHARE:.0f} % needed): it did not "
        "follow the profile"
    )
