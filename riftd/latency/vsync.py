"""Panel vsyncs from the 1 kHz report stream (FrameCount, FrameTimestamp, FrameID)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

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

    def feed(self, reports: NDArray[np.void]) -> NDArray[np.void]:
        """REPORT_DTYPE rows in arrival order -> VSYNC_DTYPE rows of the vsyncs they completed."""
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

    def flush(self) -> NDArray[np.void]:
        """The last vsync seen (at the end of a capture)."""
        if self._pending is None:
            return np.zeros(0, VSYNC_DTYPE)
        out = np.array([self._pending], dtype=VSYNC_DTYPE)
        self._pending = None
        self.vsyncs += 1
        return out
