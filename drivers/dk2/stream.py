"""IN reports -> per-sample records on one unwrapped device timeline, with every anomaly counted.

Rules (docs/dk2-protocol.md §2.3, §7):

* Device time. The 32-bit us SampleTimestamp (newest sample of a report) is unwrapped by accumulating the
  signed 32-bit difference to the previous accepted report. Frame and tracking timestamps share that
  clock: they are anchored to the sample timestamp once, ``ts + s32(frame_ts - ts)``, then unwrapped the
  same way. FrameCount and TrackingCount only count up and are unwrapped with unsigned 16-bit deltas.
  ``t_device_s`` is seconds since the stream's first emitted sample.
* Sample counter. The 16-bit SampleCount is unwrapped with help from the timestamp: of all values
  congruent to it mod 2^16, the one that best fits the elapsed microseconds is taken, so that even a stall
  longer than one counter wrap (65.5 s) counts the right number of lost samples.
* Expansion. With n <= 2 samples, sample i is at SampleTimestamp - (n-1-i) ms. With n > 2, slot 0 is the
  firmware's average of the first n-1 samples; it is emitted once, ``averaged=True``, carrying the counter
  of the first sample it folds in and the *midpoint* time of the samples it averages
  (SampleTimestamp - n/2 ms): an average over a window estimates the signal at the window centre, and a
  fusion filter integrating from there sees the full n ms between the reports. Slot 1 is the newest sample.
  ``averaged_samples`` counts the n-1 samples folded in: they reached the host inside the average, so they
  are not dropped. ``dropped_samples`` counts only samples that reached the host neither individually nor
  inside an average: counter gaps, including the 254 cap (the FW then discards the average and advances
  SampleCount). DK1-format reports (id 1, 3 slots, ms counter) follow the same rules with slot 0 averaging
  n-2 samples when n > 3.
* Format. A DK2 switches to the DK1 format only when told (feature report 8, which riftd never sends), and
  then every report changes. So the stream's format is DK2 until ``FORMAT_SWITCH_AFTER`` reports in a row
  (malformed ones aside) are of the other format: only then does it switch, resync, and deliver the held
  reports. A shorter run of foreign-format reports is counted (``foreign_format_reports``), logged, and
  leaves the counters and the device timeline exactly as if it were absent.
* Anomalies, each counted in ``stats`` and logged through ``log(kind, message)`` (rate limited there):
  malformed reports (``MalformedReport`` kinds) are skipped; a report with the same counter and
  timestamp as the last accepted one is a duplicate; one that is older (timestamp or counter going back)
  is out of order and skipped. 8 out-of-order reports in a row mean the device restarted (a single stale
  report must not move the timeline, so one report is never enough): the stream *resyncs*, continuing its
  timeline from the last sample plus the host time elapsed (at least n ms), and counts a gap. After
  ``reset()`` (a reconnect) the first report resyncs at once unless its clock agrees with the host time.
  ``splice()`` (a replay looping back to the start of its capture) is announced, not an anomaly: the next
  report continues the timeline from the host time and the counter from the last sample, counting nothing.
* Counting identity (without resyncs): samples - averaged slots + averaged_samples + dropped_samples ==
  counter span of the accepted reports.
  A reordered report is counted as out of order and, at its successor, as a gap.

``feed_array`` decodes whole arrays with :mod:`.vectorized` and handles runs of ordinary reports with numpy;
everything else goes through the same per-report step as ``feed``, so both give identical output and stats.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray
from riftd.drivers.dk2.codec import Dk1Report, MalformedReport, TrackerReport, decode_report
from riftd.drivers.dk2.runs import (
    IN_IDS,
    Deltas,
    LastReport,
    error_detail,
    expand_run,
    find_runs,
    prev_valid,
    row_report,
    s32,
    slot0_offset_us,
)
from riftd.drivers.dk2.vectorized import ERR_WRONG_ID, ERROR_KINDS, as_report_array, decode_tracker_array

from riftd.core.logs import RateLimitedLog
from riftd.core.sensor import REPORT_DTYPE, SAMPLE_DTYPE, SampleBatch, StreamStats

LogFn = Callable[[str, str], None]

RESYNC_AFTER_OUT_OF_ORDER = 8  # this many out-of-order reports in a row mean the device restarted
FORMAT_SWITCH_AFTER = 8  # this many other-format reports in a row mean the device really switched format
_MAX_HOST_GAP_S = 3600.0  # cap on the host time a resync may add (host clocks can be garbage)
_BLOCK = 4096  # feed_array works in blocks this size: the intermediates stay in cache
#: feed_array decodes this many reports or fewer one by one (same output, see feed_array): a live or
#: real-time replay read holds one report per millisecond, and the vectorised decoder's fixed cost, ~60
#: numpy calls, is ten times the scalar decoder's per report.
SCALAR_MAX = 8


def _s16(v: int) -> int:
    v &= 0xFFFF
    return v - (1 << 16) if v & 0x8000 else v


class SampleStream:
    """Turns DK2 (and DK1-format) IN reports into ``SampleBatch`` objects; see the module docstring."""

    def __init__(self, log: LogFn | None = None):
        self._log: LogFn = log if log is not None else RateLimitedLog(logging.getLogger("riftd.drivers"))
        self._stats = StreamStats()
        self._last: LastReport | None = None
        self._t0_us: int | None = None  # unwrapped device time of the first emitted sample
        self._end_us = 0  # time of the newest emitted sample
        self._fc: tuple[int, int] | None = None  # (raw, unwrapped) frame / tracking counters
        self._tc: tuple[int, int] | None = None
        self._after_reset = False
        self._ooo_run = 0
        self._splice = False
        self._fmt = TrackerReport.REPORT_ID  # the stream's format; see the module docstring
        self._held: list[tuple[TrackerReport | Dk1Report, float]] = []  # foreign reports in a row
        self._out_samples: list[tuple[object, ...]] = []
        self._out_reports: list[tuple[object, ...]] = []

    @property
    def stats(self) -> StreamStats:
        return self._stats

    def stats_snapshot(self) -> StreamStats:
        """A copy of ``stats`` a source can hand out: later reports do not change it (nor its dict)."""
        s = self._stats
        return dataclasses.replace(s, malformed_by_kind=dict(s.malformed_by_kind))

    def reset(self) -> None:
        """Call after a reconnect. Counters and the timeline are kept; the next report continues the
        timeline if its clock is consistent with the host time elapsed, otherwise the stream resyncs."""
        self._after_reset = self._last is not None
        self._ooo_run = 0

    def splice(self) -> None:
        """Call when the next report starts the same capture again (replay loop): it is placed right after
        the last sample (by host time, at least its own length later) with the counter continuing, and
        nothing is counted as out of order, gap or resync."""
        self._splice = self._last is not None
        self._ooo_run = 0
        self._held.clear()

    # ------------------------------------------------------------------------------------------- scalar

    def feed(self, data: bytes | bytearray | memoryview, t_host_s: float) -> SampleBatch:
        """Decode one IN report and return its samples (empty if it was skipped; see ``stats``)."""
        self._step_bytes(data, float(t_host_s))
        return self._flush()

    def _step_bytes(self, data: bytes | bytearray | memoryview, t_host: float) -> None:
        try:
            if len(data) and data[0] not in IN_IDS:
                raise MalformedReport("wrong_id", f"report id {data[0]} is not an IN report (1 or 11)")
            rep = decode_report(data)
        except MalformedReport as e:
            self._malformed(e.kind, e.detail)
            return
        assert isinstance(rep, TrackerReport | Dk1Report)  # the ids checked above
        self._step_report(rep, t_host)

    def _step_report(self, rep: TrackerReport | Dk1Report, t_host: float) -> None:
        fmt = TrackerReport.REPORT_ID if isinstance(rep, TrackerReport) else Dk1Report.REPORT_ID
        if fmt != self._fmt:
            self._foreign(rep, t_host)
            return
        self._held.clear()  # a report of the stream's own format ends a run of foreign ones
        self._step_decoded(rep, t_host)

    def _step_decoded(self, rep: TrackerReport | Dk1Report, t_host: float) -> None:
        if self._splice:
            self._step_splice(rep, t_host)
        elif isinstance(rep, TrackerReport):
            self._step_dk2(rep, t_host)
        else:
            self._step_dk1(rep, t_host)

    def _step_splice(self, rep: TrackerReport | Dk1Report, t_host: float) -> None:
        last = self._last
        assert last is not None  # splice() arms only once a report was accepted
        self._splice = self._after_reset = False
        ts_u = self._end_us + max(1000 * rep.num_samples, self._host_dt_us(t_host))
        sc_u = last.sc_u + last.n
        if isinstance(rep, TrackerReport):
            # vsync and camera counters continue where they were: no frame is claimed across the splice
            if self._fc is not None and self._tc is not None:
                self._fc, self._tc = (rep.frame_count, self._fc[1]), (rep.tracking_count, self._tc[1])
            fts_u = ts_u + s32(rep.frame_timestamp_us - rep.timestamp_us)
            tts_u = ts_u + s32(rep.tracking_timestamp_us - rep.timestamp_us)
            self._accept_dk2(rep, t_host, sc_u, ts_u, fts_u, tts_u)
        else:
            self._accept_dk1(rep, t_host, sc_u, ts_u)

    def _foreign(self, rep: TrackerReport | Dk1Report, t_host: float) -> None:
        """Hold a report of the other format; at FORMAT_SWITCH_AFTER in a row, switch and deliver them."""
        st = self._stats
        st.foreign_format_reports += 1
        self._held.append((rep, t_host))
        if len(self._held) < FORMAT_SWITCH_AFTER:
            name, own = ("DK2", "DK1") if isinstance(rep, TrackerReport) else ("DK1", "DK2")
            self._log("foreign_format", f"skipped {name}-format IN report in a {own}-format stream")
            return
        held, self._held = self._held, []
        st.foreign_format_reports -= len(held)  # delivered after all
        self._fmt = TrackerReport.REPORT_ID if isinstance(rep, TrackerReport) else Dk1Report.REPORT_ID
        for r, t in held:
            self._step_decoded(r, t)

    def _malformed(self, kind: str, detail: str) -> None:
        st = self._stats
        st.malformed_reports += 1
        st.malformed_by_kind[kind] = st.malformed_by_kind.get(kind, 0) + 1
        self._log(f"malformed:{kind}", f"skipped malformed IN report: {detail}")

    def _host_dt_us(self, t_host: float) -> int:
        """Host time since the last accepted report, in us; 0 if unknown or negative, capped at an hour."""
        last = self._last
        dt = t_host - last.t_host if last is not None else 0.0
        return round(min(dt, _MAX_HOST_GAP_S) * 1e6) if math.isfinite(dt) and dt > 0 else 0

    def _skip_older(self, what: str) -> bool:
        """Count an out-of-order report; True if the run is long enough to resync on it instead."""
        if self._ooo_run + 1 >= RESYNC_AFTER_OUT_OF_ORDER:
            return True
        self._ooo_run += 1
        self._stats.out_of_order_reports += 1
        self._log("out_of_order", f"skipped out-of-order IN report ({what})")
        return False

    def _skip_duplicate(self) -> None:
        """The same report again (same clock and counter): the device is alive, so not a restart."""
        self._ooo_run = 0
        self._stats.duplicate_reports += 1
        self._log("duplicate", "skipped duplicate IN report")

    def _count_gap(self, gap: int, end_sc: int) -> None:
        """``gap`` samples the counter says came after sample ``end_sc`` - 1 but never arrived."""
        if gap:
            self._stats.dropped_samples += gap
            self._stats.gaps += 1
            self._log("gap", f"{gap} samples lost before sample {end_sc + gap}")

    def _resync_log(self, why: str) -> None:
        self._stats.gaps += 1
        self._log("resync", f"device clock discontinuity ({why}): timeline continued from host time")

    def _step_dk2(self, r: TrackerReport, t_host: float) -> None:
        last, n = self._last, r.num_samples
        resync = ""
        if last is not None and last.fmt == 11:
            d_ts = s32(r.timestamp_us - last.ts_raw)
            end_sc = last.sc_u + last.n
            delta0 = (r.sample_count - last.sc_raw - last.n) & 0xFFFF  # raw: a splice may shift sc_u
            m = (d_ts - 1000 * (n + delta0) + 32_768_000) // 65_536_000  # counter wraps the clock implies
            gap = delta0 + 65536 * m
            if d_ts == 0 and r.sample_count == last.sc_raw:  # the old clock is alive: not a restart
                self._skip_duplicate()
                return
            if self._after_reset and (d_ts <= 0 or gap < 0 or abs(d_ts - self._host_dt_us(t_host)) > 1e6):
                resync = "after reconnect"
            elif d_ts <= 0 or gap < 0:
                if self._skip_older("timestamp went back" if d_ts <= 0 else "counter went back"):
                    resync = "clock went back repeatedly"
                else:
                    return
            if not resync:
                self._count_gap(gap, end_sc)
                ts_u = last.ts_u + d_ts
                fts_u = last.fts_u + s32(r.frame_timestamp_us - last.fts_raw)
                tts_u = last.tts_u + s32(r.tracking_timestamp_us - last.tts_raw)
                self._accept_dk2(r, t_host, end_sc + gap, ts_u, fts_u, tts_u)
                return
        elif last is not None:
            resync = "stream format changed"
        if last is None:  # the stream's first report
            ts_u, sc_u = r.timestamp_us, r.sample_count
            self._t0_us = ts_u - slot0_offset_us(n)
        else:
            self._resync_log(resync)
            ts_u = self._end_us + max(1000 * n, self._host_dt_us(t_host))
            end_sc = last.sc_u + last.n
            sc_u = end_sc + ((r.sample_count - end_sc) & 0xFFFF)
        fts_u = ts_u + s32(r.frame_timestamp_us - r.timestamp_us)
        tts_u = ts_u + s32(r.tracking_timestamp_us - r.timestamp_us)
        self._accept_dk2(r, t_host, sc_u, ts_u, fts_u, tts_u)

    def _count_up(self, prev: tuple[int, int] | None, raw: int) -> int:
        return raw if prev is None else prev[1] + ((raw - prev[0]) & 0xFFFF)

    def _accept_dk2(
        self, r: TrackerReport, t_host: float, sc_u: int, ts_u: int, fts_u: int, tts_u: int
    ) -> None:
        n, t0 = r.num_samples, self._t0_us
        assert t0 is not None  # set by the stream's first report, before any is accepted
        fc_u = self._count_up(self._fc, r.frame_count)
        tc_u = self._count_up(self._tc, r.tracking_count)
        self._fc, self._tc = (r.frame_count, fc_u), (r.tracking_count, tc_u)
        self._last = LastReport(
            fmt=11,
            n=n,
            sc_raw=r.sample_count,
            sc_u=sc_u,
            ts_raw=r.timestamp_us,
            ts_u=ts_u,
            fts_raw=r.frame_timestamp_us,
            fts_u=fts_u,
            tts_raw=r.tracking_timestamp_us,
            tts_u=tts_u,
            t_host=t_host,
        )
        self._after_reset, self._ooo_run, self._end_us = False, 0, ts_u
        rec = self._out_samples.append
        rec(
            (
                (ts_u - slot0_offset_us(n) - t0) / 1e6,
                t_host,
                sc_u,
                r.accel[0],
                r.gyro[0],
                r.mag,
                r.temperature_c,
                n > 2,
            )
        )
        if n >= 2:
            rec(
                (
                    (ts_u - t0) / 1e6,
                    t_host,
                    sc_u + n - 1,
                    r.accel[1],
                    r.gyro[1],
                    r.mag,
                    r.temperature_c,
                    False,
                )
            )
        self._out_reports.append(
            (
                t_host,
                (ts_u - t0) / 1e6,
                sc_u,
                n,
                r.command_id,
                fc_u,
                (fts_u - t0) / 1e6,
                r.frame_id,
                r.tracking_pattern,
                tc_u,
                (tts_u - t0) / 1e6,
            )
        )
        self._count_accepted(n, 2)

    def _count_accepted(self, n: int, slots: int) -> None:
        st = self._stats
        st.reports += 1
        if n > slots:
            st.samples += slots
            st.averaged_samples += n - slots + 1
        else:
            st.samples += n

    def _step_dk1(self, r: Dk1Report, t_host: float) -> None:
        """DK1 format: the only clock is the 16-bit sample number of the first sample (1 kHz)."""
        last, n = self._last, r.num_samples
        resync = ""
        if last is not None and last.fmt == 1:
            end_sc = last.sc_u + last.n
            d = _s16(r.timestamp_ms - last.sc_raw)
            gap = _s16(r.timestamp_ms - last.sc_raw - last.n)
            if d == 0 and n == last.n:
                self._skip_duplicate()
                return
            if self._after_reset and (d <= 0 or gap < 0):
                resync = "after reconnect"
            elif d <= 0 or gap < 0:
                if self._skip_older("DK1 counter went back"):
                    resync = "DK1 counter went back repeatedly"
                else:
                    return
            if not resync:
                self._count_gap(gap, end_sc)
                self._accept_dk1(r, t_host, end_sc + gap, last.ts_u + 1000 * (gap + n))
                return
        elif last is not None:
            resync = "stream format changed"
        if last is None:
            sc_u = r.timestamp_ms
            ts_u = 1000 * (sc_u + n - 1)
            self._t0_us = ts_u - _dk1_slot_offsets_us(n)[0]
        else:
            self._resync_log(resync)
            end_sc = last.sc_u + last.n
            sc_u = end_sc + ((r.timestamp_ms - end_sc) & 0xFFFF)
            ts_u = self._end_us + max(1000 * n, self._host_dt_us(t_host))
        self._accept_dk1(r, t_host, sc_u, ts_u)

    def _accept_dk1(self, r: Dk1Report, t_host: float, sc_u: int, ts_u: int) -> None:
        n, t0 = r.num_samples, self._t0_us
        assert t0 is not None  # set by the stream's first report, before any is accepted
        self._last = LastReport(fmt=1, n=n, sc_raw=r.timestamp_ms, sc_u=sc_u, ts_u=ts_u, t_host=t_host)
        self._after_reset, self._ooo_run, self._end_us = False, 0, ts_u
        offsets = _dk1_slot_offsets_us(n)
        counts = (sc_u, sc_u + n - 2, sc_u + n - 1) if n > 3 else (sc_u, sc_u + 1, sc_u + 2)
        for i, off in enumerate(offsets):
            self._out_samples.append(
                (
                    (ts_u - off - t0) / 1e6,
                    t_host,
                    counts[i],
                    r.accel[i],
                    r.gyro[i],
                    r.mag,
                    r.temperature_c,
                    n > 3 and i == 0,
                )
            )
        nan = math.nan
        self._out_reports.append((t_host, (ts_u - t0) / 1e6, sc_u, n, r.command_id, 0, nan, 0, 0, 0, nan))
        self._count_accepted(n, 3)

    def _flush(self) -> SampleBatch:
        batch = SampleBatch(
            np.array(self._out_samples, SAMPLE_DTYPE), np.array(self._out_reports, REPORT_DTYPE)
        )
        self._out_samples, self._out_reports = [], []
        return batch

    # --------------------------------------------------------------------------------------- vectorized

    def feed_array(self, buf: NDArray[np.uint8] | list[bytes], t_host_s: ArrayLike) -> SampleBatch:
        """Many IN reports at once: ``uint8 [N, 64]`` (or a list of byte strings) with host times ``[N]``.

        Same output and stats as calling ``feed`` on each report in order.
        """
        t_host = np.asarray(t_host_s, np.float64).reshape(-1)
        if len(t_host) != len(buf):
            raise ValueError(f"{len(buf)} reports but {len(t_host)} host times")
        if len(buf) <= SCALAR_MAX:
            rows = buf if isinstance(buf, list) else [r.tobytes() for r in as_report_array(buf)[0]]
            for data, t in zip(rows, t_host.tolist(), strict=True):
                self._step_bytes(data, t)
            return self._flush()
        arr, lengths = as_report_array(buf)
        if len(arr) <= _BLOCK:
            return self._feed_block(arr, lengths, t_host)
        parts = [
            self._feed_block(arr[i : i + _BLOCK], lengths[i : i + _BLOCK], t_host[i : i + _BLOCK])
            for i in range(0, len(arr), _BLOCK)
        ]
        return SampleBatch(
            np.concatenate([p.samples for p in parts]), np.concatenate([p.reports for p in parts])
        )

    def _feed_block(
        self, arr: NDArray[np.uint8], lengths: NDArray[np.int64], t_host: NDArray[np.float64]
    ) -> SampleBatch:
        if len(arr) == 0:
            return SampleBatch.empty()
        d = decode_tracker_array(arr, lengths)
        ok = d["error"] == 0
        n = d["num_samples"].astype(np.int64)
        # Each valid row compared with the previous valid row (the first one with the stream's last
        # accepted report, if that is a DK2 report): is it an ordinary successor?
        last = self._last
        chain = (
            last is not None
            and last.fmt == 11
            and self._fmt == 11
            and not (self._after_reset or self._splice)
        )
        run, deltas = find_runs(d, ok, last if chain else None)
        # Rows that break a run: everything not an ordinary successor (malformed, DK1, anomalies, firsts).
        breaks = np.flatnonzero(~run)
        chunks: list[SampleBatch] = []
        i, total, last_row = 0, len(arr), -1
        while i < total:
            if run[i] and last_row == prev_valid(ok, i):
                k = np.searchsorted(breaks, i, side="right")
                j = int(breaks[k]) if k < len(breaks) else total
                if self._out_samples or self._out_reports:
                    chunks.append(self._flush())
                chunks.append(self._run_dk2(d[i:j], t_host[i:j], n[i:j], deltas.rows(i, j)))
                last_row, i = j - 1, j
                continue
            if ok[i]:
                before = self._stats.reports
                self._step_report(row_report(d[i]), float(t_host[i]))
                if self._stats.reports != before:
                    last_row = i
            elif d["error"][i] == ERR_WRONG_ID and arr[i, 0] == Dk1Report.REPORT_ID:  # a DK1-format report
                before = self._stats.reports
                self._step_bytes(arr[i].tobytes()[: lengths[i]], float(t_host[i]))
                if self._stats.reports != before:
                    last_row = -2  # the DK2 state is no longer the previous row's
            else:
                kind = ERROR_KINDS[d["error"][i]]
                self._malformed(kind, error_detail(kind, arr[i], int(lengths[i])))
            i += 1
        chunks.append(self._flush())
        chunks = [c for c in chunks if len(c.reports)] or chunks[-1:]
        if len(chunks) == 1:
            return chunks[0]
        return SampleBatch(
            np.concatenate([c.samples for c in chunks]), np.concatenate([c.reports for c in chunks])
        )

    def _run_dk2(
        self, d: NDArray[np.void], t_host: NDArray[np.float64], n: NDArray[np.int64], deltas: Deltas
    ) -> SampleBatch:
        """A run of ordinary DK2 reports, each the exact successor of the one before (no gap, no anomaly)."""
        last, t0, fc, tc = self._last, self._t0_us, self._fc, self._tc
        # A run only starts after an accepted DK2 report, which set all four.
        assert last is not None and t0 is not None and fc is not None and tc is not None
        run = expand_run(d, t_host, n, deltas, last, t0, fc, tc)
        st = self._stats
        st.reports += len(d)
        st.samples += len(run.batch.samples)
        st.averaged_samples += run.averaged_samples
        self._held.clear()
        self._fc, self._tc, self._last = run.fc, run.tc, run.last
        self._ooo_run, self._end_us = 0, run.last.ts_u
        return run.batch


def _dk1_slot_offsets_us(n: int) -> tuple[int, ...]:
    """Offsets before the newest sample of DK1 slots 0..n-1; for n > 3 slot 0 averages n-2 samples."""
    if n <= 3:
        return tuple(1000 * (n - 1 - i) for i in range(n))
    return (500 * (n + 1), 1000, 0)  # samples 0..n-3 lie (n-1-k) ms back; their mean is (n+1)/2 ms
