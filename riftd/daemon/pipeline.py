"""One pipeline, live or replayed: sensor source -> tracker -> frame loop -> frame records and stats.

Threads, and why:
- the *reader* thread pulls batches from the SensorSource and feeds the tracker. It never waits for
  rendering, so no sample is lost to a slow frame;
- the *frame* thread owns the GL context (contexts are bound to one thread), latches a predicted
  pose for each frame and raycasts it;
- the *writer* thread encodes PNGs (snapshots, ``--out``; :mod:`riftd.daemon.snapshots`) so the frame thread
  does not stall on zlib.

Frame timing (:mod:`riftd.daemon.frame_slots`). Frame slot k has time T_k on the source's clock
(``source.clock()``): the wall clock live, the capture's clock in replay. Its pose is predicted to the
slot's display time, from the tracker state that holds every sample that had arrived by T_k:
- live, the frame thread sleeps until T_k and latches the newest pose just before dispatch;
- with a virtual clock (replay), the reader latches slot k itself when it meets the first sample that
  arrived after T_k (before feeding that sample). The pose of frame k is then a function of the
  capture and config only, so two replays give the same poses, trace and ray counts. With
  ``realtime`` (speed > 0) a renderer slower than the target rate renders the newest latched slot and
  counts the ones it skipped; at speed 0 (``realtime=False``) it renders every slot, waiting for the
  reader, never the reverse.

A runtime config change takes effect at one slot: each latch carries the config snapshot it was
latched under, and the frame made from it uses that snapshot for everything (prediction, frame rate,
render settings). ``change_config`` tells which frame was the first made with the new settings.

The tracker is thread-safe (its own lock; :class:`riftd.core.contracts.Tracker`); everything else shared
between threads is swapped as a whole (pose snapshot, config snapshot) or guarded by short locks that
are never held across I/O.
"""

from __future__ import annotations

import collections
import concurrent.futures
import logging
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from riftd.core.contracts import FrameRecord, PoseSnapshot, Renderer, Tracker, empty_rays, pose_json
from riftd.core.logs import RateLimitedLog
from riftd.core.sensor import EndOfStream, LinkState, SampleBatch, SensorError, SensorSource
from riftd.daemon.accounting import SampleAccounting
from riftd.daemon.config import Config, from_dotted, validate
from riftd.daemon.frame_slots import (
    HOST_JUMP_S,
    MAX_PENDING_LATCHES,
    Latch,
    LatchQueue,
    SlotClock,
    frames_expected,
)
from riftd.daemon.snapshots import SnapshotWriter

__all__ = ["MAX_PENDING_LATCHES", "ConfigChange", "Pipeline", "frames_expected"]

log = logging.getLogger("riftd.daemon.pipeline")

#: Seconds between attempts to open a live headset that was not there at start.
LIVE_OPEN_RETRY_S = 1.0
STARTING = "starting"  # pipeline state while the renderer starts (the source is already connected)


def default_tracker_factory(config: Config, device: Any) -> Tracker:
    from riftd.tracking import Tracker as VqfTracker

    tracker: Tracker = VqfTracker(
        mode=config["tracking.mode"], history_s=config["tracking.history_s"], device=device
    )
    return tracker


def _jsonable(v: Any) -> Any:
    """FrameStats fields -> plain JSON values (numpy ints, nested dicts of tiers/channels)."""
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple | np.ndarray):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


@dataclass
class ConfigChange:
    """An accepted `config.set`: what changed, and (once rendered) the index of the first frame made
    with it. ``first_frame`` stays pending while no frame is made (no samples yet, run over)."""

    changes: dict[str, dict[str, Any]]
    version: int
    first_frame: concurrent.futures.Future[int]


