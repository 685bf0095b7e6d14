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
and ``report`` recomputes the analysis offline from a capture plus its frame log. Switching the DK2's
latency tester on and off is device I/O and lives with the driver (``SensorSource.latency_tester()``).

Modules: ``panel`` (scan timing), ``clock`` (host <-> device clock), ``vsync`` (vsyncs from reports),
``framelog`` (``PresentedFrame`` and the frame log format), ``matching`` (FrameID -> frame),
``tracker`` (the daemon-facing ``LatencyTracker``), ``report`` (offline analysis), ``plots``.
"""

from riftd.latency.clock import ClockEstimator
from riftd.latency.framelog import (
    FRAME_LOG_VERSION,
    FrameLogError,
    FrameLogWriter,
    PresentedFrame,
    frame_log_path,
    read_frame_log,
)
from riftd.latency.matching import MATCH_DTYPE, FrameMatcher, MatchCounters
from riftd.latency.panel import ScanTiming
from riftd.latency.plots import plot_histogram
from riftd.latency.report import analyze, read_capture_reports, report, summary_lines
from riftd.latency.tracker import STAGES, LatencyTracker, format_latency, row_ms
from riftd.latency.vsync import VSYNC_DTYPE, VsyncExtractor

__all__ = [
    "FRAME_LOG_VERSION",
    "MATCH_DTYPE",
    "STAGES",
    "VSYNC_DTYPE",
    "ClockEstimator",
    "FrameLogError",
    "FrameLogWriter",
    "FrameMatcher",
    "LatencyTracker",
    "MatchCounters",
    "PresentedFrame",
    "ScanTiming",
    "VsyncExtractor",
    "analyze",
    "format_latency",
    "frame_log_path",
    "plot_histogram",
    "read_capture_reports",
    "read_frame_log",
    "report",
    "row_ms",
    "summary_lines",
]
