"""Motion-to-photon latency for the pipeline, from the DK2's FrameID: a stage of the frame loop.

The headset's latency tester echoes the FrameID of the frame it scanned out (riftd.latency explains
how). This stage switches the tester on after the source opened (``on_open``, live headsets only),
feeds the reports of each batch to a :class:`riftd.latency.LatencyTracker` (``on_batch``, reader
thread), hands it each presented frame (``on_rendered``, frame thread, after the presentation stage
set ``t_present`` on the record) and sets ``latency`` on the frame's record once its vsync is matched.
``close()`` restores the Display report and closes the frame log; ``stats()`` -> ``{"latency": ...}``.

The frame log (``--record``: the recording's frames, for ``riftd replay CAPTURE --latency-report``) is
written here too. Latency is measured live only (``source.capabilities.latency_tester``): a replay's
FrameIDs belong to the frames of the recorded run, which the latency report analyses from its log.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
from pathlib import Path
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from riftd.core.contracts import FrameRecord, JsonObject, PresentReport
from riftd.core.errors import UserError
from riftd.core.sensor import LatencyTester, SampleBatch, SourceCapabilities
from riftd.latency import FrameLogWriter, LatencyTracker, PresentedFrame, ScanTiming, row_ms

log = logging.getLogger("riftd.present")

#: Presented frames waiting for their vsync at most (older ones will not be matched any more).
MAX_UNMATCHED = 512


class LatencySource(Protocol):
    """What the stage needs of the source (a SensorSource)."""

    @property
    def capabilities(self) -> SourceCapabilities: ...

    def latency_tester(self) -> LatencyTester | None: ...


def _connect_hooks(source: object) -> list[object] | None:
    """The source's reconnect hooks, where it has them (``riftd.drivers.dk2.link.Dk2Link.on_connect``:
    called after every open and reconnect)."""
    hooks = getattr(source, "on_connect", None)
    return hooks if isinstance(hooks, list) else None


class LatencyStage:
    """See the module docstring. ``measure_latency``: None decides from the source and the display
    (a live latency tester and a window to present in)."""

    def __init__(
        self,
        source: LatencySource,
        *,
        display: str,
        frame_log: str | Path | None = None,
        frame_log_meta: JsonObject | None = None,
        hmd_config: str | Path | None = None,
        measure_latency: bool | None = None,
    ):
        self.source = source
        if measure_latency is None:  # live and presenting: a replay's FrameIDs are the recorded run's
            measure_latency = source.capabilities.latency_tester and display != "none"
        self.measure = bool(measure_latency)
        self.tracker = LatencyTracker(timing=ScanTiming.from_hmd_config(hmd_config)) if self.measure else None
        self._switch: LatencyTester | None = None
        meta = {"display": display} | dict(frame_log_meta or {})
        try:
            self._frame_log = FrameLogWriter(frame_log, meta) if frame_log else None
        except OSError as exc:
            raise UserError(str(exc)) from None
        self._records: collections.OrderedDict[int, FrameRecord] = collections.OrderedDict()
        self._records_lock = threading.Lock()
        if self.tracker is not None:
            self.tracker.listeners.append(self._on_match)
        hooks = _connect_hooks(source)
        if self.measure and hooks is not None:
            hooks.append(self._on_connect)
        self._connects = 0

    # -- reader thread / lifecycle -----------------------------------------------------------------------
    def on_open(self) -> None:
        """After the source opened: switch the latency tester on (live headset only). Idempotent."""
        if self.measure:
            if self._switch is None:
                self._switch = self.source.latency_tester()
                if self._switch is None:
                    log.warning("the source has no latency tester switch: latency will not be measured")
                    return
            self._switch.enable()

    def _on_connect(self, link: object) -> None:
        """The reconnect hook. A replugged DK2 powers up with ReadPixel off and its clocks restarted."""
        self._connects += 1
        if self._connects > 1:
            log.info("headset reconnected: ReadPixel on again, latency clock fit restarted")
            if self.tracker is not None:
                self.tracker.reset_stream()
            with self._records_lock:
                self._records.clear()
        self.on_open()

    def on_batch(self, batch: SampleBatch) -> None:
        if self.tracker is not None and len(batch.reports):
            self.tracker.feed_reports(batch.reports)

    def close(self) -> None:
        """Restore the Display report and close the frame log."""
        if self._switch is not None:
            self._switch.restore()
            self._switch = None
        if self._frame_log is not None:
            self._frame_log.close()
        if self.tracker is not None:
            self.tracker.finish()

    # -- the frame loop's stage (frame thread) -------------------------------------------------------------
    def on_rendered(self, record: FrameRecord, present: PresentReport | None) -> None:
        """A frame the presentation stage saw presented goes to the frame log and the tracker."""
        if record.presented is not True or record.t_present is None:
            return
        t_pose = record.t if record.t_latch_host is None else record.t_latch_host
        t_dispatch = math.nan if record.t_dispatch_host is None else record.t_dispatch_host
        if not math.isfinite(t_dispatch) and math.isfinite(t_pose):
            t_dispatch = t_pose + record.latch_to_dispatch_ms / 1e3
        frame = PresentedFrame(record.index, record.t_sample, t_pose, t_dispatch, record.t_present)
        if self._frame_log is not None:
            self._frame_log.write(frame)
        if self.tracker is not None and math.isfinite(frame.t_imu_device_s):
            with self._records_lock:
                self._records[frame.index] = record
                while len(self._records) > MAX_UNMATCHED:
                    self._records.popitem(last=False)
            try:
                self.tracker.add_frame(frame)
            except ValueError as exc:  # a repeated index (a restarted loop): not a frame to match
                log.debug("latency: %s", exc)

    def _on_match(self, row: NDArray[np.void]) -> None:
        with self._records_lock:
            record = self._records.pop(int(row["index"]), None)
        if record is not None:
            record.latency = row_ms(row)  # one attribute store: safe while another thread serialises

    def stats(self) -> JsonObject:
        return {"latency": self.tracker.stats() if self.tracker is not None else None}
