"""Motion-to-photon latency from the DK2's built-in latency tester (FrameID), and host<->device clock mapping.

How it works (docs/dk2-protocol.md §2.1, §3.13; panel timing from LibOVR 0.4.4's DK2 profile):

* riftd writes its frame counter ``k mod 256`` into the green channel of the top-left pixel of every frame
  it presents (``render/present.py`` does it in the present shader, in all four corners: which corner is
  the first pixel of the video signal depends on how the OS rotates the output).
* With ReadPixel enabled in the Display report (13), every IN report carries FrameCount (vsyncs sent to the
  panel), FrameTimestamp (the last vsync, device microsecond clock) and FrameID (the green value of the
  top-left pixel of the last frame scanned out).
* ``VsyncExtractor`` turns the 1 kHz report stream into one row per vsync. ``FrameMatcher`` matches each
  vsync's FrameID back to riftd's own frame records: the same 8-bit id recurs every 256 frames, a frame can
  stay on the panel for several vsyncs (riftd missed one) and a frame can be replaced before it was ever
  scanned out (rendered faster than 75 Hz); each case is counted, never guessed.
* Latency of a matched frame is measured on the device clock alone, from the IMU sample that fed the frame's
  pose to the frame's first vsync, and to the middle of its scan-out (the panel scans right to left in
  landscape terms: first row 27.3 us after vsync, last row 13.1 ms later).
* Host-side times (pose read, dispatch, present) live on the host clock. ``ClockEstimator`` maps the two
  clocks so that they line up with the vsyncs (see its docstring for why it is built the way it is).

Everything here is pure numpy; the daemon feeds it from its reader and render threads (``LatencyTracker``),
and ``report`` recomputes the analysis offline from a capture plus its frame log.
"""

from __future__ import annotations

import collections
import itertools
import json
import logging
import math
import threading
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("riftd.latency")


# ---------------------------------------------------------------------------------------------------------
# Panel scan timing
# ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ScanTiming:
    """When the DK2 panel lights its rows relative to vsync.

    Defaults from LibOVR 0.4.4's DK2 profile (`CreateDebugHMDInfo`; 75 Hz per the real device and Monado); the
    ``[panel]`` section of configs/hmd/dk2.toml (D's file) holds the same values, ``from_hmd_config``.
    """

    refresh_hz: float = 75.0
    vsync_to_first_row_s: float = 27.3e-6
    scan_out_s: float = 13.1e-3  # first to last scanline
    persistence: float = 0.18  # fraction of the frame period each row stays lit

    @property
    def frame_period_s(self) -> float:
        return 1.0 / self.refresh_hz

    @property
    def mid_scan_s(self) -> float:
        """Vsync to the middle of the scan-out (the centre column of the landscape frame)."""
        return self.vsync_to_first_row_s + 0.5 * self.scan_out_s

    def column_time_s(self, x: np.ndarray | float, width: int = 1920) -> np.ndarray | float:
        """Vsync to the moment landscape column ``x`` (0 = left) is lit: the scan runs right to left."""
        frac = (width - 1 - np.asarray(x, dtype=float)) / max(width - 1, 1)
        return self.vsync_to_first_row_s + frac * self.scan_out_s

    @classmethod
    def from_hmd_config(cls, path: str | Path | None = None) -> ScanTiming:
        """Values from the ``[panel]`` section of the HMD config, defaults for keys it lacks."""
        if path is None:
            try:
                from riftd.paths import config_file

                path = config_file("hmd/dk2.toml")
            except Exception:  # no installed config: the documented defaults
                return cls()
        try:
            data = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ValueError(f"{path}: cannot read the display section: {exc}") from exc
        section = data.get("panel", {})
        if not isinstance(section, dict):
            raise ValueError(f"{path}: [panel] must be a table")
        keys = {  # dk2.toml [panel] key -> field
            "refresh_hz": "refresh_hz",
            "vsync_to_first_scanline_s": "vsync_to_first_row_s",
            "first_to_last_scanline_s": "scan_out_s",
            "persistence": "persistence",
        }
        kwargs = {}
        for key, name in keys.items():
            if key in section:
                value = section[key]
                if not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
                    raise ValueError(f"{path}: panel.{key} must be a finite number >= 0, got {value!r}")
                kwargs[name] = float(value)
        timing = cls(**kwargs)
        if timing.refresh_hz <= 0:
            raise ValueError(f"{path}: panel.refresh_hz must be > 0")
        return timing


# ---------------------------------------------------------------------------------------------------------
# Host <-> device clock
# ---------------------------------------------------------------------------------------------------------


