"""A simulated DK2 panel and clock for latency tests: plays the headset's part in the FrameID loop.

The headset has its own microsecond clock, which runs ``skew`` fast or slow against the host's (crystals
differ by tens of ppm) and may drift. Reports reach the host after a transport delay that is never below a
fixed minimum and has a one-sided tail (``TransportJitter``). The panel (``SimulatedPanel``) starts
scanning out a presented frame a chosen ``delay_s`` after it was presented (device clock), keeps the last
frame on when nothing new came (a repeated FrameID), and drops frames that were replaced before their
vsync. It writes the (FrameCount, FrameTimestamp, FrameID) of the latest vsync into every IN report, with
FrameID settling ``id_settle_s`` after the vsync (the firmware reads the pixel during the scan).

``synthetic_run`` builds a whole run (REPORT_DTYPE rows plus frame records plus the truth) in numpy for
the estimator tests; ``FakeHeadset`` (a fake DK2 HID device) plays ``SimulatedPanel`` live, and
``latency_loop`` runs the FrameID loop through a presenter in this process (the window-loop tests).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from riftd.latency import PresentedFrame


@dataclass
class DeviceClock:
    """device = (host - host0) * (1 + skew + drift_per_s * (host - host0) / 2): a skew that changes linearly."""

    host0: float = 0.0
    skew: float = 80e-6
    drift_per_s: float = 0.0  # change of skew per second (temperature)

    def device(self, t_host: np.ndarray | float) -> np.ndarray | float:
        dt = np.asarray(t_host, dtype=float) - self.host0
        return dt * (1.0 + self.skew + 0.5 * self.drift_per_s * dt)

    def host(self, t_device: np.ndarray | float) -> np.ndarray | float:
        # Invert the quadratic with Newton steps (converges in 2-3 for ppm-sized terms).
        d = np.asarray(t_device, dtype=float)
        x = d / (1.0 + self.skew)
        for _ in range(4):
            f = x * (1.0 + self.skew + 0.5 * self.drift_per_s * x) - d
            fp = 1.0 + self.skew + self.drift_per_s * x
            x = x - f / fp
        return x + self.host0


@dataclass
class TransportJitter:
    """USB + scheduling delay: min_s + exponential(mean_s), plus rare late spikes and whole stalls."""

    min_s: float = 80e-6
    mean_s: float = 300e-6
    spike_p: float = 0.02
    spike_s: float = 4e-3
    stall_every_s: float = 3.0  # a reader stall: every report in stall_s arrives at its end
    stall_s: float = 40e-3

    def delays(self, t_emit_host: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        n = t_emit_host.size
        d = self.min_s + rng.exponential(self.mean_s, n)
        spikes = rng.random(n) < self.spike_p
        d[spikes] += rng.uniform(0, self.spike_s, int(spikes.sum()))
        arrive = t_emit_host + d
        if self.stall_every_s > 0:
            phase = np.mod(t_emit_host, self.stall_every_s)
            in_stall = phase < self.stall_s
            stall_end = t_emit_host - phase + self.stall_s
            arrive = np.where(in_stall, np.maximum(arrive, stall_end), arrive)
        return np.maximum.accumulate(arrive)  # one pipe: reports never overtake each other


@dataclass
class SimulatedPanel:
    """The panel's side of the latency tester, on the device clock."""

    delay_s: float
    refresh_hz: float = 75.0
    id_settle_s: float = 1.5e-3
    _vsync_t: list[float] = field(default_factory=list)  # device time of each vsync
    _vsync_id: list[int] = field(default_factory=list)
    _vsync_frame: list[int] = field(default_factory=list)  # frame first shown at this vsync, -1: a repeat
    shown: dict[int, float] = field(default_factory=dict)  # frame index -> device time of its first vsync
    _anonymous: int = 0

    def present(self, index: int, t_present_device: float) -> None:
        """A frame was presented at ``t_present_device``; it starts its scan-out ``delay_s`` later."""
        self._add(index % 256, index, t_present_device)

    def present_id(self, frame_id: int, t_present_device: float) -> None:
        """Like ``present`` when only the frame's FrameID (its top-left green) is known."""
        self._anonymous += 1
        self._add(frame_id, -1 - self._anonymous, t_present_device)  # keys -2, -3, ...: never reused

    def _add(self, frame_id: int, index: int, t_present_device: float) -> None:
        t_v = round((t_present_device + self.delay_s) * 1e6) / 1e6  # FrameTimestamp is whole microseconds
        period = 1.0 / self.refresh_hz
        # A frame whose vsync would come within half a period of a still pending one replaces it (that
        # frame is never scanned out). A vsync already past is history: reports have carried it.
        while self._vsync_t and self._vsync_t[-1] > max(t_v - 0.5 * period, t_present_device):
            self._vsync_t.pop()
            self._vsync_id.pop()
            replaced = self._vsync_frame.pop()
            self.shown.pop(replaced, None)
        # Nothing new for more than a frame period: the panel repeated the last frame at each period.
        if self._vsync_t:
            t = self._vsync_t[-1] + period
            while t < t_v - 0.5 * period:
                self._vsync_t.append(round(t * 1e6) / 1e6)
                self._vsync_id.append(self._vsync_id[-1])
                self._vsync_frame.append(-1)
                t += period
        self._vsync_t.append(t_v)
        self._vsync_id.append(frame_id)
        self._vsync_frame.append(index)
        self.shown[index] = t_v

    def state_at(self, t_device: float) -> tuple[int, float, int]:
        """(FrameCount, FrameTimestamp, FrameID) an IN report sampled at ``t_device`` carries."""
        i = bisect.bisect_right(self._vsync_t, t_device) - 1
        if i < 0:
            return 0, 0.0, 0
        fid = self._vsync_id[i]
        if t_device - self._vsync_t[i] < self.id_settle_s and i > 0:
            fid = self._vsync_id[i - 1]  # the pixel is read during the scan: the old value for a moment
        return i + 1, self._vsync_t[i], fid

    def states_at(self, t_device: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        vt = np.asarray(self._vsync_t, dtype=float)
        vid = np.asarray(self._vsync_id, dtype=np.int64)
        i = np.searchsorted(vt, t_device, side="right") - 1
        ok = i >= 0
        ic = np.clip(i, 0, None)
        count = np.where(ok, i + 1, 0)
        ts = np.where(ok, vt[ic] if vt.size else 0.0, 0.0)
        fid = np.where(ok, vid[ic] if vid.size else 0, 0)
        settling = ok & (i > 0) & (t_device - ts < self.id_settle_s)
        prev = vid[np.clip(i - 1, 0, None)] if vid.size else fid
        fid = np.where(settling, prev, fid)
        return count, ts, fid


@dataclass
class SyntheticRun:
    reports: np.ndarray  # REPORT_DTYPE, arrival order
    frames: list[PresentedFrame]
    panel: SimulatedPanel
    clock: DeviceClock
    t_present_device: dict[int, float]  # truth


def synthetic_run(
    delay_s: float,
    seconds: float = 12.0,
    fps: float = 75.0,
    seed: int = 0,
    clock: DeviceClock | None = None,
    jitter: TransportJitter | None = None,
    skip_every: int = 37,
    double_every: int = 53,
) -> SyntheticRun:
    """A whole run in numpy: 1 kHz reports, frames at ``fps``, a panel delaying each by ``delay_s``.

    Every ``skip_every``-th frame is late by 1.5 periods (the panel repeats the last frame), every
    ``double_every``-th frame is followed 1 ms later by another one (the first is never shown).
    """
    from riftd.core.sensor import REPORT_DTYPE

    rng = np.random.default_rng(seed)
    clock = clock or DeviceClock(host0=1000.0, skew=80e-6, drift_per_s=-1e-6)
    jitter = jitter or TransportJitter()
    panel = SimulatedPanel(delay_s=delay_s)
    frames: list[PresentedFrame] = []
    truth: dict[int, float] = {}
    t = clock.host0 + 0.5
    k = 0
    period = 1.0 / fps
    while t < clock.host0 + seconds - 0.2:
        t_present = t + rng.uniform(0.0, 1.5e-3)
        t_imu_dev = round(float(clock.device(t_present - 4e-3 - rng.uniform(0, 1e-3))) * 1e6) / 1e6
        t_pose = float(clock.host(t_imu_dev)) + 0.4e-3 + rng.uniform(0, 0.3e-3)
        t_dispatch = t_pose + 0.2e-3
        frames.append(PresentedFrame(k, t_imu_dev, t_pose, t_dispatch, t_present))
        truth[k] = float(clock.device(t_present))
        panel.present(k, truth[k])
        k += 1
        if double_every and k % double_every == 0:
            t_present2 = t_present + 1e-3
            t_imu2 = round(float(clock.device(t_present2 - 3e-3)) * 1e6) / 1e6
            frames.append(PresentedFrame(k, t_imu2, t_present2 - 2e-3, t_present2 - 1.8e-3, t_present2))
            truth[k] = float(clock.device(t_present2))
            panel.present(k, truth[k])
            k += 1
        t += 1.5 * period if (skip_every and k % skip_every == 0) else period
    # Reports: one per device millisecond; the newest sample's timestamp is the emission time.
    t_dev = np.arange(0.0, float(clock.device(clock.host0 + seconds)), 1e-3)
    t_emit_host = np.asarray(clock.host(t_dev))
    t_arrive = jitter.delays(t_emit_host, rng)
    count, ts, fid = panel.states_at(t_dev)
    rows = np.zeros(t_dev.size, REPORT_DTYPE)
    rows["t_host_s"] = t_arrive
    rows["t_device_s"] = t_dev
    rows["sample_count"] = np.arange(t_dev.size)
    rows["num_samples"] = 1
    rows["frame_count"] = count
    rows["frame_t_device_s"] = ts
    rows["frame_id"] = fid
    return SyntheticRun(rows, frames, panel, clock, truth)


def truth_present_to_vsync(run: SyntheticRun) -> dict[int, float]:
    """Injected delay per shown frame (exact, from the panel): first vsync minus present, device clock."""
    return {k: run.panel.shown[k] - run.t_present_device[k] for k in run.panel.shown}


def _fake_hid_device_class():
    from riftd.sim.dk2 import FakeHidDevice

    return FakeHidDevice


class FakeHeadset(_fake_hid_device_class()):
    """The fake DK2 ``FakeHidDevice`` (a hidapi ``device`` stand-in) that plays the panel's part in the FrameID loop.

    It keeps the base's feature GET/SET handling (SETs of Display 13 are stored and recorded in
    ``writes``), plugging and keep-alive, and replaces the served IN reports with live ones: one report
    (id 11, one still sample) per millisecond of its own drifting device clock, paced by the host clock,
    carrying the (FrameCount, FrameTimestamp, FrameID) of a ``SimulatedPanel``. The presentation path says
    what it delivered with ``delivered(green, t_present_host)``: ``green`` is read back from the presented
    framebuffer's top-left pixel (not riftd's own counter), so the loop checks the pixel that really went
    out. FrameID reads 0 while ReadPixel is off in the Display report, as on the headset. Like hidraw, at
    most 64 reports wait; older ones are dropped (``dropped``, counted from the first read on). Works with ``FakeHidModule`` and Dk2Link.
    """

    QUEUE = 64

    def __init__(self, delay_s: float, clock=None, skew: float = 80e-6, min_delay_s: float = 50e-6, **kw):
        import time

        from riftd.drivers.dk2 import codec

        features = dict(codec.default_feature_reports())
        display = codec.Display(
            brightness=255, flags=0x43, persistence=345, total_rows=1920
        )  # rolling, RP off
        features[13] = codec.encode_report(display)
        clock = clock or time.monotonic
        super().__init__((), features, clock=clock, **kw)
        self._codec = codec
        t0 = clock()
        self.device_clock = DeviceClock(host0=t0 - 1.0, skew=skew)  # the device has been up for 1 s
        self.panel = SimulatedPanel(delay_s=delay_s)
        self.min_delay_s = min_delay_s
        self._next_ms = math.ceil(float(self.device_clock.device(t0)) * 1e3)
        self._sample_count = 0
        self._pending: list[tuple[int, int]] = []
        self._last_read_ms = -1  # device tick of the newest report the host has read
        self.dropped = 0
        self.delivered_frames = 0
        #: frames told (``delivered``) after the host had already read reports from past their scan-out:
        #: those reports went out without the frame's ID, as they would have on a late present
        self.late_deliveries = 0

    # -- the presentation path's side --------------------------------------------------------------------
    def delivered(self, green: int, t_present_host: float) -> None:
        """A frame whose top-left green is ``green`` was presented at ``t_present_host``."""
        t_dev = float(self.device_clock.device(t_present_host))
        if (t_dev + self.panel.delay_s) * 1e3 < self._last_read_ms:
            self.late_deliveries += 1
        self.panel.present_id(int(green), t_dev)
        self.delivered_frames += 1

    @property
    def read_pixel(self) -> bool:
        return self._codec.decode_as(self._codec.Display, self.features[13]).read_pixel

    @property
    def feature_sets(self) -> list[bytes]:
        return self.sets

    # -- IN reports --------------------------------------------------------------------------------------
    def _due(self, now_host: float) -> list[tuple[int, int]]:
        """(device ms tick, sample count) of the reports emitted (+ the minimum transport delay) by
        ``now_host``. Their contents are encoded when read (``_encode``), from the panel's state at
        each report's own device tick: what the headset echoes is timed by its clock, not by when
        this thread got the CPU."""
        t_dev_now = float(self.device_clock.device(now_host - self.min_delay_s))
        last = math.floor(t_dev_now * 1e3)
        out = []
        if last - self._next_ms >= self.QUEUE:  # the reader fell behind: hidraw keeps the newest 64
            skip = last - self._next_ms - self.QUEUE + 1
            if self._last_read_ms >= 0:  # before the first read nobody was reading: nothing was lost
                self.dropped += skip
            self._sample_count += skip
            self._next_ms += skip
        while self._next_ms <= last:
            out.append((self._next_ms, self._sample_count))
            self._sample_count += 1
            self._next_ms += 1
        return out

    def _encode(self, tick_ms: int, sample_count: int) -> bytes:
        t_dev = tick_ms / 1e3
        count, ts, fid = self.panel.state_at(t_dev)
        rep = self._codec.TrackerReport(
            num_samples=1,
            sample_count=sample_count & 0xFFFF,
            temperature_c=30.0,
            timestamp_us=round(t_dev * 1e6) & 0xFFFFFFFF,
            accel=((0.0, 9.81, 0.0), (0.0, 0.0, 0.0)),
            gyro=((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
            frame_count=count & 0xFFFF,
            frame_timestamp_us=round(ts * 1e6) & 0xFFFFFFFF,
            frame_id=fid if self.read_pixel else 0,
        )
        self._last_read_ms = tick_ms
        return self._codec.encode_report(rep)

    def read(self, max_length: int = 64, timeout_ms: int = 0) -> list[int]:
        import time

        self._alive()
        if self.enforce_keepalive and self._expired():
            return []  # FW withholds IN reports after the command keep-alive expired
        deadline = self.clock() + max(timeout_ms, 0) / 1e3
        while True:
            self._pending.extend(self._due(self.clock()))
            if len(self._pending) > self.QUEUE:
                self.dropped += len(self._pending) - self.QUEUE
                del self._pending[: len(self._pending) - self.QUEUE]
            if self._pending:
                self.reads += 1
                return list(self._encode(*self._pending.pop(0))[:max_length])
            if (self.nonblocking and timeout_ms <= 0) or self.clock() >= deadline:
                return []
            time.sleep(2e-4)


class HidFeatures:
    """``get_feature``/``set_feature`` and ``latency_tester`` of a SensorSource over a hidapi-like device."""

    def __init__(self, device):
        self.device = device

    def latency_tester(self):
        from riftd.drivers.dk2.latency_tester import ReadPixelSwitch

        return ReadPixelSwitch(self)

    def get_feature(self, report_id: int) -> bytes:
        from riftd.drivers.dk2.codec import FEATURE_SIZES

        return bytes(self.device.get_feature_report(report_id, FEATURE_SIZES[report_id]))

    def set_feature(self, data: bytes) -> None:
        self.device.send_feature_report(bytes(data))


def latency_loop(
    presenter,
    headset: FakeHeadset,
    texture,
    seconds: float,
    fps: float = 75.0,
    tracker=None,
    progress=None,
    source=None,
):
    """Run the FrameID loop for ``seconds``: a reader thread decodes the headset's reports with the
    daemon's SampleStream and feeds a LatencyTracker; this thread presents a frame per slot at ``fps``
    with the newest IMU sample's device time as its pose sample, and tells the headset the top-left
    green it read back. ReadPixel is switched on for the run and restored afterwards. Reader and
    presenter share this process, so the presenter's GL calls can delay the reader: a harness for the
    window tests; `riftd bench latency` measures through the daemon's own path instead.

    ``source``: a SensorSource on the headset (e.g. ``Dk2Link(hid_module=FakeHidModule(headset))``, opened)
    to read through instead of the raw device.

    Returns ``(tracker, delivered)`` where ``delivered`` maps frame index -> green read back.
    """
    import threading
    import time

    from riftd.drivers.dk2.stream import SampleStream
    from riftd.latency import LatencyTracker

    tracker = tracker or LatencyTracker()
    stream = SampleStream()
    newest = {"t": None}
    stop = threading.Event()
    lock = threading.Lock()

    def next_batch():
        if source is not None:
            return source.read(timeout_s=0.05)
        data = headset.read(64, 50)
        return stream.feed(bytes(data), headset.clock()) if data else None

    def reader() -> None:
        while not stop.is_set():
            batch = next_batch()
            if batch is None:
                continue
            if len(batch.reports):
                tracker.feed_reports(batch.reports)
            if len(batch.samples):
                with lock:
                    newest["t"] = float(batch.samples["t_device_s"][-1])

    if source is None and not headset.opened:
        headset.open_path(headset.path)
    delivered: dict[int, int] = {}
    clock = headset.clock
    switch = (source if source is not None else HidFeatures(headset)).latency_tester()
    if switch is None or not switch.enable():
        raise RuntimeError(switch.error if switch is not None else "the source has no latency tester")
    try:
        th = threading.Thread(target=reader, name="latency-loop-reader", daemon=True)
        th.start()
        try:
            t_end = clock() + seconds
            next_t = clock()
            index = 0
            while clock() < t_end:
                wait = next_t - clock()
                if wait > 0:
                    time.sleep(wait)
                next_t += 1.0 / fps
                with lock:
                    t_imu = newest["t"]
                if t_imu is None:
                    continue
                t_pose = clock()
                t_dispatch = clock()
                timing, _ = presenter.present(texture, index, probe=True)
                green = int(timing.first_pixel[1])
                headset.delivered(green, timing.t_present)
                delivered[index] = green
                tracker.add_frame(PresentedFrame(index, t_imu, t_pose, t_dispatch, timing.t_present))
                index += 1
                if progress is not None:
                    progress(index)
            # Let the last frames reach their vsync and be reported.
            time.sleep(headset.panel.delay_s + 0.05)
        finally:
            stop.set()
            th.join(2.0)
    finally:
        switch.restore()
    tracker.finish()
    return tracker, delivered


def write_run_capture(run: SyntheticRun, path, device_t0_us: int = 4_294_000_000) -> None:
    """Record a synthetic run like ``riftd run --record``: the IN reports as a usbmon pcapng and the frame
    records beside it (``frame_log_path``). ``device_t0_us`` near 2^32 makes the device clock wrap."""
    from riftd.drivers.dk2 import codec
    from riftd.drivers.usbmon import CaptureWriter
    from riftd.latency import FrameLogWriter, frame_log_path

    r = run.reports
    with CaptureWriter(path) as w:
        for row in r:
            rep = codec.TrackerReport(
                num_samples=1,
                sample_count=int(row["sample_count"]) & 0xFFFF,
                temperature_c=30.0,
                timestamp_us=(device_t0_us + round(float(row["t_device_s"]) * 1e6)) & 0xFFFFFFFF,
                accel=((0.0, 9.81, 0.0), (0.0, 0.0, 0.0)),
                frame_count=int(row["frame_count"]) & 0xFFFF,
                frame_timestamp_us=(device_t0_us + round(float(row["frame_t_device_s"]) * 1e6)) & 0xFFFFFFFF,
                frame_id=int(row["frame_id"]),
            )
            w.write_in(float(row["t_host_s"]), codec.encode_report(rep))
    with FrameLogWriter(frame_log_path(path), {"display": "synthetic", "capture_clock_offset_s": 0.0}) as log:
        for f in run.frames:
            log.write(f)
