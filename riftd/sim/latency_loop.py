"""The FrameID loop in this process, for the window tests: a presenter's frames go to the fake headset
(``riftd.sim.latency_headset.FakeHeadset``), whose reports come back through the daemon's decoder into
a ``LatencyTracker``.

Reader and presenter share this process, so the presenter's GL calls can delay the reader: a harness for
the window tests; ``riftd bench latency`` measures through the daemon's own path instead.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from riftd.core.sensor import SampleBatch, SensorSource
from riftd.drivers.dk2.stream import SampleStream
from riftd.latency import LatencyTracker, PresentedFrame
from riftd.sim.latency_headset import FakeHeadset, HidFeatures

if TYPE_CHECKING:
    import moderngl


class PresentTiming(Protocol):
    """What the loop reads of a present (``riftd.render.present.PresentTiming``)."""

    @property
    def t_present(self) -> float: ...
    @property
    def first_pixel(self) -> tuple[int, int, int] | None: ...


class Presenter(Protocol):
    """A window the loop presents into (``riftd.render.present.Presenter``): draws ``texture`` with
    FrameID ``index`` and swaps; ``readback`` also returns the framebuffer (uint8 [h, w, 3]), ``probe``
    reads back the top-left pixel (``PresentTiming.first_pixel``), which is all the loop asks for."""

    def present(
        self, texture: moderngl.Texture, index: int, *, readback: bool = False, probe: bool = False
    ) -> tuple[PresentTiming, NDArray[np.uint8] | None]: ...


#: Reports the reader takes from the device per batch at most (as riftd.drivers.dk2.link.Dk2Link does).
MAX_BATCH = 256


class _Reader:
    """The reader thread: decodes the headset's reports (through ``source`` when given, else straight
    from the device with the daemon's SampleStream, draining what is queued into one batch, each report
    stamped when it was read) and feeds them to the tracker; keeps the newest sample's device time for
    the presenter."""

    def __init__(self, headset: FakeHeadset, tracker: LatencyTracker, source: SensorSource | None):
        self.headset, self.tracker, self.source = headset, tracker, source
        self.stream = SampleStream()
        self.stop = threading.Event()
        self._lock = threading.Lock()
        self._newest: float | None = None
        self.thread = threading.Thread(target=self._run, name="latency-loop-reader", daemon=True)

    @property
    def newest(self) -> float | None:
        with self._lock:
            return self._newest

    def _next_batch(self) -> SampleBatch | None:
        if self.source is not None:
            return self.source.read(timeout_s=0.05)
        clock = self.headset.host_clock
        data = self.headset.read(64, 50)
        datas: list[bytes] = []
        times: list[float] = []
        while data:
            datas.append(bytes(data))
            times.append(clock())
            if len(datas) >= MAX_BATCH:
                break
            data = self.headset.read(64, 0)
        return self.stream.feed_array(datas, times) if datas else None

    def _run(self) -> None:
        while not self.stop.is_set():
            batch = self._next_batch()
            if batch is None:
                continue
            if len(batch.reports):
                self.tracker.feed_reports(batch.reports)
            if len(batch.samples):
                with self._lock:
                    self._newest = float(batch.samples["t_device_s"][-1])


def _present_for(
    presenter: Presenter,
    headset: FakeHeadset,
    texture: moderngl.Texture,
    reader: _Reader,
    seconds: float,
    fps: float,
    progress: Callable[[int], None] | None,
) -> dict[int, int]:
    """A frame per slot at ``fps`` for ``seconds`` (slots before the first sample are skipped), each
    with the newest sample's device time as its pose sample; the headset is told the top-left green
    read back. Returns frame index -> green."""
    clock = headset.host_clock
    delivered: dict[int, int] = {}
    t_end = clock() + seconds
    next_t = clock()
    index = 0
    while clock() < t_end:
        wait = next_t - clock()
        if wait > 0:
            time.sleep(wait)
        next_t += 1.0 / fps
        t_imu = reader.newest
        if t_imu is None:
            continue
        t_pose = clock()
        t_dispatch = clock()
        timing, _ = presenter.present(texture, index, probe=True)
        if timing.first_pixel is None:
            raise RuntimeError("the presenter read back no top-left pixel (present(..., probe=True))")
        green = int(timing.first_pixel[1])
        headset.delivered(green, timing.t_present)
        delivered[index] = green
        reader.tracker.add_frame(PresentedFrame(index, t_imu, t_pose, t_dispatch, timing.t_present))
        index += 1
        if progress is not None:
            progress(index)
    return delivered


def latency_loop(
    presenter: Presenter,
    headset: FakeHeadset,
    texture: moderngl.Texture,
    seconds: float,
    fps: float = 75.0,
    tracker: LatencyTracker | None = None,
    progress: Callable[[int], None] | None = None,
    source: SensorSource | None = None,
) -> tuple[LatencyTracker, dict[int, int]]:
    """Run the FrameID loop for ``seconds``: a reader thread decodes the headset's reports and feeds a
    LatencyTracker; this thread presents a frame per slot at ``fps`` and tells the headset what it
    delivered. ReadPixel is switched on for the run and restored afterwards.

    ``source``: a SensorSource on the headset (e.g. ``Dk2Link(hid_module=FakeHidModule(headset))``, opened)
    to read through instead of the raw device.

    Returns ``(tracker, delivered)`` where ``delivered`` maps frame index -> green read back.
    """
    tracker = tracker or LatencyTracker()
    reader = _Reader(headset, tracker, source)
    if source is None and not headset.opened:
        headset.open_path(headset.path)
    switch = (source if source is not None else HidFeatures(headset)).latency_tester()
    if switch is None or not switch.enable():
        raise RuntimeError(switch.error if switch is not None else "the source has no latency tester")
    try:
        reader.thread.start()
        try:
            delivered = _present_for(presenter, headset, texture, reader, seconds, fps, progress)
            # Let the last frames reach their vsync and be reported.
            assert headset.panel is not None
            time.sleep(headset.panel.longest_present_to_vsync_s + 0.05)
        finally:
            reader.stop.set()
            reader.thread.join(2.0)
    finally:
        switch.restore()
    tracker.finish()
    return tracker, delivered