class ClockEstimator:
    """Drift-tracking map between the DK2's microsecond clock and the host clock.

    Every IN report gives a pair (device time of its newest sample, host arrival time). The host time is the
    device time plus an offset, plus the drift of the two crystals (tens of ppm, slowly changing with
    temperature), plus a transport delay that is never negative and has a long one-sided tail (USB polling,
    scheduling, a busy reader thread). A least-squares fit through all pairs would be pulled late by that
    tail. So:

    1. min filter: per ``bin_s`` of device time keep only the pair with the smallest host-minus-device
       offset: the report that waited least, whose delay is close to the transport's fixed minimum;
    2. line fit: the line under all bin minima of the last ``window_s`` seconds that lies as high as
       possible at their mean time (the linear program of Moon, Skelly & Towsley, "Estimation and
       removal of clock skew from network delay measurements", INFOCOM 1999): it is an edge of the
       minima's lower convex hull. A bin whose every report was delayed (the reader stalled) lies above
       the line and cannot pull it, which a least-squares fit would; skew is tracked and old history
       (before a temperature change) is forgotten with the window;
    3. until the minima span ``min_skew_span_s`` the slope is not trusted: offset only.

    The fixed minimum transport delay cannot be observed from one-way timing; it stays in the offset
    (host times map to "when a report would have arrived with no queueing"), typically well under 1 ms.
    """

    def __init__(
        self,
        window_s: float = 20.0,
        bin_s: float = 0.25,
        max_bins: int = 4096,
        min_skew_span_s: float = 2.0,
        max_skew: float = 1e-3,
        jump_s: float = 0.25,
    ):
        if not (window_s > 0 and bin_s > 0 and window_s >= bin_s):
            raise ValueError("ClockEstimator needs window_s >= bin_s > 0")
        self.window_s = float(window_s)
        self.bin_s = float(bin_s)
        self.max_bins = int(max_bins)
        self.min_skew_span_s = float(min_skew_span_s)
        self.max_skew = float(max_skew)  # crystals differ by ~100 ppm; a fit beyond 1000 ppm is noise
        self.jump_s = float(jump_s)  # a bin minimum this far off the line, twice in a row, is a clock jump
        self._suspects: list[tuple[int, float, float]] = []
        self.jumps = 0
        self._bins: dict[int, tuple[float, float]] = {}  # bin -> (t_device, host - device) at the minimum
        self._fit: tuple[float, float, float] | None = None  # (t_ref, offset at t_ref, skew)
        self._residual_s = math.nan
        self._dirty = False
        self.pairs = 0
        self.rejected_pairs = 0  # non-finite input
        self.outlier_bins = 0

    def update(self, t_device: np.ndarray | float, t_host: np.ndarray | float) -> None:
        d = np.atleast_1d(np.asarray(t_device, dtype=float))
        h = np.atleast_1d(np.asarray(t_host, dtype=float))
        if d.shape != h.shape:
            raise ValueError(f"t_device {d.shape} and t_host {h.shape} differ in shape")
        ok = np.isfinite(d) & np.isfinite(h)
        self.rejected_pairs += int(np.count_nonzero(~ok))
        d, h = d[ok], h[ok]
        if d.size == 0:
            return
        self.pairs += int(d.size)
        off = h - d
        bins = np.floor(d / self.bin_s).astype(np.int64)
        order = np.lexsort((off, bins))  # by bin, then offset ascending: the first of each bin is its min
        bins_sorted = bins[order]
        first = np.ones(bins_sorted.size, dtype=bool)
        first[1:] = bins_sorted[1:] != bins_sorted[:-1]
        for i in order[first]:
            b, t_b, off_b = int(bins[i]), float(d[i]), float(off[i])
            if self._is_jump(t_b, off_b):
                # Two bins in a row off the line by more than jump_s (or device time gone backwards): the
                # device clock restarted or jumped. Start the fit afresh from those bins.
                self._suspects.append((b, t_b, off_b))
                if len({sb for sb, _, _ in self._suspects}) >= 2:
                    self._bins = {}
                    for sb, st, so in self._suspects:
                        if sb not in self._bins or so < self._bins[sb][1]:
                            self._bins[sb] = (st, so)
                    self._suspects = []
                    self._fit = None
                    self.jumps += 1
                    log.warning("device clock jumped (offset or time base changed): clock fit restarted")
                continue
            self._suspects = []
            old = self._bins.get(b)
            if old is None or off_b < old[1]:
                self._bins[b] = (t_b, off_b)
        if not self._bins:
            return
        newest = max(self._bins)
        oldest_kept = newest - math.ceil(self.window_s / self.bin_s)
        if len(self._bins) > self.max_bins or min(self._bins) < oldest_kept:
            self._bins = {
                b: v for b, v in self._bins.items() if b >= max(oldest_kept, newest - self.max_bins + 1)
            }
        self._dirty = True

    def _is_jump(self, t_dev: float, off: float) -> bool:
        if not self._bins:
            return False
        newest_t = max(t for t, _ in self._bins.values())
        if t_dev < newest_t - self.window_s:
            return True  # device time went backwards by more than the window: a restarted clock
        fit = self._solve()  # the fit as of the last update: fine for a 0.25 s threshold
        if fit is None:
            return False
        t_ref, a, s = fit
        return abs(off - (a + s * (t_dev - t_ref))) > self.jump_s

    @property
    def ready(self) -> bool:
        return bool(self._bins)

    def _solve(self) -> tuple[float, float, float] | None:
        if not self._dirty:
            return self._fit
        self._dirty = False
        if not self._bins:
            self._fit = None
            return None
        pts = np.array(sorted(self._bins.values()))
        t, off = pts[:, 0], pts[:, 1]
        t_ref = float(t[-1])  # centre on the newest point: the mapping is used near "now"
        x = t - t_ref
        if float(np.ptp(x)) < self.min_skew_span_s:
            # Too short a baseline for a slope (two minima 0.25 s apart with 0.1 ms of delay noise
            # between them would say 400 ppm): offset only, the lowest minimum.
            a, s = float(np.min(off)), 0.0
        else:
            a, s = _lower_hull_line(x, off)
            if abs(s) > self.max_skew:
                a, s = float(np.min(off)), 0.0
        resid = off - (a + s * x)
        self.outlier_bins = int(np.count_nonzero(resid > 200e-6))  # bins whose every report was delayed
        self._residual_s = float(np.median(resid)) if resid.size else math.nan
        self._fit = (t_ref, a, s)
        return self._fit

    def to_host(self, t_device: np.ndarray | float) -> np.ndarray | float:
        """Host time of a device time (NaN until the first pair arrived)."""
        fit = self._solve()
        d = np.asarray(t_device, dtype=float)
        if fit is None:
            return np.full_like(d, np.nan) if d.ndim else math.nan
        t_ref, a, s = fit
        out = d + a + s * (d - t_ref)
        return out if d.ndim else float(out)

    def to_device(self, t_host: np.ndarray | float) -> np.ndarray | float:
        """Device time of a host time (NaN until the first pair arrived)."""
        fit = self._solve()
        h = np.asarray(t_host, dtype=float)
        if fit is None:
            return np.full_like(h, np.nan) if h.ndim else math.nan
        t_ref, a, s = fit
        # h = d + a + s (d - t_ref)  =>  d = (h - a + s t_ref) / (1 + s); |s| is ~1e-4, never near -1.
        out = (h - a + s * t_ref) / (1.0 + s)
        return out if h.ndim else float(out)

    def as_dict(self) -> dict[str, Any]:
        fit = self._solve()
        if fit is None:
            return {"ready": False, "pairs": self.pairs}
        t_ref, a, s = fit
        return {
            "ready": True,
            "offset_s": a,
            "at_device_s": t_ref,
            "skew_ppm": s * 1e6,
            "residual_us": self._residual_s * 1e6,
            "bins": len(self._bins),
            "outlier_bins": self.outlier_bins,
            "jumps": self.jumps,
            "pairs": self.pairs,
        }


