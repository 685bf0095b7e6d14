"""Replay a usbmon capture as a SensorSource (kind "replay"), on the capture's own clock.

The virtual clock (``clock()``) is the capture's host time: at speed 0 it jumps to each delivered
report's time (as fast as possible, fully deterministic); at speed s > 0 it runs at s times wall
time from the first report, and reports are delivered once the clock passes them. Everything time-
based downstream reads this clock, so a replay gives the same samples, batches aside, every time.

Feature GETs are answered from the capture's GET answers (or the DK2 firmware defaults); SETs are
recorded and otherwise ignored, except that the forbidden reports 6 and 8 raise as they do live.
A truncated or corrupt capture plays its readable part, then ``read`` raises SensorError naming
the byte offset once, then EndOfStream.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from riftd.drivers.dk2 import codec
from riftd.drivers.dk2.features import Dk2Reports, device_info_from_features
from riftd.drivers.dk2.stream import SCALAR_MAX, SampleStream
from riftd.drivers.dk2.stream_source import StreamSourceState
from riftd.drivers.usbmon import Capture, max_capture_bytes, read_capture

from riftd.core.sensor import (
    EndOfStream,
    LinkState,
    SampleBatch,
    SensorError,
    SensorSource,
    SourceCapabilities,
)

if TYPE_CHECKING:
    from riftd.drivers.registry import SourceSpec

_log = logging.getLogger(__name__)


class ReplaySource(StreamSourceState, SensorSource):
    """A capture played back through the same SampleStream as the live link.

    ``speed``: 1 real time, 0 as fast as possible, any other factor scales time. ``loop`` replays from
    ``start_s`` again at the end: the stream is told (``SampleStream.splice``), so the wrap continues the
    timeline and the sample accounting with no warning, and one info line is logged per wrap.
    ``start_s`` / ``end_s``: offsets in seconds from the first IN report. ``device``: (bus, devnum)
    when the capture holds several headsets. ``max_batch``: reports per ``read`` at most.
    ``wall_clock`` / ``sleep`` are injectable for tests.
    """

    kind = "replay"
    capabilities = SourceCapabilities(virtual_clock=True, feature_reports=True, finite=True)

    def __init__(
        self,
        path: str | os.PathLike[str],
        speed: float = 1.0,
        loop: bool = False,
        start_s: float = 0.0,
        end_s: float | None = None,
        device: tuple[int, int] | None = None,
        *,
        max_bytes: int | None = None,
        max_batch: int = 1000,
        log: Callable[[str, str], None] | None = None,
        wall_clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ):
        if not (speed >= 0 and np.isfinite(speed)):
            raise ValueError(f"speed must be >= 0 (0 = as fast as possible), got {speed}")
        if start_s < 0 or (end_s is not None and end_s <= start_s):
            raise ValueError(f"need 0 <= start_s < end_s, got start {start_s}, end {end_s}")
        self.path = os.fspath(path)
        self.speed, self.loop = float(speed), loop
        if loop:  # a looping replay never ends
            self.capabilities = SourceCapabilities(virtual_clock=True, feature_reports=True)
        self.start_s, self.end_s = float(start_s), end_s
        self.address = device
        self.max_bytes = max_bytes  # bound on the decompressed capture (None: the reader's default)
        self.max_batch = max(1, int(max_batch))
        self._wall, self._sleep = wall_clock, sleep
        self._stream = SampleStream(log)
        self._lock = threading.Lock()
        self._stream_lock = self._lock  # the replay reads and decodes under one lock
        self._state = LinkState.DISCONNECTED
        self._device = Dk2Reports().device_info(path=self.path)
        self.capture: Capture | None = None
        self.sets: list[bytes] = []  # feature SETs received (ignored, like a headset that is not there)
        self.loops = 0
        self._pending_error: str | None = None
        self._reported_error = False

    # -- SensorSource -----------------------------------------------------------------------------
    def open(self) -> None:
        cap = read_capture(self.path, device=self.address, max_bytes=self.max_bytes)  # a SensorError
        # Pace on the running maximum: a merged capture may hold slightly out-of-order host times
        # (the stream still gets the true ones), and searching needs a sorted array.
        t = np.maximum.accumulate(cap.in_t_ns) if len(cap.in_t_ns) else cap.in_t_ns
        if not len(t):
            raise SensorError(
                f"{self.path}: the capture holds no IN reports from the DK2"
                + (f" ({cap.error})" if cap.error else "")
            )
        t_first = int(t[0])
        lo = int(np.searchsorted(t, t_first + round(self.start_s * 1e9), "left"))
        hi = (
            len(t)
            if self.end_s is None
            else int(np.searchsorted(t, t_first + round(self.end_s * 1e9), "right"))
        )
        if lo >= hi:
            raise SensorError(
                f"{self.path}: no IN reports between {self.start_s} s and {self.end_s} s (capture is {cap.duration_s:.3f} s)"
            )
        self.capture = cap
        self._lo, self._hi, self._i = lo, hi, lo
        self._t_host = cap.in_t_host_s
        self._t_pace = t.astype(np.float64) * 1e-9
        self._span_s = (int(t[hi - 1]) - int(t[lo])) * 1e-9 + 1e-3  # one loop's length on the virtual clock
        self._offset_s = 0.0
        self._answers = codec.default_feature_reports() | cap.feature_reports()
        info = device_info_from_features(cap.feature_reports().values(), path=self.path)
        with self._lock:
            self._device = info
            self._vclock = float(self._t_pace[lo])
            self._state = LinkState.CONNECTED
        self._pending_error = cap.error
        self._wall_start: float | None = None

    def _virtual_now(self) -> float:
        if self.speed == 0 or self._wall_start is None:
            return self._vclock
        return self._v_start + (self._wall() - self._wall_start) * self.speed

    def read(self, timeout_s: float = 0.1) -> SampleBatch | None:
        if self.capture is None:
            raise SensorError("ReplaySource.read before open()")
        if self._i >= self._hi:
            if self._pending_error and not self._reported_error:
                self._reported_error = True
                raise SensorError(
                    f"{self.path}: capture damaged, replayed what was readable: {self._pending_error}"
                )
            if not self.loop:
                with self._lock:
                    self._state = LinkState.ENDED
                raise EndOfStream(self.path)
            self._i = self._lo
            self._offset_s += self._span_s
            self.loops += 1
            with self._lock:
                self._stream.splice()  # the wrap is announced: not a restart, gap or out-of-order run
            _log.info("%s: loop %d, playing the capture again from the start", self.path, self.loops)
        t_next = self._t_pace[self._i] + self._offset_s
        if self.speed > 0:
            if self._wall_start is None:  # the clock starts with the first read
                self._wall_start, self._v_start = self._wall(), float(t_next)
            now = self._virtual_now()
            if t_next > now:
                wait = (t_next - now) / self.speed
                if wait > timeout_s:
                    self._sleep(max(timeout_s, 0.0))
                    with self._lock:
                        self._vclock = self._virtual_now()
                    return None
                self._sleep(wait)
                now = max(self._virtual_now(), t_next)
            # Everything due by now, at most max_batch reports.
            stop = int(np.searchsorted(self._t_pace, now - self._offset_s, "right"))
            stop = max(self._i + 1, min(stop, self._i + self.max_batch, self._hi))
            vnow = now
        else:
            stop = min(self._i + self.max_batch, self._hi)
            vnow = float(self._t_pace[stop - 1] + self._offset_s)
        batch = self._feed(self._i, stop)
        self._i = stop
        with self._lock:
            self._vclock = vnow
        return batch

    def _feed(self, i: int, j: int) -> SampleBatch:
        cap = self.capture
        assert cap is not None  # read() checked that the capture is open
        t = self._t_host[i:j] + self._offset_s
        if j - i <= SCALAR_MAX or not np.all(cap.in_len[i:j] == 64):
            buf: NDArray[np.uint8] | list[bytes] = cap.in_payloads(i, j)  # a real-time read: a report or two
        else:
            buf = cap.in_data(i, j)
        with self._lock:
            return self._stream.feed_array(buf, t)

    def close(self) -> None:
        with self._lock:
            if self._state != LinkState.ENDED:
                self._state = LinkState.DISCONNECTED

    def clock(self) -> float:
        with self._lock:
            if self.capture is None:
                return 0.0
            return self._virtual_now() if self.speed > 0 and self._i < self._hi else self._vclock

    @property
    def progress(self) -> float:
        """Fraction of the selected range delivered in the current pass (0..1)."""
        if self.capture is None:
            return 0.0
        return (self._i - self._lo) / max(1, self._hi - self._lo)

    def get_feature(self, report_id: int) -> bytes:
        if self.capture is None:
            raise SensorError("ReplaySource.get_feature before open()")
        data = self._answers.get(report_id)
        if data is None:
            raise SensorError(
                f"the capture has no answer for feature report {report_id} and there is no DK2 default"
            )
        return data

    def set_feature(self, data: bytes) -> None:
        if not data:
            raise ValueError("empty feature report")
        if data[0] in codec.FORBIDDEN_SET_IDS:
            raise SensorError(
                f"refusing to SET feature report {data[0]} ({codec.REPORT_NAMES.get(data[0], '?')}): "
                "6 reboots into the bootloader, 8 switches a DK2 to the DK1 stream format"
            )
        self.sets.append(bytes(data))


def parse_device(text: str) -> tuple[int, int]:
    """``BUS:DEV`` (e.g. ``3:7``) as the (bus, devnum) pair ``ReplaySource(device=...)`` takes."""
    try:
        bus, dev = (int(x) for x in text.split(":"))
    except ValueError:
        raise ValueError(f"device wants BUS:DEV (e.g. 3:7), got {text!r}") from None
    return bus, dev


def from_spec(spec: SourceSpec, /, **opts: Any) -> ReplaySource:
    """``replay:PATH?speed=1&loop=1&start=S&seconds=S&end=S&device=BUS:DEV&max_capture_mb=N`` (or a
    bare path).

    ``seconds`` is the length played from ``start`` (``end`` = ``start`` + ``seconds``);
    ``max_capture_mb`` bounds the decompressed capture (MiB); ``opts`` are ReplaySource's keyword
    arguments and override the spec."""
    from riftd.drivers.registry import SourceSpecError

    spec.check_params(("speed", "loop", "start", "seconds", "end", "device", "max_capture_mb"))
    if not spec.target:
        raise SourceSpecError(f"source {spec.text!r}: replay: needs a capture path (replay:PATH)")
    if "seconds" in spec.params and "end" in spec.params:
        raise SourceSpecError(f"source {spec.text!r}: give seconds or end, not both")
    kwargs: dict[str, Any] = {}
    for name, key in (("speed", "speed"), ("start", "start_s"), ("end", "end_s")):
        value = spec.get_float(name)
        if value is not None:
            kwargs[key] = value
    if "loop" in spec.params:
        kwargs["loop"] = spec.get_bool("loop")
    seconds = spec.get_float("seconds")
    if seconds is not None:
        kwargs["end_s"] = kwargs.get("start_s", 0.0) + seconds
    max_mb = spec.get_float("max_capture_mb")
    if max_mb is not None:
        try:
            kwargs["max_bytes"] = max_capture_bytes(max_mb)
        except ValueError as exc:
            raise SourceSpecError(f"source {spec.text!r}: {exc}") from None
    if spec.params.get("device"):
        try:
            kwargs["device"] = parse_device(spec.params["device"])
        except ValueError as exc:
            raise SourceSpecError(f"source {spec.text!r}: {exc}") from None
    kwargs.update(opts)
    try:
        return ReplaySource(spec.target, **kwargs)
    except ValueError as exc:
        raise SourceSpecError(f"source {spec.text!r}: {exc}") from None
