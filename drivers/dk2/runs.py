"""The vectorised half of :class:`riftd.drivers.dk2.stream.SampleStream`: runs of ordinary DK2 reports.

A *run* is a stretch of valid tracker reports (id 11) each of which is the exact successor of the one
before it: the counter goes on by the previous report's sample count, the timestamp moves forward by at
most ``RUN_MAX_DT_US``. Within a run nothing can be an anomaly, so the unwrapped timeline, the counters
and the per-sample records are cumulative sums over the decoded columns (``vectorized.TRACKER_DTYPE``).
:func:`find_runs` marks the rows that continue a run; :func:`expand_run` turns one run into samples and
reports with the same values the scalar path gives report by report (docs/dk2-protocol.md §2.3, §7).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from riftd.drivers.dk2.codec import MalformedReport, TrackerReport, decode_report
from riftd.drivers.dk2.fields import Vec3

from riftd.core.sensor import REPORT_DTYPE, SAMPLE_DTYPE, Records, SampleBatch

RUN_MAX_DT_US = 16_000_000  # reports this close need no timestamp help to unwrap the counter
IN_IDS = (TrackerReport.REPORT_ID, 1)  # DK2 and DK1-format IN reports

Ints = NDArray[np.int64]


@dataclass(slots=True)
class LastReport:
    """Raw and unwrapped fields of the last accepted report. ``fmt``: 11 (DK2 format) or 1 (DK1
    format); the frame and tracking timestamps (``fts``, ``tts``) exist only in the DK2 format."""

    fmt: int
    n: int
    sc_raw: int
    sc_u: int
    ts_u: int
    t_host: float
    ts_raw: int = 0
    fts_raw: int = 0
    fts_u: int = 0
    tts_raw: int = 0
    tts_u: int = 0


@dataclass(frozen=True)
class Deltas:
    """Signed 32-bit steps of the sample, frame and tracking timestamps, each row from the previous
    valid row (the first from the stream's last report when the block continues it), (N,) each."""

    ts: Ints
    fts: Ints
    tts: Ints

    def rows(self, i: int, j: int) -> Deltas:
        return Deltas(self.ts[i:j], self.fts[i:j], self.tts[i:j])


@dataclass(frozen=True)
class Run:
    """One run expanded: its batch, the stream's new last report and (raw, unwrapped) frame and
    tracking counters, and how many samples the averaged slots folded in."""

    batch: SampleBatch
    last: LastReport
    fc: tuple[int, int]
    tc: tuple[int, int]
    averaged_samples: int


def s32(v: int) -> int:
    v &= 0xFFFFFFFF
    return v - (1 << 32) if v & 0x80000000 else v


def slot0_offset_us(n: int) -> int:
    """How long before SampleTimestamp slot 0 lies: 0, 1 ms, or the midpoint of the averaged samples."""
    return 0 if n == 1 else 1000 if n == 2 else 500 * n


def _slot0_offset_us_array(n: Ints) -> Ints:
    return np.where(n == 1, 0, np.where(n == 2, 1000, 500 * n))


def _s32_steps(v: Ints, prev0: int) -> Ints:
    prev = np.empty_like(v)
    prev[0] = prev0
    prev[1:] = v[:-1]
    steps: Ints = ((v - prev + (1 << 31)) & 0xFFFFFFFF) - (1 << 31)
    return steps


def find_runs(
    d: NDArray[np.void], ok: NDArray[np.bool_], last: LastReport | None
) -> tuple[NDArray[np.bool_], Deltas]:
    """Which rows of a decoded block (``TRACKER_DTYPE``, (N,)) are ordinary successors of the valid row
    before them, and the timestamp steps. ``last``: the stream's last report when the block continues
    it (a DK2-format report, no reset or splice pending), else None: then no row continues a run
    from before the block."""
    m = len(d)
    idx = np.flatnonzero(ok)
    run = np.zeros(m, bool)
    deltas = Deltas(np.zeros(m, np.int64), np.zeros(m, np.int64), np.zeros(m, np.int64))
    if not len(idx):
        return run, deltas
    sel = slice(None) if len(idx) == m else idx  # the common case: no gathers
    for out, col, prev0 in (
        (deltas.ts, "timestamp_us", last.ts_raw if last is not None else 0),
        (deltas.fts, "frame_timestamp_us", last.fts_raw if last is not None else 0),
        (deltas.tts, "tracking_timestamp_us", last.tts_raw if last is not None else 0),
    ):
        out[sel] = _s32_steps(d[col][sel].astype(np.int64), prev0)
    scv = d["sample_count"].astype(np.int64)[sel]
    nv = d["num_samples"].astype(np.int64)[sel]
    expect = np.empty_like(scv)
    expect[0] = last.sc_raw + last.n if last is not None else 0
    expect[1:] = scv[:-1] + nv[:-1]
    dts = deltas.ts[sel]
    run[sel] = (dts > 0) & (dts <= RUN_MAX_DT_US) & (scv == (expect & 0xFFFF))
    run[idx[0]] &= last is not None
    return run, deltas


def _u16_steps(prev_raw: int, raw: NDArray[np.uint16]) -> Ints:
    """Unsigned 16-bit steps of a counter that only counts up, starting from ``prev_raw``."""
    v = raw.astype(np.int64)
    steps = np.empty(len(v), np.int64)
    steps[0] = v[0] - prev_raw
    steps[1:] = v[1:] - v[:-1]
    return steps & 0xFFFF


def _samples(
    d: NDArray[np.void], t_host: NDArray[np.float64], n: Ints, sc_u: Ints, ts_u: Ints, t0: int
) -> Records:
    """Slot 0 of every report and slot 1 of those with n >= 2, in time order."""
    m = len(d)
    two = n >= 2
    if two.any():
        keep = np.empty((m, 2), bool)
        keep[:, 0], keep[:, 1] = True, two
        flat = np.flatnonzero(keep.reshape(-1))
        r, second = flat >> 1, (flat & 1).astype(bool)
    else:
        r, second = np.arange(m), np.zeros(m, bool)
    nr = n[r]
    t_us = ts_u[r] - np.where(second, 0, _slot0_offset_us_array(nr))
    out = np.empty(len(r), SAMPLE_DTYPE)
    out["t_device_s"] = (t_us - t0) / 1e6
    out["t_host_s"] = t_host[r]
    out["sample_count"] = sc_u[r] + np.where(second, nr - 1, 0)
    slot = second.view(np.uint8)
    out["accel"] = d["accel"][r, slot]
    out["gyro"] = d["gyro"][r, slot]
    out["mag"] = d["mag"][r]
    out["temperature_c"] = d["temperature_c"][r]
    out["averaged"] = (nr > 2) & ~second
    return out


def expand_run(
    d: NDArray[np.void],
    t_host: NDArray[np.float64],
    n: Ints,
    deltas: Deltas,
    last: LastReport,
    t0: int,
    fc: tuple[int, int],
    tc: tuple[int, int],
) -> Run:
    """A run of ordinary DK2 reports (``d``: (M,) decoded rows, each the exact successor of the one
    before; the first of ``last``), on the stream's timeline that starts at device time ``t0`` (us)."""
    m = len(d)
    ts_u = last.ts_u + np.cumsum(deltas.ts)
    fts_u = last.fts_u + np.cumsum(deltas.fts)
    tts_u = last.tts_u + np.cumsum(deltas.tts)
    sc_u = np.empty(m, np.int64)
    sc_u[0] = last.sc_u + last.n
    np.cumsum(n[:-1], out=sc_u[1:])
    sc_u[1:] += sc_u[0]
    fc_u = fc[1] + np.cumsum(_u16_steps(fc[0], d["frame_count"]))
    tc_u = tc[1] + np.cumsum(_u16_steps(tc[0], d["tracking_count"]))

    rep = np.empty(m, REPORT_DTYPE)
    rep["t_host_s"] = t_host
    rep["t_device_s"] = (ts_u - t0) / 1e6
    rep["sample_count"] = sc_u
    rep["num_samples"] = n
    rep["last_command_id"] = d["command_id"]
    rep["frame_count"] = fc_u
    rep["frame_t_device_s"] = (fts_u - t0) / 1e6
    rep["frame_id"] = d["frame_id"]
    rep["tracking_pattern"] = d["tracking_pattern"]
    rep["tracking_count"] = tc_u
    rep["tracking_t_device_s"] = (tts_u - t0) / 1e6

    e = d[-1]
    new_last = LastReport(
        fmt=11,
        n=int(n[-1]),
        sc_raw=int(e["sample_count"]),
        sc_u=int(sc_u[-1]),
        ts_raw=int(e["timestamp_us"]),
        ts_u=int(ts_u[-1]),
        fts_raw=int(e["frame_timestamp_us"]),
        fts_u=int(fts_u[-1]),
        tts_raw=int(e["tracking_timestamp_us"]),
        tts_u=int(tts_u[-1]),
        t_host=float(t_host[-1]),
    )
    return Run(
        batch=SampleBatch(_samples(d, t_host, n, sc_u, ts_u, t0), rep),
        last=new_last,
        fc=(int(e["frame_count"]), int(fc_u[-1])),
        tc=(int(e["tracking_count"]), int(tc_u[-1])),
        averaged_samples=int((n[n > 2] - 1).sum()),
    )


def prev_valid(ok: NDArray[np.bool_], i: int) -> int:
    """Index of the last valid row before ``i`` (-1 if none). Only called at run starts."""
    j = i - 1
    while j >= 0 and not ok[j]:
        j -= 1
    return j


def _vec3(v: list[float]) -> Vec3:
    return (float(v[0]), float(v[1]), float(v[2]))


def row_report(row: np.void) -> TrackerReport:
    """A TrackerReport from one decoded row (same values as the scalar decoder would give)."""
    accel: list[list[float]] = row["accel"].tolist()
    gyro: list[list[float]] = row["gyro"].tolist()
    return TrackerReport(
        command_id=int(row["command_id"]),
        num_samples=int(row["num_samples"]),
        sample_count=int(row["sample_count"]),
        temperature_c=float(row["temperature_c"]),
        timestamp_us=int(row["timestamp_us"]),
        accel=(_vec3(accel[0]), _vec3(accel[1])),
        gyro=(_vec3(gyro[0]), _vec3(gyro[1])),
        mag=_vec3(row["mag"].tolist()),
        frame_count=int(row["frame_count"]),
        frame_timestamp_us=int(row["frame_timestamp_us"]),
        frame_id=int(row["frame_id"]),
        tracking_pattern=int(row["tracking_pattern"]),
        tracking_count=int(row["tracking_count"]),
        tracking_timestamp_us=int(row["tracking_timestamp_us"]),
    )


def error_detail(kind: str, row: NDArray[np.uint8], length: int) -> str:
    """The same message the scalar path would log for this row."""
    try:
        data = row.tobytes()[:length]
        if len(data) and data[0] not in IN_IDS:
            return f"report id {data[0]} is not an IN report (1 or 11)"
        decode_report(data)
    except MalformedReport as e:
        return e.detail
    return kind
