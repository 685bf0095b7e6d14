"""The daemon-facing latency tracker: reports from the reader thread, frames from the frame thread."""

from __future__ import annotations

import collections
import logging
import math
import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import SupportsFloat

import numpy as np
from numpy.typing import NDArray

from riftd.core.contracts import JsonObject, LatencyReport
from riftd.latency.clock import ClockEstimator
from riftd.latency.framelog import PresentedFrame
from riftd.latency.matching import MATCH_DTYPE, FrameMatcher, MatchRows
from riftd.latency.panel import ScanTiming
from riftd.latency.vsync import VsyncExtractor

log = logging.getLogger("riftd.latency")


def _percentiles_ms(values: NDArray[np.float64]) -> dict[str, float | None]:
    """p50/p95/p99/last (ms) of the finite values (s, [N]); None each when there are none."""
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
        #: ``fn(row)`` for each newly matched frame (0-d MATCH_DTYPE row), called on the feeding thread.
        self.listeners: list[Callable[[MatchRows], None]] = []
        self._lock = threading.Lock()
        self._vsync = VsyncExtractor()
        self._matcher = FrameMatcher(self.timing, self.clock)
        self._matches: collections.deque[MatchRows] = collections.deque(maxlen=self.history)
        self.by_index: collections.OrderedDict[int, MatchRows] = collections.OrderedDict()
        self.resets = 0

    def feed_reports(self, reports: NDArray[np.void]) -> None:
        """REPORT_DTYPE rows (``SampleBatch.reports``) in arrival order."""
        if len(reports) == 0:
            return
        with self._lock:
            self.clock.update(reports["t_device_s"], reports["t_host_s"])
            rows = self._keep(self._matcher.add_vsyncs(self._vsync.feed(reports)))
        self._notify(rows)

    def add_frame(self, frame: PresentedFrame) -> None:
        with self._lock:
            rows = self._keep(self._matcher.add_frame(frame))
        self._notify(rows)

    def reset_stream(self) -> None:
        """After a reconnect: the device clock and FrameCount may restart, so the clock fit, the vsync
        continuity and the pending matches start afresh; the figures gathered so far are kept."""
        with self._lock:
            # The rows of the ending stream keep the mapping of its last, best clock fit.
            if self._matches:
                rows = list(self._matches)
                settled = self._matcher.remapped(np.array(rows, dtype=MATCH_DTYPE))
                for row, best in zip(rows, settled, strict=True):
                    row[()] = best
            old = self._matcher.counters
            self.clock = ClockEstimator(self.clock.window_s, self.clock.bin_s)
            self._vsync = VsyncExtractor()
            self.resets += 1
            self._matcher = FrameMatcher(self.timing, self.clock, clock_epoch=self.resets)
            self._matcher.counters = old

    def finish(self) -> None:
        """End of stream: match the last vsync too."""
        with self._lock:
            rows = self._keep(self._matcher.add_vsyncs(self._vsync.flush()))
        self._notify(rows)

    def _keep(self, matched: Iterable[MatchRows]) -> list[MatchRows]:
        rows = list(matched)
        for r in rows:
            self._matches.append(r)
            self.by_index[int(r["index"])] = r
            while len(self.by_index) > self.history:
                self.by_index.popitem(last=False)
        return rows

    def _notify(self, rows: list[MatchRows]) -> None:
        for r in rows:
            for fn in self.listeners:
                try:
                    fn(r)
                except Exception:  # a listener must not break the reader thread
                    log.exception("latency listener failed")

    def latency_of(self, index: int) -> LatencyReport | None:
        """Per-frame latency (ms) for a frame record, once its vsync was seen; None before."""
        with self._lock:
            r = self.by_index.get(index)
            if r is None:
                return None
            return row_ms(r)

    def matches(self) -> MatchRows:
        """Every kept match, its mapped stages measured by the newest clock fit that covers it."""
        with self._lock:
            return self._matcher.remapped(np.array(list(self._matches), dtype=MATCH_DTYPE))

    def counters(self) -> dict[str, int]:
        """The matching and vsync counters (the ``counters`` of ``stats``)."""
        with self._lock:
            return self._counters()

    def _counters(self) -> dict[str, int]:
        return self._matcher.counters.as_dict() | {
            "vsyncs": self._vsync.vsyncs,
            "vsyncs_unreported": self._vsync.skipped_counts,
            "frame_count_backwards": self._vsync.backwards,
            "bad_vsync_times": self._vsync.non_finite,
        }

    def stats(self) -> JsonObject:
        m = self.matches()
        with self._lock:
            out: JsonObject = dict(_percentiles_ms(m["imu_to_midscan_s"]))
            out["unit"] = "ms"
            out["what"] = "IMU sample that fed the pose -> middle of the frame's scan-out (device clock)"
            out["matched"] = len(m)
            stages = {name.removesuffix("_s") + "_ms": _percentiles_ms(m[name]) for name in STAGES}
            out["stages"] = stages
            # The pose is predicted to (pose read + tracking.display_delay_s); photons arrive pose_to_midscan
            # after the read: its median is the delay the prediction should use.
            p2m = stages["pose_to_midscan_ms"]["p50"]
            out["display_delay_hint_s"] = p2m / 1e3 if p2m is not None else None
            out["counters"] = self._counters()
            out["clock"] = self.clock.as_dict()
            return out


def ms_or_none(v: SupportsFloat) -> float | None:
    """Seconds (a float or a 0-d array field) -> ms, None where not finite."""
    return float(v) * 1e3 if math.isfinite(float(v)) else None


def row_ms(row: MatchRows) -> LatencyReport:
    """A matched frame's latency for its frame record (a 0-d MATCH_DTYPE row): each stage in ms (None where
    unknown)."""
    out: LatencyReport = {"motion_to_photon_ms": ms_or_none(row["imu_to_midscan_s"])}
    out.update(
        {
            name.removesuffix("_s") + "_ms": ms_or_none(row[name])
            for name in STAGES
            if name != "imu_to_midscan_s"
        }
    )
    out["vsyncs_shown"] = int(row["vsyncs_shown"])
    out["frame_count"] = int(row["frame_count"])
    return out


def format_latency(latency: Mapping[str, object] | None) -> str:
    """One line for ``riftd watch`` from ``stats()``: motion-to-photon p50/p95/p99/last, or why there is
    none."""
    if not latency:
        return "latency: off (no headset display)"
    if latency.get("p50") is None:
        counters = latency.get("counters")
        c: Mapping[str, object] = counters if isinstance(counters, Mapping) else {}
        why = (
            "waiting for FrameID"
            if not c.get("vsyncs")
            else f"no frame matched yet ({c.get('vsyncs')} vsyncs)"
        )
        return f"latency: {why}"
    p = latency
    return (
        f"latency {p['p50']:.1f} / {p['p95']:.1f} / {p['p99']:.1f} ms p50/p95/p99, "
        f"last {p['last']:.1f} ms ({p['matched']} frames)"
    )