def _lower_hull_line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(intercept at x=0, slope) of the lower-convex-hull edge of points (x sorted) spanning mean(x)."""
    hull: list[int] = []
    for i in range(x.size):  # Andrew's monotone chain, lower half
        while len(hull) >= 2:
            j, k = hull[-2], hull[-1]
            cross = (x[k] - x[j]) * (y[i] - y[j]) - (y[k] - y[j]) * (x[i] - x[j])
            if cross <= 0:
                hull.pop()
            else:
                break
        hull.append(i)
    xm = float(np.mean(x))
    for j, k in itertools.pairwise(hull):
        if x[k] >= xm and x[k] > x[j]:
            s = float((y[k] - y[j]) / (x[k] - x[j]))
            return float(y[j] - s * x[j]), s
    return float(np.min(y)), 0.0


# ---------------------------------------------------------------------------------------------------------
# Vsyncs from the report stream
# ---------------------------------------------------------------------------------------------------------

VSYNC_DTYPE = np.dtype(
    [
        ("frame_count", "i8"),  # unwrapped vsync counter (REPORT_DTYPE.frame_count)
        ("t_vsync_device_s", "f8"),  # FrameTimestamp on the stream's device timeline
        ("frame_id", "u1"),  # FrameID: green of the top-left pixel of the frame that vsync started
        ("t_host_s", "f8"),  # arrival of the last report that carried this vsync
        ("unreported_before", "i8"),  # vsyncs just before this one that no received report carried
    ]
)


class VsyncExtractor:
    """One row per panel vsync from the 1 kHz IN reports.

    About 13 reports carry the same (FrameCount, FrameTimestamp, FrameID). A vsync is emitted once a report
    with a newer FrameCount arrives, with the FrameID of the *last* report that carried it: the settled
    value, in case FrameID settles a moment after FrameCount and FrameTimestamp change.
    Reports whose FrameCount goes backwards are counted and ignored.
    """

    def __init__(self) -> None:
        self._pending: tuple[int, float, int, float, int] | None = None
        self.vsyncs = 0
        self.backwards = 0
        self.skipped_counts = 0  # vsyncs the counter says happened but no report showed (reader too slow)
        self.non_finite = 0  # reports with a NaN/Inf vsync time (skipped)

    def feed(self, reports: np.ndarray) -> np.ndarray:
        out: list[tuple[int, float, int, float, int]] = []
        if len(reports) == 0:
            return np.zeros(0, VSYNC_DTYPE)
        fc = reports["frame_count"].astype(np.int64)
        ft = reports["frame_t_device_s"].astype(float)
        fid = reports["frame_id"].astype(np.int64)
        th = reports["t_host_s"].astype(float)
        for i in range(len(reports)):
            if not math.isfinite(float(ft[i])):
                self.non_finite += 1
                continue
            p = self._pending
            if p is None or int(fc[i]) == p[0]:
                gap = p[4] if p is not None else 0
                self._pending = (int(fc[i]), float(ft[i]), int(fid[i]), float(th[i]), gap)
            elif int(fc[i]) > p[0]:
                out.append(p)
                gap = int(fc[i]) - p[0] - 1
                self.skipped_counts += gap
                self._pending = (int(fc[i]), float(ft[i]), int(fid[i]), float(th[i]), gap)
            else:
                self.backwards += 1
        self.vsyncs += len(out)
        return np.array(out, dtype=VSYNC_DTYPE)

    def flush(self) -> np.ndarray:
        """The last vsync seen (at the end of a capture)."""
        if self._pending is None:
            return np.zeros(0, VSYNC_DTYPE)
        out = np.array([self._pending], dtype=VSYNC_DTYPE)
        self._pending = None
        self.vsyncs += 1
        return out


# ---------------------------------------------------------------------------------------------------------
# Frame records and matching
# ---------------------------------------------------------------------------------------------------------


@dataclass
class FrameRecord:
    """What riftd knows about one presented frame (host times on the link's clock, NaN when unknown)."""

    index: int
    t_imu_device_s: float  # device time of the newest IMU sample that fed the frame's pose
    t_pose_host_s: float = math.nan  # the pose was read (late latch)
    t_dispatch_host_s: float = math.nan  # the raycast was dispatched
    t_present_host_s: float = math.nan  # the swap returned
    presented: bool = True

    @property
    def frame_id(self) -> int:
        return self.index % 256

    def as_dict(self) -> dict[str, Any]:
        def num(v: float) -> float | None:
            return v if math.isfinite(v) else None

        return {
            "index": self.index,
            "frame_id": self.frame_id,
            "t_imu_device_s": num(self.t_imu_device_s),
            "t_pose_host_s": num(self.t_pose_host_s),
            "t_dispatch_host_s": num(self.t_dispatch_host_s),
            "t_present_host_s": num(self.t_present_host_s),
            "presented": self.presented,
        }


MATCH_DTYPE = np.dtype(
    [
        ("index", "i8"),  # riftd frame index
        ("frame_count", "i8"),  # the vsync that first scanned it out
        ("t_vsync_device_s", "f8"),
        ("imu_to_vsync_s", "f8"),  # device clock only: exact
        ("imu_to_midscan_s", "f8"),  # + vsync to the middle of the scan-out
        ("imu_to_pose_s", "f8"),  # host times mapped to the device clock (NaN until the clock is known)
        ("pose_to_dispatch_s", "f8"),  # host clock only
        ("dispatch_to_present_s", "f8"),  # host clock only
        ("present_to_vsync_s", "f8"),  # mapped: the display's own queue + scan-out delay
        ("pose_to_midscan_s", "f8"),  # mapped: what the pose prediction must look ahead past the pose read
        ("vsyncs_shown", "i4"),  # how many vsyncs the frame stayed on the panel (> 1: riftd missed one)
    ]
)


@dataclass
class MatchCounters:
    matched: int = 0
    repeated_vsyncs: int = 0  # a vsync showed the same FrameID as the one before: no new frame ready
    unmatched_vsyncs: int = 0  # FrameID of no known frame (ReadPixel off, another program drew, stale)
    frames_not_shown: int = 0  # frames replaced before any vsync scanned them out
    frames_dropped_unmatched: int = 0  # frames no vsync showed within max_age_s (no FrameID stream?)
    ambiguous_matches: int = 0  # frame first seen right after unreported vsyncs: its start is unknown

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class FrameMatcher:
    """Match vsync FrameIDs to frame records.

    For a vsync with FrameID g at device time t_v, the frame is the newest record with ``index % 256 == g``
    whose IMU sample is older than t_v (a frame cannot be on the panel before its pose existed) and, once
    the clock is known, that was presented no later than t_v (+ ``slack_s`` for clock error). Frame indices
    only grow and the 8-bit id recurs every 256 frames (3.4 s at 75 Hz), so the newest candidate is right
    while the latency stays under that; ``max_age_s`` bounds it. A vsync whose FrameID equals the previous
    vsync's is a repeat (the frame stays on; riftd was late) and adds to that frame's ``vsyncs_shown``.
    """

    def __init__(
        self,
        timing: ScanTiming | None = None,
        clock: ClockEstimator | None = None,
        max_age_s: float = 1.0,
        slack_s: float = 2e-3,
        max_pending_frames: int = 2048,
        max_pending_vsyncs: int = 1024,
    ):
        self.timing = timing or ScanTiming()
        self.clock = clock or ClockEstimator()
        self.max_age_s = float(max_age_s)
        self.slack_s = float(slack_s)
        self._frames: collections.deque[FrameRecord] = collections.deque(maxlen=None)
        self._max_pending_frames = int(max_pending_frames)
        self._vsyncs: collections.deque[tuple[int, float, int, int]] = collections.deque()
        self._max_pending_vsyncs = int(max_pending_vsyncs)
        self._last_vsync_id: int | None = None
        self._last_match_row: np.void | None = None
        self._last_index = -1
        self.counters = MatchCounters()

    def add_frame(self, frame: FrameRecord) -> np.ndarray:
        if frame.index <= self._last_index:
            raise ValueError(f"frame index {frame.index} is not after {self._last_index}")
        self._last_index = frame.index
        self._frames.append(frame)
        while len(self._frames) > self._max_pending_frames:
            self._frames.popleft()
            self.counters.frames_dropped_unmatched += 1
        return self._process()

    def add_vsyncs(self, vsyncs: np.ndarray) -> np.ndarray:
        for v in vsyncs:
            gap = int(v["unreported_before"]) if "unreported_before" in vsyncs.dtype.names else 0
            self._vsyncs.append(
                (int(v["frame_count"]), float(v["t_vsync_device_s"]), int(v["frame_id"]), gap)
            )
        while len(self._vsyncs) > self._max_pending_vsyncs:
            self._vsyncs.popleft()
            self.counters.unmatched_vsyncs += 1
        return self._process()

    def _process(self) -> list[tuple]:
        out: list[tuple] = []
        while self._vsyncs:
            count, t_v, fid, gap = self._vsyncs[0]
            self._prune(t_v)
            if fid == self._last_vsync_id and self._last_match_row is not None:
                # The matched frame is still on. (After an unmatched vsync the same id is searched again:
                # the stale pre-vsync FrameID of a fresh stream must not hide the first real frame.)
                self._vsyncs.popleft()
                self.counters.repeated_vsyncs += 1
                self._last_match_row["vsyncs_shown"] += 1
                continue
            cand = self._candidate(fid, t_v)
            if cand is None:
                newest = self._frames[-1].t_imu_device_s if self._frames else -math.inf
                if newest > t_v or not self._frames_can_still_come(t_v):
                    # No later frame can have been on the panel at t_v: nobody's FrameID (or a stale one).
                    self._vsyncs.popleft()
                    self.counters.unmatched_vsyncs += 1
                    self._last_vsync_id = fid
                    self._last_match_row = None
                    continue
                break  # the frame record may not be in yet (render thread behind the reader): wait
            self._vsyncs.popleft()
            self._last_vsync_id = fid
            # Frames older than the match never reached the panel.
            while self._frames and self._frames[0].index < cand.index:
                self._frames.popleft()
                self.counters.frames_not_shown += 1
            self._frames.popleft()
            row = np.zeros((), MATCH_DTYPE)
            row[()] = self._measure(cand, count, t_v)
            self._last_match_row = row
            if gap:
                # The reader lost every report of the vsync(s) before this one: the frame may have started
                # there, so its latency is unknown (it could be a period too long). Count, do not measure.
                self.counters.ambiguous_matches += 1
                continue
            out.append(row)
            self.counters.matched += 1
        return out

    def _frames_can_still_come(self, t_v: float) -> bool:
        # With no frames at all we cannot tell; give up once the vsync is older than max_age_s.
        return not self._frames or (self._frames[-1].t_imu_device_s > t_v - self.max_age_s)

    def _candidate(self, fid: int, t_v: float) -> FrameRecord | None:
        # Frames are in time order: the scan stops at the first one older than max_age_s, so it covers
        # about a second of frames whatever the backlog (a FrameID that never matches costs little).
        for f in reversed(self._frames):
            if t_v - f.t_imu_device_s > self.max_age_s:
                return None
            if f.frame_id != fid or not f.presented or f.t_imu_device_s >= t_v:
                continue
            if self.clock.ready and math.isfinite(f.t_present_host_s):
                if self.clock.to_device(f.t_present_host_s) > t_v + self.slack_s:
                    continue
            return f
        return None

    def _prune(self, t_v: float) -> None:
        """Frames too old for this vsync are too old for every later one: they were never scanned out
        (or their FrameIDs never came back)."""
        while self._frames and t_v - self._frames[0].t_imu_device_s > self.max_age_s:
            self._frames.popleft()
            self.counters.frames_dropped_unmatched += 1

    def _measure(self, f: FrameRecord, count: int, t_v: float) -> tuple:
        to_dev = self.clock.to_device
        imu_to_vsync = t_v - f.t_imu_device_s
        t_pose = to_dev(f.t_pose_host_s) if math.isfinite(f.t_pose_host_s) else math.nan
        t_present = to_dev(f.t_present_host_s) if math.isfinite(f.t_present_host_s) else math.nan
        return (
            f.index,
            count,
            t_v,
            imu_to_vsync,
            imu_to_vsync + self.timing.mid_scan_s,
            t_pose - f.t_imu_device_s,
            f.t_dispatch_host_s - f.t_pose_host_s,
            f.t_present_host_s - f.t_dispatch_host_s,
            t_v - t_present,
            t_v + self.timing.mid_scan_s - t_pose,
            1,
        )


# ---------------------------------------------------------------------------------------------------------
# The daemon-facing tracker
# ---------------------------------------------------------------------------------------------------------


def _percentiles_ms(values: np.ndarray) -> dict[str, float | None]:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {"p50": None, "p95": None, "p99": None, "last": None}
    p50, p95, p99 = np.percentile(v, [50, 95, 99])
    return {
        "p50": float(p50) * 1e3,
        "p95": float(p95) * 1e3,
        "p99": float(p99) * 1e3,
        "last": float(v[-1]) * 1e3,
    }


STAGES = (
    "imu_to_midscan_s",
    "imu_to_vsync_s",
    "imu_to_pose_s",
    "pose_to_dispatch_s",
    "dispatch_to_present_s",
    "present_to_vsync_s",
    "pose_to_midscan_s",
)


@dataclass
class LatencyTracker:
    """Thread-safe glue for the pipeline: reports from the reader thread, frames from the render loop.

    ``stats()`` is the socket API's ``latency`` object: motion-to-photon (IMU sample to the middle of the
    scan-out) p50/p95/p99/last in ms at the top level, every stage under ``stages``, the clock fit and
    the matching counters.
    """

    timing: ScanTiming = field(default_factory=ScanTiming)
    history: int = 4096
    clock: ClockEstimator = field(default_factory=ClockEstimator)

    def __post_init__(self) -> None:
        #: ``fn(row)`` for each newly matched frame (MATCH_DTYPE row), called on the feeding thread.
        self.listeners: list = []
        self._lock = threading.Lock()
        self._vsync = VsyncExtractor()
        self._matcher = FrameMatcher(self.timing, self.clock)
        self._matches: collections.deque[np.void] = collections.deque(maxlen=self.history)
        self.by_index: collections.OrderedDict[int, np.void] = collections.OrderedDict()
        self.resets = 0

    def feed_reports(self, reports: np.ndarray) -> None:
        """REPORT_DTYPE rows (``SampleBatch.reports``) in arrival order."""
        if len(reports) == 0:
            return
        with self._lock:
            self.clock.update(reports["t_device_s"], reports["t_host_s"])
            rows = self._keep(self._matcher.add_vsyncs(self._vsync.feed(reports)))
        self._notify(rows)

    def add_frame(self, frame: FrameRecord) -> None:
        with self._lock:
            rows = self._keep(self._matcher.add_frame(frame))
        self._notify(rows)

    def reset_stream(self) -> None:
        """After a reconnect: the device clock and FrameCount may restart, so the clock fit, the vsync
        continuity and the pending matches start afresh; the figures gathered so far are kept."""
        with self._lock:
            old = self._matcher.counters
            self.clock = ClockEstimator(self.clock.window_s, self.clock.bin_s)
            self._vsync = VsyncExtractor()
            self._matcher = FrameMatcher(self.timing, self.clock)
            self._matcher.counters = old
            self.resets += 1

    def finish(self) -> None:
        """End of stream: match the last vsync too."""
        with self._lock:
            rows = self._keep(self._matcher.add_vsyncs(self._vsync.flush()))
        self._notify(rows)

    def _keep(self, rows: Iterable[np.void]) -> list[np.void]:
        rows = list(rows)
        for r in rows:
            self._matches.append(r)
            self.by_index[int(r["index"])] = r
            while len(self.by_index) > self.history:
                self.by_index.popitem(last=False)
        return rows

    def _notify(self, rows: list[np.void]) -> None:
        for r in rows:
            for fn in self.listeners:
                try:
                    fn(r)
                except Exception:  # a listener must not break the reader thread
                    log.exception("latency listener failed")

    def latency_of(self, index: int) -> dict[str, Any] | None:
        """Per-frame latency (ms) for a frame record, once its vsync was seen; None before."""
        with self._lock:
            r = self.by_index.get(index)
            if r is None:
                return None
            return row_ms(r)

    def matches(self) -> np.ndarray:
        with self._lock:
            return np.array(list(self._matches), dtype=MATCH_DTYPE)

    def stats(self) -> dict[str, Any]:
        m = self.matches()
        with self._lock:
            out: dict[str, Any] = dict(_percentiles_ms(m["imu_to_midscan_s"]))
            out["unit"] = "ms"
            out["what"] = "IMU sample that fed the pose -> middle of the frame's scan-out (device clock)"
            out["matched"] = len(m)
            out["stages"] = {name.removesuffix("_s") + "_ms": _percentiles_ms(m[name]) for name in STAGES}
            # The pose is predicted to (pose read + tracking.display_delay_s); photons arrive pose_to_midscan
            # after the read: its median is the delay the prediction should use.
            p2m = out["stages"]["pose_to_midscan_ms"]["p50"]
            out["display_delay_hint_s"] = p2m / 1e3 if p2m is not None else None
            out["counters"] = self._matcher.counters.as_dict() | {
                "vsyncs": self._vsync.vsyncs,
                "vsyncs_unreported": self._vsync.skipped_counts,
                "frame_count_backwards": self._vsync.backwards,
                "bad_vsync_times": self._vsync.non_finite,
            }
            out["clock"] = self.clock.as_dict()
            return out


def _ms(v: float) -> float | None:
    return float(v) * 1e3 if math.isfinite(float(v)) else None


def row_ms(row: np.void) -> dict[str, Any]:
    """A matched frame's latency for its frame record: each stage in ms (None where unknown)."""
    out: dict[str, Any] = {"motion_to_photon_ms": _ms(row["imu_to_midscan_s"])}
    out.update(
        {name.removesuffix("_s") + "_ms": _ms(row[name]) for name in STAGES if name != "imu_to_midscan_s"}
    )
    out["vsyncs_shown"] = int(row["vsyncs_shown"])
    out["frame_count"] = int(row["frame_count"])
    return out


def format_latency(latency: Mapping[str, Any] | None) -> str:
    """One line for ``riftd watch``: motion-to-photon p50/p95/p99/last, or why there is none."""
    if not latency:
        return "latency: off (no headset display)"
    if latency.get("p50") is None:
        c = latency.get("counters", {})
        why = (
            "waiting for FrameID"
            if not c.get("vsyncs")
            else f"no frame matched yet ({c.get('vsyncs')} vsyncs)"
        )
        return f"latency: {why}"
    return "latency {p50:.1f} / {p95:.1f} / {p99:.1f} ms p50/p95/p99, last {last:.1f} ms ({matched} frames)".format(
        **latency
    )


# ---------------------------------------------------------------------------------------------------------
# Frame log (the frame records beside a recording) and the offline report
# ---------------------------------------------------------------------------------------------------------

FRAME_LOG_VERSION = 1


def frame_log_path(capture_path: str | Path) -> Path:
    """``run.pcapng`` (or ``run.pcapng.gz``, ``run.pcap``) -> ``run.frames.jsonl`` beside it."""
    p = Path(capture_path)
    name = p.name
    for suffix in (".pcapng.gz", ".pcap.gz", ".pcapng", ".pcap", ".gz"):
        if name.endswith(suffix):
            name = name[: -len(suffix)]
            break
    return p.with_name(name + ".frames.jsonl")


class FrameLogWriter:
    """Writes riftd's frame records beside a recording, one JSON object per line.

    Line 1 is a header ``{"riftd_frame_log": 1, ...}``; every further line is ``FrameRecord.as_dict()``.
    The header's ``capture_clock_offset_s`` (default 0) is what the recording adds to the link clock
    (``CaptureWriter(clock_offset_s=...)``), so that the offline analysis can line the two up.
    Host times are on the link's clock (the same clock as the reports' ``t_host_s``), device times on the
    stream's device timeline, which starts at the recording's first sample because ``record_to`` starts
    with the link (so replaying the capture reproduces the same device times).
    """

    def __init__(self, path: str | Path, meta: Mapping[str, Any] | None = None):
        self.path = Path(path)
        try:
            self._f = self.path.open("w", encoding="utf-8")
        except OSError as exc:
            raise OSError(f"cannot write the frame log {self.path}: {exc.strerror or exc}") from exc
        header = {"riftd_frame_log": FRAME_LOG_VERSION, "fields": list(FrameRecord(0, 0.0).as_dict())}
        header.update(meta or {})
        self._f.write(json.dumps(header) + "\n")
        self.written = 0

    def write(self, frame: FrameRecord) -> None:
        self._f.write(json.dumps(frame.as_dict()) + "\n")
        self.written += 1

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> FrameLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FrameLogError(ValueError):
    pass


def read_frame_log(path: str | Path) -> tuple[list[FrameRecord], dict[str, Any]]:
    """Frame records from a frame log, plus a dict of problems (bad lines are counted with line numbers)."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise FrameLogError(f"cannot read the frame log {path}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise FrameLogError(f"{path}: not a text frame log ({exc})") from exc
    if not lines:
        raise FrameLogError(f"{path}: empty frame log (no header)")
    try:
        header = json.loads(lines[0])
    except json.JSONDecodeError as exc:
        raise FrameLogError(f"{path}:1: header is not JSON ({exc.msg})") from exc
    if not isinstance(header, dict) or header.get("riftd_frame_log") != FRAME_LOG_VERSION:
        raise FrameLogError(f"{path}:1: not a riftd frame log (version {FRAME_LOG_VERSION} header expected)")
    frames: list[FrameRecord] = []
    bad: list[str] = []
    last = -1
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            idx = int(d["index"])
            t_imu = d["t_imu_device_s"]
            if t_imu is None or not math.isfinite(float(t_imu)):
                raise ValueError("t_imu_device_s missing")
            if idx <= last:
                raise ValueError(f"index {idx} not after {last}")

            def f(key: str, d: dict = d) -> float:
                v = d.get(key)
                return math.nan if v is None else float(v)

            frames.append(
                FrameRecord(
                    idx,
                    float(t_imu),
                    f("t_pose_host_s"),
                    f("t_dispatch_host_s"),
                    f("t_present_host_s"),
                    bool(d.get("presented", True)),
                )
            )
            last = idx
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            bad.append(f"{path}:{n}: {exc}")
    return frames, {"bad_lines": len(bad), "bad_line_examples": bad[:5], "header": header}


def analyze(
    reports: np.ndarray, frames: Iterable[FrameRecord], timing: ScanTiming | None = None, chunk_s: float = 0.5
) -> LatencyTracker:
    """Offline analysis with the same code as live: frames and reports interleaved in time order.

    Reports are fed in ``chunk_s`` slices of host time and each frame right after the reports that arrived
    before it was presented, so the clock estimate used for each frame is the one live riftd had.
    """
    tracker = LatencyTracker(timing=timing or ScanTiming())
    frames = list(frames)
    t_host = reports["t_host_s"] if len(reports) else np.zeros(0)
    fi = 0
    start = 0
    n = len(reports)
    while start < n:
        stop = int(np.searchsorted(t_host, t_host[start] + chunk_s, side="left"))
        stop = max(stop, start + 1)
        t_end = t_host[stop - 1]
        while fi < len(frames) and not (frames[fi].t_present_host_s > t_end):
            tracker.add_frame(frames[fi])
            fi += 1
        tracker.feed_reports(reports[start:stop])
        start = stop
    for f in frames[fi:]:
        tracker.add_frame(f)
    tracker.finish()
    return tracker


def read_capture_reports(capture_path: str | Path) -> tuple[np.ndarray, dict[str, Any]]:
    """All REPORT_DTYPE rows of a capture through the same decoder the daemon uses."""
    from riftd.devices import ReplaySource
    from riftd.drivers.base import REPORT_DTYPE, EndOfStream

    rows = []
    src = ReplaySource(str(capture_path), speed=0.0)
    src.open()
    try:
        while True:
            try:
                batch = src.read(timeout_s=0.0)
            except EndOfStream:
                break
            if batch is not None and len(batch.reports):
                rows.append(batch.reports)
        stats = src.stats.as_dict()
    finally:
        src.close()
    reports = np.concatenate(rows) if rows else np.zeros(0, REPORT_DTYPE)
    return reports, stats


def summary_lines(stats: Mapping[str, Any]) -> list[str]:
    def fmt(d: Mapping[str, Any]) -> str:
        if d.get("p50") is None:
            return "n/a"
        return f"p50 {d['p50']:.2f}  p95 {d['p95']:.2f}  p99 {d['p99']:.2f}  last {d['last']:.2f} ms"

    lines = [f"matched frames: {stats['matched']}", f"motion-to-photon (IMU -> mid scan-out): {fmt(stats)}"]
    for name, d in stats["stages"].items():
        lines.append(f"  {name:<24} {fmt(d)}")
    c = stats["counters"]
    lines.append(
        "  vsyncs {vsyncs}, repeated {repeated_vsyncs}, unmatched {unmatched_vsyncs}, "
        "frames never shown {frames_not_shown}, ambiguous after lost reports {ambiguous_matches}".format(**c)
    )
    if stats.get("display_delay_hint_s") is not None:
        lines.append(
            f"  prediction: pose read -> mid scan-out {stats['display_delay_hint_s'] * 1e3:.1f} ms "
            "(compare tracking.display_delay_s)"
        )
    clock = stats["clock"]
    if clock.get("ready"):
        lines.append(
            f"  clock: skew {clock['skew_ppm']:+.1f} ppm, fit residual {clock['residual_us']:.0f} us"
        )
    return lines


def report(
    capture_path: str | Path, out_dir: str | Path | None = None, frames_path: str | Path | None = None
) -> int:
    """``riftd replay CAPTURE --latency-report [--out DIR]``: recompute a live run's latency offline.

    Reads the capture's IN reports (FrameID stream) and the frame log written beside it
    (``frame_log_path``), prints a summary, and with ``out_dir`` writes ``latency.json`` (stats plus the
    per-frame table) and ``latency_hist.png``. Returns 0, or 1 when nothing could be matched.
    """
    from riftd.errors import UserError

    capture_path = Path(capture_path)
    frames_path = Path(frames_path) if frames_path else frame_log_path(capture_path)
    if not frames_path.exists():
        raise UserError(
            f"no frame log {frames_path} beside {capture_path}: record with `riftd run --record FILE` and the "
            "display on (it writes FILE's .frames.jsonl), or pass the log explicitly"
        )
    try:
        frames, problems = read_frame_log(frames_path)
    except FrameLogError as exc:
        raise UserError(str(exc)) from exc
    for line in problems["bad_line_examples"]:
        log.warning("skipped frame log line: %s", line)
    # The recording's timestamps may be the link clock plus an offset (wall time, for Wireshark); the
    # frame log's header says which, so the host times of both files line up.
    offset = problems["header"].get("capture_clock_offset_s", 0.0)
    if not isinstance(offset, int | float) or not math.isfinite(offset):
        raise UserError(f"{frames_path}:1: capture_clock_offset_s must be a number, got {offset!r}")
    if offset:
        for f in frames:
            f.t_pose_host_s += offset
            f.t_dispatch_host_s += offset
            f.t_present_host_s += offset
    from riftd.drivers.base import SensorError

    try:
        reports, stream_stats = read_capture_reports(capture_path)
    except (OSError, ValueError, SensorError) as exc:
        msg = str(exc)
        raise UserError(msg if str(capture_path) in msg else f"{capture_path}: {msg}") from exc
    timing = ScanTiming.from_hmd_config()
    tracker = analyze(reports, frames, timing)
    stats = tracker.stats()
    stats["frame_log"] = {"path": str(frames_path), "frames": len(frames), "bad_lines": problems["bad_lines"]}
    stats["capture"] = {"path": str(capture_path), "reports": len(reports), "stream": stream_stats}
    for line in summary_lines(stats):
        print(line)
    if len(frames) >= 50 and stats["matched"] < 0.1 * len(frames):
        c = stats["counters"]
        why = (
            "the capture carries no FrameID changes (ReadPixel was off?)"
            if c["vsyncs"] and not c["unmatched_vsyncs"]
            else "the frame log and the capture may not be from the same run (device timelines differ)"
        )
        print(f"note: only {stats['matched']} of {len(frames)} logged frames matched a vsync: {why}")
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        m = tracker.matches()
        table = [
            {
                (k.removesuffix("_s") + "_ms" if k.endswith("_s") else k): (
                    _ms(r[k]) if k.endswith("_s") else int(r[k])
                )
                for k in MATCH_DTYPE.names
            }
            for r in m
        ]
        (out / "latency.json").write_text(json.dumps({"stats": stats, "frames": table}, indent=1))
        if len(m):
            plot_histogram(m, out / "latency_hist.png", timing)
        print(f"wrote {out / 'latency.json'}" + (f" and {out / 'latency_hist.png'}" if len(m) else ""))
    return 0 if stats["matched"] else 1


def plot_histogram(matches: np.ndarray, path: str | Path, timing: ScanTiming | None = None) -> None:
    """Histograms (matplotlib, bench extra): motion-to-photon on top, the stages it is made of below.

    Each panel shares one set of bins up to the 99.5th percentile, so a narrow peak stays visible; what
    lies beyond is counted in the legend, not dropped silently.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise RuntimeError("the latency plot needs matplotlib: pip install 'riftd[bench]'") from exc
    panels = (
        (("imu_to_midscan_s", "IMU sample -> mid scan-out"), ("imu_to_vsync_s", "IMU sample -> vsync")),
        (
            ("present_to_vsync_s", "present -> vsync"),
            ("dispatch_to_present_s", "dispatch -> present"),
            ("imu_to_pose_s", "IMU sample -> pose read"),
            ("pose_to_dispatch_s", "pose read -> dispatch"),
        ),
    )
    fig, axes = plt.subplots(2, 1, figsize=(8, 6.5))
    for ax, series in zip(axes, panels, strict=True):
        data = [(label, matches[name][np.isfinite(matches[name])] * 1e3) for name, label in series]
        data = [(label, v) for label, v in data if v.size]
        if not data:
            ax.set_visible(False)
            continue
        allv = np.concatenate([v for _, v in data])
        lo = min(0.0, float(np.min(allv)))
        hi = float(np.percentile(allv, 99.5)) * 1.1 + 0.5
        bins = np.linspace(lo, hi, 80)
        for label, v in data:
            beyond = int(np.count_nonzero(v > hi))
            extra = f", {beyond} beyond {hi:.0f} ms" if beyond else ""
            ax.hist(
                np.clip(v, lo, hi), bins=bins, alpha=0.6, label=f"{label} (p50 {np.median(v):.2f} ms{extra})"
            )
        ax.set_xlabel("ms")
        ax.set_ylabel("frames")
        ax.legend(fontsize=8)
    title = f"riftd latency, {len(matches)} matched frames"
    if timing is not None:
        title += f" ({timing.refresh_hz:g} Hz panel, mid scan-out = vsync + {timing.mid_scan_s * 1e3:.2f} ms)"
    axes[0].set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
