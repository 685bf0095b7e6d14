"""``riftd replay CAPTURE --latency-report``: a live run's latency recomputed from its capture and frame log."""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from riftd.core.contracts import JsonObject
from riftd.latency.framelog import FrameLogError, PresentedFrame, frame_log_path, read_frame_log
from riftd.latency.matching import MATCH_DTYPE
from riftd.latency.panel import ScanTiming
from riftd.latency.plots import plot_histogram
from riftd.latency.tracker import LatencyTracker, ms_or_none

log = logging.getLogger("riftd.latency")


def analyze(
    reports: NDArray[np.void],
    frames: Iterable[PresentedFrame],
    timing: ScanTiming | None = None,
    chunk_s: float = 0.5,
) -> LatencyTracker:
    """Offline analysis with the same code as live: frames and reports (REPORT_DTYPE, arrival order)
    interleaved in time order.

    Reports are fed in ``chunk_s`` slices of host time and each frame right after the reports that arrived
    before it was presented, so the clock estimate used for each frame is the one live riftd had.
    """
    tracker = LatencyTracker(timing=timing or ScanTiming())
    frame_list = list(frames)
    t_host = reports["t_host_s"] if len(reports) else np.zeros(0)
    fi = 0
    start = 0
    n = len(reports)
    while start < n:
        stop = int(np.searchsorted(t_host, t_host[start] + chunk_s, side="left"))
        stop = max(stop, start + 1)
        t_end = t_host[stop - 1]
        while fi < len(frame_list) and not (frame_list[fi].t_present_host_s > t_end):
            tracker.add_frame(frame_list[fi])
            fi += 1
        tracker.feed_reports(reports[start:stop])
        start = stop
    for f in frame_list[fi:]:
        tracker.add_frame(f)
    tracker.finish()
    return tracker


def read_capture_reports(capture_path: str | Path) -> tuple[NDArray[np.void], JsonObject]:
    """All REPORT_DTYPE rows of a capture through the same decoder the daemon uses."""
    from riftd.core.sensor import REPORT_DTYPE, EndOfStream
    from riftd.drivers.dk2.replay import ReplaySource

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


def _object(v: object) -> Mapping[str, object]:
    """A nested object of ``LatencyTracker.stats()`` (empty where it is not one)."""
    return v if isinstance(v, Mapping) else {}


def summary_lines(stats: Mapping[str, object]) -> list[str]:
    """The printed summary of ``LatencyTracker.stats()``."""

    def fmt(d: Mapping[str, object]) -> str:
        if d.get("p50") is None:
            return "n/a"
        return f"p50 {d['p50']:.2f}  p95 {d['p95']:.2f}  p99 {d['p99']:.2f}  last {d['last']:.2f} ms"

    lines = [f"matched frames: {stats['matched']}", f"motion-to-photon (IMU -> mid scan-out): {fmt(stats)}"]
    for name, d in _object(stats["stages"]).items():
        lines.append(f"  {name:<24} {fmt(_object(d))}")
    c = _object(stats["counters"])
    lines.append(
        "  vsyncs {vsyncs}, repeated {repeated_vsyncs}, unmatched {unmatched_vsyncs}, "
        "frames never shown {frames_not_shown}, ambiguous after lost reports {ambiguous_matches}".format(**c)
    )
    hint = stats.get("display_delay_hint_s")
    if isinstance(hint, float):
        lines.append(
            f"  prediction: pose read -> mid scan-out {hint * 1e3:.1f} ms (compare tracking.display_delay_s)"
        )
    clock = _object(stats["clock"])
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
    from riftd.core.errors import UserError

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
    from riftd.core.sensor import SensorError

    try:
        reports, stream_stats = read_capture_reports(capture_path)
    except (OSError, ValueError, SensorError) as exc:
        msg = str(exc)
        raise UserError(msg if str(capture_path) in msg else f"{capture_path}: {msg}") from exc
    timing = ScanTiming.from_hmd_config()
    tracker = analyze(reports, frames, timing)
    stats = tracker.stats()
    m = tracker.matches()
    stats["frame_log"] = {"path": str(frames_path), "frames": len(frames), "bad_lines": problems["bad_lines"]}
    stats["capture"] = {"path": str(capture_path), "reports": len(reports), "stream": stream_stats}
    for line in summary_lines(stats):
        print(line)
    if len(frames) >= 50 and len(m) < 0.1 * len(frames):
        c = tracker.counters()
        why = (
            "the capture carries no FrameID changes (ReadPixel was off?)"
            if c["vsyncs"] and not c["unmatched_vsyncs"]
            else "the frame log and the capture may not be from the same run (device timelines differ)"
        )
        print(f"note: only {len(m)} of {len(frames)} logged frames matched a vsync: {why}")
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        table = [
            {
                (k.removesuffix("_s") + "_ms" if k.endswith("_s") else k): (
                    ms_or_none(r[k]) if k.endswith("_s") else int(r[k])
                )
                for k in MATCH_DTYPE.names or ()
            }
            for r in m
        ]
        (out / "latency.json").write_text(json.dumps({"stats": stats, "frames": table}, indent=1))
        if len(m):
            plot_histogram(m, out / "latency_hist.png", timing)
        print(f"wrote {out / 'latency.json'}" + (f" and {out / 'latency_hist.png'}" if len(m) else ""))
    return 0 if len(m) else 1
