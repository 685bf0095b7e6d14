"""The pipeline's reader loop: sensor source -> tracker, on a thread that never waits for rendering.

It pulls batches from the SensorSource and feeds the tracker, so no sample is lost to a slow frame;
after each batch fed it does the accounting, publishes the pose snapshot and tells the observers.
With a virtual (capture) clock it also latches the frame slots: slot k is latched when the reader
meets the first sample that arrived after the slot's time T_k (before feeding that sample), so the
pose of frame k is a function of the capture and the config only (riftd.daemon.frame_slots).

A live source that is absent at start is opened again every LIVE_OPEN_RETRY_S meanwhile; the status
says why there is no data, and no pose is made up.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Generator, Iterator, Sequence
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from riftd.core.contracts import Tracker
from riftd.core.device_info import DeviceInfo
from riftd.core.sensor import EndOfStream, SampleBatch, SensorError
from riftd.daemon.config import Config
from riftd.daemon.frame_slots import HOST_JUMP_S, SlotClock
from riftd.daemon.state import PipelineState

log = logging.getLogger("riftd.daemon.pipeline")

#: Seconds between attempts to open a live headset that was not there at start.
LIVE_OPEN_RETRY_S = 1.0

#: Builds the tracker once the source is open (it may depend on the device's calibration).
TrackerFactory = Callable[[Config, DeviceInfo], Tracker]


def default_tracker_factory(config: Config, device: DeviceInfo) -> Tracker:
    from riftd.tracking import Tracker as VqfTracker

    return VqfTracker(mode=config["tracking.mode"], history_s=config["tracking.history_s"], device=device)


class OpenStage(Protocol):
    """A stage told when the source has opened (``on_open``)."""

    def on_open(self) -> None: ...


class TraceOutput(Protocol):
    """``--trace``: the text file the fused orientation of every sample goes to."""

    def write(self, text: str) -> int: ...
    def flush(self) -> None: ...


def _part(
    batch: SampleBatch, i: int, j: int, t_host: NDArray[np.float64], r_host: NDArray[np.float64]
) -> SampleBatch:
    """Samples ``i:j`` of ``batch`` with the reports that arrived over their span."""
    if i == 0 and j == len(t_host):
        return batch
    lo, hi = t_host[i], t_host[j - 1]
    reports = batch.reports[(r_host >= lo) & (r_host <= hi)] if len(r_host) else batch.reports
    return SampleBatch(batch.samples[i:j], reports)


def _rest(
    batch: SampleBatch, i: int, t_host: NDArray[np.float64], r_host: NDArray[np.float64]
) -> SampleBatch:
    """Samples ``i:`` of ``batch`` with the reports that arrived from the first of them on."""
    return SampleBatch(
        batch.samples[i:], batch.reports[r_host >= t_host[i]] if len(r_host) else batch.reports
    )


class Reader:
    """The reader thread's loop over one pipeline's shared state (``run`` is the thread's target)."""

    def __init__(
        self,
        state: PipelineState,
        *,
        tracker_factory: TrackerFactory,
        stages: Sequence[OpenStage],
        trace_out: TraceOutput | None,
    ):
        self.state = state
        self._tracker_factory = tracker_factory
        self._stages = stages
        self._trace_out = trace_out
        self._slots = SlotClock()
        self._next_slot = 0

    # ---- opening the source

    def open(self) -> None:
        """Open the source, build the tracker, tell the stages (raises SensorError)."""
        s = self.state
        s.source.open()
        s.tracker = self._tracker_factory(s.config, s.source.device)
        for stage in self._stages:
            try:
                stage.on_open()
            except Exception as exc:  # the latency tester is optional; tracking must go on
                log.error("frame stage %r: on_open failed: %s", stage, exc)

    def _open_live(self) -> bool:
        """Retry opening a live source that was absent at start; True once it is open."""
        s = self.state
        while s.tracker is None:
            if s.stop.wait(LIVE_OPEN_RETRY_S):
                return False
            try:
                self.open()
            except SensorError as exc:
                if str(exc) != s.error:
                    log.warning("%s", exc)
                s.error = str(exc)
                continue
            s.error = None
            log.info("headset found: %s", s.source.device.serial or "DK2")
        return True

    # ---- the thread

    def run(self) -> None:
        s = self.state
        s.reader_priority = s.raise_priority("reader")  # ahead of the renderer
        try:
            if not self._open_live():
                return
            tracker = s.tracker
            assert tracker is not None
            batches = self._batches(tracker)
            if self._trace_out is not None:
                from riftd.tracking.trace import write_trace

                write_trace(batches, tracker, self._trace_out)
            else:
                for sub in batches:
                    tracker.update(sub.samples)
        except SensorError as exc:
            s.error = str(exc)
            log.error("sensor source failed: %s", exc)
        except Exception as exc:  # a bug must stop the run visibly, not leave a silent half-pipeline
            s.error = f"reader crashed: {exc!r}"
            log.exception("reader thread crashed")
        finally:
            s.latches.close()
            if self._trace_out is not None:
                try:
                    self._trace_out.flush()
                except (OSError, ValueError):
                    pass

    def _reader_latches(self, cfg: Config) -> bool:
        """Slots are latched by the reader on a virtual (capture) clock, unless free-running."""
        return self.state.source.capabilities.virtual_clock and cfg["render.fps"] != "max"

    def _batches(self, tracker: Tracker) -> Iterator[SampleBatch]:
        """Batches from the source, split at frame-slot boundaries so that each slot is latched with
        exactly the samples that arrived by its time (virtual clock); bookkeeping after each is fed
        (the consumer feeds the tracker before the generator resumes)."""
        s = self.state
        caps = s.source.capabilities
        if caps.virtual_clock and (s.renders or not s.realtime):
            # A replay's clock starts with its first read: one that renders reads once the renderer is
            # ready (its first frame compiled), so that its slots are rendered rather than skipped
            # while the renderer starts. Live, samples and poses flow at once (the socket serves a
            # pose before the renderer has compiled its shaders); slots meanwhile are skipped.
            while not s.renderer_ready.wait(0.1):
                if s.stop.is_set():
                    return
        while not s.stop.is_set():
            try:
                batch = s.source.read(timeout_s=0.1)
            except EndOfStream:
                return
            except SensorError as exc:  # e.g. a damaged capture: its readable part was played
                s.error = str(exc)
                s.faults("source_error", str(exc), logging.ERROR)
                if caps.reconnects:
                    s.stop.wait(0.5)  # a live link retries by itself; do not spin on its error
                continue
            if batch is None or len(batch) == 0:
                continue
            s.accounting.delivered(batch)
            s.observers.batch(batch)
            if not self._reader_latches(s.settings.current.config):
                self._slots.reset()  # fps "max" (or live): slots restart from here when latching resumes
                yield batch
                self._fed(batch, tracker)
                continue
            stopped = yield from self._split(batch, tracker)
            if stopped:
                return

    def _split(self, batch: SampleBatch, tracker: Tracker) -> Generator[SampleBatch, None, bool]:
        """One batch, cut at each slot boundary it crosses; each slot is latched after the samples
        that arrived by its time were fed. Returns True when a stop ended it (the rest of the batch
        in hand is fed first: a stop never strands samples already read)."""
        s = self.state
        t_host = np.maximum.accumulate(batch.samples["t_host_s"])
        r_host = batch.reports["t_host_s"] if len(batch.reports) else np.zeros(0)
        i, n = 0, len(t_host)
        while i < n:
            settings = s.settings.current  # one snapshot per slot: its rate, prediction and settings
            fps = settings.config["render.fps"]
            if fps == "max":  # switched to free-running (mid-batch too): feed the rest as it comes
                rest = _rest(batch, i, t_host, r_host)
                yield rest
                self._fed(rest, tracker)
                self._slots.reset()
                return False
            if not self._slots.started:  # from this snapshot's rate: a config.set may race the caller's
                self._next_slot = s.resume_index(self._next_slot)
                self._slots.start(float(t_host[i]), self._next_slot, fps)
            if self._slots.rebase_on_jump(float(t_host[i]), self._next_slot, fps):
                self._host_clock_jump(float(t_host[i]))
            slot_t = self._slots.time(self._next_slot, fps)
            if t_host[n - 1] <= slot_t:  # the usual case: the rest arrived before the slot
                j = n
            else:
                j = i + int(np.searchsorted(t_host[i:], slot_t, side="right"))
            if j > i:
                sub = _part(batch, i, j, t_host, r_host)
                yield sub
                self._fed(sub, tracker)
                i = j
            if s.stop.is_set():
                if i < n:
                    rest = _rest(batch, i, t_host, r_host)
                    yield rest
                    self._fed(rest, tracker)
                return True
            if j < n:
                s.latches.put(s.latch(tracker, self._next_slot, slot_t, settings))
                s.index_used(self._next_slot)
                self._next_slot += 1
        return False

    def _host_clock_jump(self, t_host: float) -> None:
        """Counted, warned about once per interval; the slots go on from the new time."""
        s = self.state
        s.host_clock_jumps += 1
        s.faults(
            "host_clock_jump",
            f"host time jumped to {t_host:.6f} s (more than {HOST_JUMP_S:g} s from the frame slot): "
            "a clock discontinuity; frame slots restart there",
        )

    def _fed(self, sub: SampleBatch, tracker: Tracker) -> None:
        """After the tracker has consumed ``sub``: accounting, the pose snapshot, the observers."""
        s = self.state
        s.accounting.consumed(sub)
        first = s.pose is None
        pose = s.publish_pose(tracker)
        if first:
            s.latches.wake()  # a free-running frame thread waits for the first pose
        s.observers.pose(pose)