class _Observers:
    """The pipeline's observers, sorted by what they implement (``hasattr`` dispatch). Each list is
    replaced whole on ``add``, so the producing threads iterate without a lock."""

    def __init__(self) -> None:
        self.on_batch: list[Callable[[SampleBatch], None]] = []
        self.on_pose: list[Callable[[PoseSnapshot], None]] = []
        self.on_frame: list[Callable[[FrameRecord], None]] = []
        self.close: list[Callable[[], None]] = []

    def add(self, observer: object) -> None:
        for name in ("on_batch", "on_pose", "on_frame", "close"):
            fn = getattr(observer, name, None)
            if callable(fn):
                setattr(self, name, [*getattr(self, name), fn])


class Pipeline:
    """Runs a SensorSource through the tracker and the frame loop; the server reads from it.

    ``renderer_factory(config)`` is called on the frame thread and returns a
    :class:`riftd.core.contracts.Renderer` (see :class:`riftd.daemon.render_stage.RenderProcess`); ``None`` ticks
    frames without raycasting (``--no-render``).

    ``observers`` (and ``add_observer``): :class:`riftd.core.contracts.PipelineObserver` s.

    ``stage`` (:class:`riftd.daemon.present_stage.PresentStage`), the presentation stage, which also fills
    frame records: ``stage.on_open()`` after the source opened, ``stage(renderer, record, present)``
    on the frame thread after each render (its keys are set on the record before observers see it;
    ``present`` is the render process's present timing), ``stage.stats()`` merged into ``stats()``.
    It is an observer too (``on_batch``, ``close``).
    """

    def __init__(
        self,
        source: SensorSource,
        config: Config,
        *,
        renderer_factory: Callable[[Config], Renderer] | None = None,
        tracker_factory: Callable[[Config, Any], Tracker] = default_tracker_factory,
        realtime: bool = True,
        max_frames: int | None = None,
        out_dir: Path | None = None,
        trace_out: Any = None,
        stage: Any = None,
        observers: Iterable[object] = (),
    ):
        self.source = source
        self.config = config  # the live settings (`config.get`); frames use snapshots of it
        if not realtime and config["render.governor"]:
            # no frame deadline when every slot is rendered: the configured settings, frame for frame
            config.set({"render": {"governor": False}})
        self._renderer_factory = renderer_factory
        self._tracker_factory = tracker_factory
        self.realtime = realtime
        self.max_frames = max_frames
        self.out_dir = Path(out_dir) if out_dir else None
        self._trace_out = trace_out
        self._stage = stage
        self._faults = RateLimitedLog(log)
        self._observers = _Observers()
        self.reader_priority: str | None = None  # what the reader thread's priority request got
        self.pose_channel: Any = None  # the shared-memory pose writer, when one serves (riftd/api/shm.py)
        if stage is not None:
            self._observers.add(stage)
        for obs in observers:
            self._observers.add(obs)

        self.tracker: Tracker | None = None
        self._stop = threading.Event()
        self._done = threading.Event()
        self._threads: list[threading.Thread] = []
        self.started_wall: float | None = None
        self.error: str | None = None
        self.host_clock_jumps = 0  # host-time discontinuities seen while latching slots

        # config snapshots: one per `config.set`, carried by each latch
        self._config_lock = threading.Lock()
        self._settings: tuple[Config, int] = (config.snapshot(), 0)  # (snapshot, version), swapped whole
        self._config_version = 0
        self._pending_changes: list[ConfigChange] = []
        self._renderer_version = 0

        # reader -> frame thread
        self._latches = LatchQueue(on_overflow=self._latch_overflow)
        self._slots = SlotClock()
        self._next_slot = 0
        self._renderer_ready = threading.Event()

        self.accounting = SampleAccounting()
        self._pose_lock = threading.Lock()  # build-and-publish of the pose snapshot (reader, recenter)
        self._pose: tuple[PoseSnapshot, dict[str, Any]] | None = None

        self._frames: collections.deque[FrameRecord] = collections.deque(maxlen=config["render.ring_frames"])
        self.frames = 0
        self._live_skipped = 0
        self.rays_total = 0
        self._fps_window: collections.deque[float] = collections.deque(maxlen=64)
        self._snapshots = SnapshotWriter(on_out_error=self._out_failed)

    # ----------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Open the source, build the tracker and start the threads. Raises SensorError on open of a
        source that does not come back by itself (a capture)."""
        try:
            self.source.open()
            self._make_tracker()
            self._stage_opened()
        except SensorError as exc:
            if not self.source.capabilities.reconnects:
                raise
            # No headset (yet): serve that fact and keep trying; never make up a pose meanwhile.
            self.error = str(exc)
            log.warning("%s (retrying every %g s)", exc, LIVE_OPEN_RETRY_S)
        self.started_wall = time.monotonic()
        for name, target in (("riftd-reader", self._read_loop), ("riftd-frames", self._frame_loop)):
            t = threading.Thread(target=target, name=name, daemon=True)
            self._threads.append(t)
            t.start()
        self._threads.append(self._snapshots.start())

    def stop(self) -> None:
        """Ask every thread to finish (returns at once; ``join`` waits)."""
        self._stop.set()
        self._latches.wake()

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the threads, close the observers, then the source. True when all finished."""
        deadline = None if timeout is None else time.monotonic() + timeout
        for t in self._threads:
            t.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
        alive = [t.name for t in self._threads if t.is_alive()]
        if alive:
            log.error("pipeline threads still running after stop: %s", ", ".join(alive))
        else:
            # the presentation stage restores the headset's Display report: before the link closes
            for close in self._observers.close:
                try:
                    close()
                except Exception as exc:
                    log.error("observer %r: close failed: %s", close, exc)
            self.source.close()
        return not alive

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the pipeline has finished by itself (end of capture, --frames reached)."""
        return self._done.wait(timeout)

    @property
    def finished(self) -> bool:
        return self._done.is_set()

    def add_observer(self, observer: object) -> None:
        """Add a :class:`riftd.core.contracts.PipelineObserver` (any thread, any time)."""
        self._observers.add(observer)

    def _stage_opened(self) -> None:
        if self._stage is not None:
            try:
                self._stage.on_open()
            except Exception as exc:  # the latency tester is optional; tracking must go on
                log.error("presentation stage: on_open failed: %s", exc)

    def _make_tracker(self) -> None:
        self.tracker = self._tracker_factory(self.config, self.source.device)

    def _latch_overflow(self) -> None:
        self._faults("latch_overflow", "frame thread far behind the reader: oldest latched slot dropped")

    # ----------------------------------------------------------------- reader thread

    def _open_live(self) -> bool:
        """Retry opening a live source that was absent at start; True once it is open."""
        while self.tracker is None:
            if self._stop.wait(LIVE_OPEN_RETRY_S):
                return False
            try:
                self.source.open()
            except SensorError as exc:
                if str(exc) != self.error:
                    log.warning("%s", exc)
                self.error = str(exc)
                continue
            self._make_tracker()
            self._stage_opened()
            self.error = None
            log.info("headset found: %s", getattr(self.source.device, "serial", None) or "DK2")
        return True

    def _reader_latches(self, cfg: Config) -> bool:
        """Slots are latched by the reader on a virtual (capture) clock, unless free-running."""
        return self.source.capabilities.virtual_clock and cfg["render.fps"] != "max"

    def _read_loop(self) -> None:
        from riftd.daemon.priority import boost_current_thread

        self.reader_priority = boost_current_thread()  # ahead of the renderer, where permitted
        try:
            if not self._open_live():
                return
            tracker = self.tracker
            assert tracker is not None
            batches = self._sub_batches(tracker)
            if self._trace_out is not None:
                from riftd.tracking.trace import write_trace

                write_trace(batches, tracker, self._trace_out)
            else:
                for sub in batches:
                    tracker.update(sub.samples)
        except SensorError as exc:
            self.error = str(exc)
            log.error("sensor source failed: %s", exc)
        except Exception as exc:  # a bug must stop the run visibly, not leave a silent half-pipeline
            self.error = f"reader crashed: {exc!r}"
            log.exception("reader thread crashed")
        finally:
            self._latches.close()
            if self._trace_out is not None:
                try:
                    self._trace_out.flush()
                except (OSError, ValueError):
                    pass

    def _sub_batches(self, tracker: Tracker) -> Iterator[SampleBatch]:
        """Batches from the source, split at frame-slot boundaries so that each slot is latched with
        exactly the samples that arrived by its time (virtual clock); bookkeeping after each is fed."""
        caps = self.source.capabilities
        if caps.virtual_clock and not self.realtime:
            # Rendering every slot (speed 0): the reader may as well wait for the renderer to start.
            # In real time, samples and poses flow at once, live or replayed (the socket serves a pose
            # before the renderer has compiled its shaders); slots latched meanwhile are skipped.
            while not self._renderer_ready.wait(0.1):
                if self._stop.is_set():
                    return
        while not self._stop.is_set():
            try:
                batch = self.source.read(timeout_s=0.1)
            except EndOfStream:
                return
            except SensorError as exc:  # e.g. a damaged capture: its readable part was played
                self.error = str(exc)
                self._faults("source_error", str(exc), logging.ERROR)
                if caps.reconnects:
                    self._stop.wait(0.5)  # a live link retries by itself; do not spin on its error
                continue
            if batch is None or len(batch) == 0:
                continue
            self.accounting.delivered(batch)
            for on_batch in self._observers.on_batch:
                self._notify("on_batch", on_batch, batch)
            settings = self._settings
            if not self._reader_latches(settings[0]):
                self._slots.reset()  # fps "max" (or live): slots restart from here when latching resumes
                yield batch  # the consumer feeds the tracker before the generator resumes
                self._fed(batch, tracker)
                continue
            t_host = np.maximum.accumulate(batch.samples["t_host_s"])
            r_host = batch.reports["t_host_s"] if len(batch.reports) else np.zeros(0)
            if not self._slots.started:
                self._slots.start(float(t_host[0]), self._next_slot, settings[0]["render.fps"])
            i, n = 0, len(t_host)
            while i < n:
                settings = self._settings  # one snapshot per slot: its rate, prediction and settings
                fps = settings[0]["render.fps"]
                if fps == "max":  # switched to free-running mid-batch: feed the rest as it comes
                    rest = SampleBatch(batch.samples[i:], batch.reports[r_host >= t_host[i]])
                    yield rest
                    self._fed(rest, tracker)
                    self._slots.reset()
                    break
                if self._slots.rebase_on_jump(float(t_host[i]), self._next_slot, fps):
                    self._host_clock_jump(float(t_host[i]))
                slot_t = self._slots.time(self._next_slot, fps)
                if t_host[n - 1] <= slot_t:  # the usual case: the rest arrived before the slot
                    j = n
                else:
                    j = i + int(np.searchsorted(t_host[i:], slot_t, side="right"))
                if j > i:
                    if i == 0 and j == n:
                        sub = batch
                    else:
                        lo, hi = t_host[i], t_host[j - 1]
                        reports = (
                            batch.reports[(r_host >= lo) & (r_host <= hi)] if len(r_host) else batch.reports
                        )
                        sub = SampleBatch(batch.samples[i:j], reports)
                    yield sub
                    self._fed(sub, tracker)
                    i = j
                if self._stop.is_set():
                    if i < n:  # finish the batch in hand: a stop never strands samples already read
                        rest = SampleBatch(
                            batch.samples[i:],
                            batch.reports[r_host >= t_host[i]] if len(r_host) else batch.reports,
                        )
                        yield rest
                        self._fed(rest, tracker)
                    return
                if j < n:
                    self._latches.put(self._make_latch(tracker, self._next_slot, slot_t, settings))
                    self._next_slot += 1

    def _out_failed(self, message: str) -> None:
        """An --out frame could not be written (a full disk): the run says so and exits non-zero."""
        if self.error is None:
            self.error = f"--out: {message} (later frames are counted in png_write_errors)"

    def _host_clock_jump(self, t_host: float) -> None:
        """Counted, warned about once per interval; the slots go on from the new time."""
        self.host_clock_jumps += 1
        self._faults(
            "host_clock_jump",
            f"host time jumped to {t_host:.6f} s (more than {HOST_JUMP_S:g} s from the frame slot): "
            "a clock discontinuity; frame slots restart there",
        )

    def _fed(self, sub: SampleBatch, tracker: Tracker) -> None:
        """After the tracker has consumed ``sub``: accounting, the pose snapshot, the observers."""
        self.accounting.consumed(sub)
        first = self._pose is None
        pose = self._publish_pose(tracker)
        if first:
            self._latches.wake()  # a free-running frame thread waits for the first pose
        for on_pose in self._observers.on_pose:
            self._notify("on_pose", on_pose, pose)

    def _publish_pose(self, tracker: Tracker) -> PoseSnapshot:
        """The one place a pose snapshot is built (after each batch fed, and after a recenter)."""
        acc = self.accounting
        with self._pose_lock:
            snap = PoseSnapshot(
                t=float("nan") if acc.t_host_last is None else acc.t_host_last,
                t_device_s=float(tracker.t),
                q=_tuple4(tracker.orientation),
                angular_velocity=_tuple3(tracker.angular_velocity),
                sample_count=-1 if acc.count_last is None else acc.count_last,
                status=str(self.source.state),
            )
            self._pose = (snap, snap.to_json())
        return snap

    def _notify(self, what: str, fn: Callable[[Any], None], item: Any) -> None:
        try:
            fn(item)
        except Exception:
            self._faults(
                f"observer_{what}", f"an observer's {what} raised; the pipeline goes on", logging.ERROR
            )

    # ----------------------------------------------------------------- latching

    def _make_latch(self, tracker: Tracker, index: int, t_slot: float, settings: tuple[Config, int]) -> Latch:
        """Latch the pose for the slot at source time ``t_slot`` under settings ``cfg``. The display time
        on the device clock is the newest sample's device time plus the time since it arrived plus the
        display delay. (Live, a sample fused between reading ``t`` and predicting moves the tracker on;
        the pose is still predicted to ``t_display``.)"""
        cfg, version = settings
        t_last = self.accounting.t_host_last
        t_sample = float(tracker.t)
        since = 0.0 if t_last is None else max(0.0, t_slot - t_last)
        t_display = t_sample + since + cfg["tracking.display_delay_s"]
        method = cfg["tracking.prediction"]
        if method == "off":
            q = np.asarray(tracker.orientation, float).copy()
        else:
            p = tracker.predict(t_display, method=method, speed_scaled=cfg["tracking.speed_scaled"])
            q = np.asarray(p.q, float).copy()
        return Latch(
            index,
            t_slot,
            q,
            t_sample,
            t_display,
            self.accounting.fed,
            time.perf_counter(),
            self.source.clock(),
            cfg,
            version,
        )

    # ----------------------------------------------------------------- frame thread

    def _frame_loop(self) -> None:
        renderer: Renderer | None = None
        try:
            try:
                if self._renderer_factory is not None and self.config["render.enabled"]:
                    renderer = self._renderer_factory(self._settings[0])
            finally:
                self._renderer_ready.set()
            if self.source.capabilities.virtual_clock:
                self._replay_frames(renderer)
            else:
                self._live_frames(renderer)
        except Exception as exc:
            self.error = f"frame loop crashed: {exc!r}"
            log.exception("frame thread crashed")
        finally:
            if renderer is not None:
                try:
                    if self.frames and self._snapshots.last_image is None:
                        self._snapshots.last_image = renderer.read_image()
                except Exception:
                    log.exception("could not read back the last frame")
                renderer.close()
            self._snapshots.close()
            self._done.set()

    def _serve_snapshots(self, renderer: Renderer | None) -> None:
        if self._snapshots.pending:
            self._snapshots.serve(renderer.read_image if renderer is not None and self.frames else None)

    def _interrupt_wait(self) -> bool:
        return self._stop.is_set() or self._snapshots.pending or self._settings[0]["render.fps"] == "max"

    def _replay_frames(self, renderer: Renderer | None) -> None:
        while not self._stop.is_set():
            settings = self._settings
            if settings[0]["render.fps"] == "max" and self._latches.empty():
                # free-running (slots latched before the switch are rendered first: they are due)
                tracker = self.tracker
                t_last = self.accounting.t_host_last
                if tracker is None or t_last is None:
                    if self._latches.closed:
                        return
                    self._latches.wait_for(self._first_pose_or_over, 0.5)
                    continue
                latch = self._make_latch(tracker, self.frames, t_last, settings)
                if self._settings is not settings:
                    continue  # changed meanwhile: slots may have restarted behind t_last
            else:
                got = self._latches.take(
                    catch_up=self.realtime and renderer is not None, interrupt=self._interrupt_wait
                )
                if got is None:
                    self._serve_snapshots(renderer)
                    if self._latches.drained() or self._stop.is_set():
                        return
                    continue
                latch = got
            self._frame(renderer, latch)
            if self.max_frames is not None and self.frames >= self.max_frames:
                self.stop()
                return

    def _first_pose_or_over(self) -> bool:
        return (
            self._stop.is_set()
            or self._latches.closed
            or self._snapshots.pending
            or (self.tracker is not None and self.accounting.t_host_last is not None)
        )

    def _live_frames(self, renderer: Renderer | None) -> None:
        """Live: sleep to each slot on the source clock, latch the newest pose just before dispatch.
        No frame is made before the headset has delivered a sample (never invent a pose)."""
        clock = self.source.clock
        next_t = clock()
        index = 0
        while not self._stop.is_set():
            settings = self._settings
            fps = settings[0]["render.fps"]
            tracker = self.tracker
            if tracker is None or self.accounting.fed == 0 or self.source.state != LinkState.CONNECTED:
                self._serve_snapshots(renderer)
                self._stop.wait(0.05)
                next_t = clock()
                continue
            if fps != "max":
                period = 1.0 / fps
                wait = next_t - clock()
                if wait > 0:
                    self._stop.wait(wait)
                    settings = self._settings  # a change made while sleeping applies to this slot
                elif -wait > period:
                    missed = int(-wait / period)
                    self._live_skipped += missed
                    index += missed
                    next_t += missed * period
            else:
                next_t = clock()
            self._serve_snapshots(renderer)
            self._frame(renderer, self._make_latch(tracker, index, next_t, settings))
            index += 1
            if fps != "max":
                next_t += 1.0 / fps
            if self.max_frames is not None and self.frames >= self.max_frames:
                self.stop()
                return

    def _frame(self, renderer: Renderer | None, latch: Latch) -> None:
        cfg = latch.config
        if renderer is not None and latch.config_version != self._renderer_version:
            self._renderer_version = latch.config_version
            renderer.apply(cfg)
        wall0 = time.perf_counter()
        record = FrameRecord(
            index=latch.index,
            t=latch.t,
            t_sample=latch.t_sample,
            t_display=latch.t_display,
            prediction_s=latch.t_display - latch.t_sample,
            q=[float(x) for x in latch.q],
            samples=latch.samples,
            mode=cfg["render.mode"],
            chroma=cfg["render.chroma"],
            rendered=renderer is not None,
            rays=empty_rays(),
        )
        present = None
        tracker = self.tracker
        if renderer is not None and tracker is not None:
            eyes = tracker.eye_positions(latch.q, cfg["render.ipd_m"])
            record.t_latch_host = latch.t_latch_host
            record.t_dispatch_host = self.source.clock()
            # gaze comes from the settings (config); index tags what a presentation window shows
            stats = renderer.render(latch.q, eye_positions=eyes, index=latch.index)
            record.rays.update(_jsonable(dict(stats.rays)))
            record.pixels_reconstructed = int(stats.pixels_reconstructed)
            record.gpu_ms = float(stats.gpu_ms)
            record.wall_ms = float(stats.wall_ms)
            record.governor = getattr(stats, "extra", {}).get("governor")
            present = getattr(stats, "present", None)
        record.latch_to_dispatch_ms = (wall0 - latch.latched_wall) * 1e3
        if self._stage is not None and renderer is not None:
            record.update(self._stage(renderer, record, present))
        record.frame_ms = (time.perf_counter() - wall0) * 1e3
        self.rays_total += record.rays_total
        self._frames.append(record)
        self.frames += 1
        self._fps_window.append(time.monotonic())
        self._resolve_changes(latch)
        if renderer is not None and self.out_dir is not None:
            self._snapshots.write(renderer.read_image(), self.out_dir / f"frame_{latch.index:06d}.png")
        self._serve_snapshots(renderer)
        for on_frame in self._observers.on_frame:
            self._notify("on_frame", on_frame, record)

    def _resolve_changes(self, latch: Latch) -> None:
        """Tell each config change made for this frame's snapshot (or an older one) its first frame."""
        if not self._pending_changes:
            return
        with self._config_lock:
            done = [c for c in self._pending_changes if c.version <= latch.config_version]
            self._pending_changes = [c for c in self._pending_changes if c.version > latch.config_version]
        for change in done:
            change.first_frame.set_result(latch.index)

    # ----------------------------------------------------------------- snapshots

    def request_snapshot(self, path: Path) -> concurrent.futures.Future[str]:
        """PNG of the last rendered frame, written by the writer thread; the future gives the path."""
        if self._renderer_factory is None or not self.config["render.enabled"]:
            return self._snapshots.fail("rendering is off (--no-render): there is no frame to snapshot")
        fut = self._snapshots.request(Path(path))
        self._latches.wake()
        return fut

    # ----------------------------------------------------------------- queries (any thread)

    def change_config(self, params: dict[str, Any]) -> ConfigChange:
        """Validate and apply a runtime change (raises ConfigError). It takes effect from the next slot
        latched; ``first_frame`` resolves to that frame's index once it is made."""
        changes = validate(from_dotted(params), source="config.set", runtime=True)
        scene = changes.get("render", {}).get("scene")
        check_scene = getattr(self._renderer_factory, "check_scene", None)
        if scene is not None and check_scene is not None:
            check_scene(scene)  # raises ConfigError naming the scene file's problem
        with self._config_lock:
            self.config.set(changes)
            self._config_version += 1
            change = ConfigChange(changes, self._config_version, concurrent.futures.Future())
            self._pending_changes.append(change)
            self._settings = (self.config.snapshot(), self._config_version)
        self._latches.wake()
        return change

    def set_config(self, params: dict[str, Any]) -> dict[str, Any]:
        """``change_config`` for callers that need only what changed."""
        return self.change_config(params).changes

    def recenter(self) -> None:
        tracker = self.tracker
        if tracker is None:
            raise RuntimeError("tracker not started")
        tracker.recenter()
        self._publish_pose(tracker)

    @property
    def latest_pose(self) -> PoseSnapshot | None:
        """The newest pose (lock-free: swapped whole after each batch)."""
        pose = self._pose
        return None if pose is None else pose[0]

    @property
    def pose_snapshot(self) -> dict[str, Any] | None:
        """The newest pose as the socket API shows it; the same dict object until the next pose."""
        pose = self._pose
        return None if pose is None else pose[1]

    def pose(self, at: float | None = None) -> dict[str, Any] | None:
        """Latest pose (lock-free snapshot), or the pose at device time ``at`` (history or prediction)."""
        if at is None:
            return self.pose_snapshot
        tracker = self.tracker
        if self._pose is None or tracker is None:
            return None
        p = tracker.pose_at(float(at))
        return pose_json(p.t, p.q, p.angular_velocity, p.predicted)

    def state(self) -> str:
        """The source's link state, ``ended`` once a finite source is done, and ``starting`` while the
        source is connected but the renderer is still starting (samples and poses already flow in real
        time; ``state_reason`` in ``status`` says so)."""
        if self._done.is_set() and self.source.capabilities.finite:
            return LinkState.ENDED.value
        st = self.source.state
        value = st.value if hasattr(st, "value") else str(st)
        if value == LinkState.CONNECTED.value and self._renderer_starting():
            return STARTING
        return value

    def _renderer_starting(self) -> bool:
        return (
            self.started_wall is not None
            and self._renderer_factory is not None
            and not self._renderer_ready.is_set()
            and not self._done.is_set()
        )

    def state_reason(self) -> str | None:
        """Why the state is what it is, where that is not obvious (``starting``), else None."""
        if self.state() != STARTING:
            return None
        flowing = "samples and poses are served meanwhile" if self.realtime else "samples wait for it"
        return f"the renderer is starting (GL context, shaders); {flowing}"

    @property
    def skipped_frames(self) -> int:
        """Slots never rendered: passed over catching up, dropped from a full queue, or missed live."""
        return self._latches.skipped + self._latches.dropped + self._live_skipped

    @property
    def samples_read(self) -> int:
        return self.accounting.read

    @property
    def samples_fed(self) -> int:
        return self.accounting.fed

    def status(self) -> dict[str, Any]:
        st = self.source.stats
        try:
            device = self.source.device.as_dict()
        except Exception:
            device = {}
        return {
            "source": self.source.kind,
            "state": self.state(),
            "state_reason": self.state_reason(),
            "device": device,
            "uptime_s": 0.0 if self.started_wall is None else time.monotonic() - self.started_wall,
            "samples": self.accounting.fed,
            "dropped_samples": int(st.dropped_samples),
            "malformed_reports": int(st.malformed_reports),
            "frames": self.frames,
            "skipped_frames": self.skipped_frames,
            "host_clock_jumps": self.host_clock_jumps,
            "png_write_errors": self._snapshots.out_failures,
            "t_device": self.accounting.t_device_last,
            "error": self.error,
            "pose_channel": None if self.pose_channel is None else self.pose_channel.status(),
        }

    def fps(self) -> float:
        w = list(self._fps_window)
        if len(w) < 2 or w[-1] <= w[0]:
            return 0.0
        return (len(w) - 1) / (w[-1] - w[0])

    def last_record(self) -> FrameRecord | None:
        try:
            return self._frames[-1]
        except IndexError:
            return None

    def last_frame(self) -> dict[str, Any] | None:
        rec = self.last_record()
        return None if rec is None else rec.to_json()

    def stats(self) -> dict[str, Any]:
        out = {
            "frames": self.frames,
            "fps": self.fps(),
            "target_fps": self.config["render.fps"],
            "skipped_frames": self.skipped_frames,
            "rays_total": self.rays_total,
            "last_frame": self.last_frame(),
            "governor": self._governor_state(),
        }
        if self._stage is not None:
            out.update(self._stage.stats())  # "latency", "display"
        return out

    def _governor_state(self) -> dict[str, Any] | None:
        """The frame-time governor's state after the newest rendered frame (None: off or no frame)."""
        try:
            return self._frames[-1].governor
        except IndexError:
            return None

    def recent_records(self, n: int) -> list[FrameRecord]:
        frames = list(self._frames)
        return frames[-n:] if n > 0 else []

    def recent_frames(self, n: int) -> list[dict[str, Any]]:
        return [r.to_json() for r in self.recent_records(n)]

    def continuity(self) -> dict[str, int]:
        """Sample accounting (:class:`riftd.daemon.accounting.SampleAccounting`)."""
        return self.accounting.continuity(reader_done=self._latches.closed)

    @property
    def sample_gaps(self) -> int:
        return self.accounting.source_gaps.gaps

    @property
    def gap_samples(self) -> int:
        return self.accounting.source_gaps.missing


def _tuple4(v: Any) -> tuple[float, float, float, float]:
    a = [float(x) for x in v]
    return (a[0], a[1], a[2], a[3])


def _tuple3(v: Any) -> tuple[float, float, float]:
    a = [float(x) for x in v]
    return (a[0], a[1], a[2])
