"""One pipeline, live or replayed: sensor source -> tracker -> frame loop -> frame records and stats.

Threads, and why:
- the *reader* thread pulls batches from the SensorSource and feeds the tracker. It never waits for
  rendering, so no sample is lost to a slow frame;
- the *frame* thread owns the GL context (contexts are bound to one thread), latches a predicted
  pose for each frame and raycasts it;
- the *writer* thread encodes PNGs (snapshots, ``--out``) so the frame thread does not stall on zlib.

Frame timing. Frame slot k has time T_k on the source's clock (``source.clock()``): the wall clock
live, the capture's clock in replay. Its pose is predicted to the slot's display time, from the
tracker state that holds every sample that had arrived by T_k:
- live, the frame thread sleeps until T_k and latches the newest pose just before dispatch;
- in replay, the reader latches slot k itself when it meets the first sample that arrived after T_k
  (before feeding that sample). The pose of frame k is then a function of the capture and config
  only, so two replays give the same poses, trace and ray counts. With ``realtime`` (speed > 0) a
  renderer slower than the target rate renders the newest latched slot and counts the ones it
  skipped; at speed 0 (``realtime=False``) it renders every slot, waiting for the reader, never the
  reverse.

Everything shared between threads is either swapped as a whole (pose snapshot, config) or guarded
by short locks that are never held across I/O.
"""

from __future__ import annotations

import collections
import concurrent.futures
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from riftd.config import Config, from_dotted, validate
from riftd.drivers.base import EndOfStream, LinkState, SampleBatch, SensorError, SensorSource
from riftd.logs import RateLimitedLog

log = logging.getLogger("riftd.pipeline")

#: Keys of a frame record that the presentation path fills; None until a presenter runs.
PRESENT_KEYS = ("presented", "missed_vsync", "present_ms", "latency")
#: Seconds between attempts to open a live headset that was not there at start.
LIVE_OPEN_RETRY_S = 1.0
#: Latched-but-unrendered slots kept at most (speed 0 with --loop could otherwise grow forever).
MAX_PENDING_LATCHES = 100_000


@dataclass
class Latch:
    """The pose chosen for one frame slot, and where it came from."""

    index: int
    t: float  # slot time on the source clock (capture clock in replay)
    q: np.ndarray  # predicted head orientation (w, x, y, z)
    t_sample: float  # device time of the newest sample the tracker had
    t_display: float  # device time the pose was predicted to
    samples: int  # samples fed to the tracker when latched
    latched_wall: float  # time.perf_counter() at latch, for pose-to-dispatch timing
    t_latch_host: float  # source clock at latch


class _LockedTracker:
    """Forwards to the tracker, holding the pipeline's tracker lock around every method call, so the
    reader (and C's write_trace driving it) and the socket thread never interleave inside it."""

    def __init__(self, tracker: Any, lock: threading.Lock):
        self._tracker, self._lock = tracker, lock

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._tracker, name)
        if not callable(attr):
            with self._lock:
                return getattr(self._tracker, name)

        def locked(*args: Any, **kwargs: Any) -> Any:
            with self._lock:
                return attr(*args, **kwargs)

        return locked


def _pose_dict(p: Any) -> dict[str, Any]:
    return {
        "t": float(p.t),
        "q": [float(x) for x in p.q],
        "angular_velocity": [float(x) for x in p.angular_velocity],
        "predicted": bool(p.predicted),
    }


def _jsonable(v: Any) -> Any:
    """FrameStats fields -> plain JSON values (numpy ints, nested dicts of tiers/channels)."""
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple | np.ndarray):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def empty_rays() -> dict[str, Any]:
    return {
        "primary": 0,
        "primary_by_eye": [0, 0],
        "primary_by_tier": {},
        "primary_by_channel": {},
        "shadow": 0,
        "reflection": 0,
    }


def default_tracker_factory(config: Config, device: Any) -> Any:
    from riftd.tracking import Tracker

    return Tracker(mode=config["tracking.mode"], history_s=config["tracking.history_s"], device=device)


class Pipeline:
    """Runs a SensorSource through the tracker and the frame loop; the server reads from it.

    ``renderer_factory(config)`` is called on the frame thread and returns an object with
    ``render(q, eye_positions, gaze) -> FrameStats``, ``read_image()``, ``apply(config)`` and
    ``close()`` (see :class:`riftd.render_stage.RenderProcess`); ``None`` ticks frames without
    raycasting (``--no-render``).

    ``stage`` (:class:`riftd.present_stage.PresentStage`): ``stage.on_open()`` after the
    source opened, ``stage.on_batch(batch)`` on the reader thread for every batch, ``stage(renderer,
    record, present)`` on the frame thread after each render (its keys are merged into the record;
    ``present`` is the render process's present timing), ``stage.stats()`` merged into ``stats()``,
    ``stage.close()`` before the source closes.
    """

    def __init__(
        self,
        source: SensorSource,
        config: Config,
        *,
        renderer_factory: Callable[[Config], Any] | None = None,
        tracker_factory: Callable[[Config, Any], Any] = default_tracker_factory,
        realtime: bool = True,
        max_frames: int | None = None,
        out_dir: Path | None = None,
        trace_out: Any = None,
        stage: Any = None,
    ):
        self.source = source
        self.config = config
        self._renderer_factory = renderer_factory
        self._tracker_factory = tracker_factory
        self.realtime = realtime
        self.max_frames = max_frames
        self.out_dir = Path(out_dir) if out_dir else None
        self._trace_out = trace_out
        self._stage = stage
        self._faults = RateLimitedLog(log)

        self._lock = threading.Lock()  # the tracker
        self._tracker: Any = None
        self.tracker: Any = None  # _LockedTracker, for callers outside the pipeline
        self._stop = threading.Event()
        self._done = threading.Event()
        self._threads: list[threading.Thread] = []
        self.started_wall: float | None = None
        self.error: str | None = None

        # reader -> frame thread
        self._cv = threading.Condition()
        self._latches: collections.deque[Latch] = collections.deque()
        self._reader_done = False
        self._next_slot = 0
        self._slot_base: tuple[float, int, Any] | None = None  # (time, index, fps) slots count from
        self._renderer_version = 0

        # counters (written by one thread each; read anywhere)
        self._count_lock = threading.Lock()  # read/fed/in-flight change together
        self._in_flight = 0  # read from the source, not yet through the tracker
        self.samples_read = 0  # samples the source delivered
        self.samples_fed = 0  # samples the tracker consumed
        self._source_gaps = _CounterGaps()  # sample_count continuity as the source delivered it
        self._fed_gaps = _CounterGaps()  # ... and as the tracker received it
        self._t_host_last: float | None = None
        self._t_device_last: float | None = None
        self.pose_snapshot: dict[str, Any] | None = None

        self._frames: collections.deque[dict[str, Any]] = collections.deque(
            maxlen=config["render.ring_frames"]
        )
        self.frames = 0
        self.skipped_frames = 0
        self.rays_total = 0
        self._fps_window: collections.deque[float] = collections.deque(maxlen=64)
        self._frame_listeners: list[Callable[[dict], None]] = []
        self._renderer_ready = threading.Event()

        self._config_version = 0
        self._snapshot_requests: list[tuple[Path, concurrent.futures.Future]] = []
        self._last_image: np.ndarray | None = None
        self._writer_q: queue.Queue = queue.Queue(maxsize=8)

    # ----------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Open the source, build the tracker and start the threads. Raises SensorError on open."""
        try:
            self.source.open()
            self._make_tracker()
            self._stage_opened()
        except SensorError as exc:
            if self.source.kind == "replay":
                raise
            # No headset (yet): serve that fact and keep trying; never make up a pose meanwhile.
            self.error = str(exc)
            log.warning("%s (retrying every %g s)", exc, LIVE_OPEN_RETRY_S)
        self.started_wall = time.monotonic()
        for name, target in (
            ("riftd-reader", self._read_loop),
            ("riftd-frames", self._frame_loop),
            ("riftd-writer", self._write_loop),
        ):
            t = threading.Thread(target=target, name=name, daemon=True)
            self._threads.append(t)
            t.start()

    def stop(self) -> None:
        """Ask every thread to finish (returns at once; ``join`` waits)."""
        self._stop.set()
        with self._cv:
            self._cv.notify_all()

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the reader and frame threads, then close the source. True when all finished."""
        deadline = None if timeout is None else time.monotonic() + timeout
        for t in self._threads:
            t.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
        alive = [t.name for t in self._threads if t.is_alive()]
        if alive:
            log.error("pipeline threads still running after stop: %s", ", ".join(alive))
        else:
            if self._stage is not None:
                try:
                    self._stage.close()  # restores the headset's Display report: before the link closes
                except Exception as exc:
                    log.error("presentation stage: close failed: %s", exc)
            self.source.close()
        return not alive

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the pipeline has finished by itself (end of capture, --frames reached)."""
        return self._done.wait(timeout)

    @property
    def finished(self) -> bool:
        return self._done.is_set()

    def add_frame_listener(self, fn: Callable[[dict], None]) -> None:
        """``fn(record)`` is called on the frame thread after each frame; it must not block."""
        self._frame_listeners.append(fn)

    def _stage_opened(self) -> None:
        if self._stage is not None:
            try:
                self._stage.on_open()
            except Exception as exc:  # the latency tester is optional; tracking must go on
                log.error("presentation stage: on_open failed: %s", exc)

    def _make_tracker(self) -> None:
        tracker = self._tracker_factory(self.config, self.source.device)
        self.tracker = _LockedTracker(tracker, self._lock)
        self._tracker = tracker

    # ----------------------------------------------------------------- reader thread

    def _open_live(self) -> bool:
        """Retry opening a live source that was absent at start; True once it is open."""
        while self._tracker is None:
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

    @property
    def _reader_latches(self) -> bool:
        return self.source.kind == "replay" and self.config["render.fps"] != "max"

    def _read_loop(self) -> None:
        try:
            if not self._open_live():
                return
            batches = self._sub_batches()
            if self._trace_out is not None:
                from riftd.tracking.trace import write_trace

                write_trace(batches, self.tracker, self._trace_out)
            else:
                for sub in batches:
                    self.tracker.update(sub.samples)
        except SensorError as exc:
            self.error = str(exc)
            log.error("sensor source failed: %s", exc)
        except Exception as exc:  # a bug must stop the run visibly, not leave a silent half-pipeline
            self.error = f"reader crashed: {exc!r}"
            log.exception("reader thread crashed")
        finally:
            with self._cv:
                self._reader_done = True
                self._cv.notify_all()
            if self._trace_out is not None:
                try:
                    self._trace_out.flush()
                except (OSError, ValueError):
                    pass

    def _sub_batches(self) -> Iterator[SampleBatch]:
        """Batches from the source, split at frame-slot boundaries so that each slot is latched with
        exactly the samples that arrived by its time (replay); bookkeeping after each is fed."""
        if self.source.kind == "replay":
            # A replay's clock starts with its first read: let the renderer finish starting (process,
            # context, shader compile) first, or a real-time replay would lose its first seconds of
            # frames to start-up. Live, samples flow at once; this is the only wait on the renderer.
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
                if self.source.kind != "replay":
                    self._stop.wait(0.5)  # a live link retries by itself; do not spin on its error
                continue
            if batch is None or len(batch) == 0:
                continue
            self._account(batch)
            if not self._reader_latches:
                self._slot_base = None  # fps "max" (or live): slots restart from here when latching resumes
                yield batch  # the consumer feeds the tracker before the generator resumes
                self._fed(batch)
                continue
            t_host = np.maximum.accumulate(batch.samples["t_host_s"])
            r_host = batch.reports["t_host_s"] if len(batch.reports) else np.zeros(0)
            if self._slot_base is None:
                self._slot_base = (float(t_host[0]), self._next_slot, self.config["render.fps"])
            i, n = 0, len(t_host)
            while i < n:
                slot_t = self._slot_time(self._next_slot)
                j = i + int(np.searchsorted(t_host[i:], slot_t, side="right"))
                if j > i:
                    lo, hi = t_host[i], t_host[j - 1]
                    reports = batch.reports[(r_host >= lo) & (r_host <= hi)] if len(r_host) else batch.reports
                    sub = SampleBatch(batch.samples[i:j], reports)
                    yield sub
                    self._fed(sub)
                    i = j
                if self._stop.is_set():
                    if i < n:  # finish the batch in hand: a stop never strands samples already read
                        rest = SampleBatch(
                            batch.samples[i:],
                            batch.reports[r_host >= t_host[i]] if len(r_host) else batch.reports,
                        )
                        yield rest
                        self._fed(rest)
                    return
                if j < n:
                    self._latch_slot(slot_t)

    def _slot_time(self, k: int) -> float:
        """Slot k's time, computed from a base (not accumulated) so that float error cannot drift;
        the base moves when `config.set` changes the frame rate."""
        t_base, k_base, fps = self._slot_base
        now_fps = self.config["render.fps"]
        if now_fps != fps and now_fps != "max":
            t_base, k_base, fps = t_base + (k - k_base) / fps, k, now_fps
            self._slot_base = (t_base, k_base, fps)
        return t_base + (k - k_base) / fps

    def _account(self, batch: SampleBatch) -> None:
        """Source side of the sample accounting: counter gaps as the source delivered them (link
        drops, which the stream also counts) are the baseline the tracker side is compared with."""
        with self._count_lock:
            self.samples_read += len(batch)
            self._in_flight += len(batch)
        self._source_gaps.check(batch.samples["sample_count"])
        if self._stage is not None:
            self._stage.on_batch(batch)

    def _fed(self, sub: SampleBatch) -> None:
        """After the tracker has consumed ``sub``: tracker-side accounting and the pose snapshot."""
        with self._count_lock:
            self.samples_fed += len(sub)
            self._in_flight -= len(sub)
        self._fed_gaps.check(sub.samples["sample_count"])
        if len(sub):
            self._t_host_last = float(sub.samples["t_host_s"][-1])
            self._t_device_last = float(sub.samples["t_device_s"][-1])
        with self._lock:
            tr = self._tracker
            snap = {
                "t": float(tr.t),
                "q": [float(x) for x in tr.orientation],
                "angular_velocity": [float(x) for x in tr.angular_velocity],
                "predicted": False,
            }
        self.pose_snapshot = snap

    # ----------------------------------------------------------------- latching

    def _predict(self, t_display: float) -> tuple[np.ndarray, float]:
        """Predicted orientation for a device display time (tracker lock held by the caller)."""
        tr = self._tracker
        method = self.config["tracking.prediction"]
        if method == "off":
            return np.asarray(tr.orientation, float).copy(), float(tr.t)
        p = tr.predict(t_display, method=method, speed_scaled=self.config["tracking.speed_scaled"])
        return np.asarray(p.q, float).copy(), float(p.t)

    def _make_latch(self, index: int, t_slot: float) -> Latch:
        """Latch the pose for the slot at source time ``t_slot``. The display time on the device clock
        is the newest sample's device time plus the time since it arrived plus the display delay."""
        delay = self.config["tracking.display_delay_s"]
        with self._lock:
            t_sample = float(self._tracker.t)
            since = 0.0 if self._t_host_last is None else max(0.0, t_slot - self._t_host_last)
            t_display = t_sample + since + delay
            q, _ = self._predict(t_display)
        return Latch(
            index, t_slot, q, t_sample, t_display, self.samples_fed, time.perf_counter(), self.source.clock()
        )

    def _latch_slot(self, slot_t: float) -> None:
        latch = self._make_latch(self._next_slot, slot_t)
        with self._cv:
            if len(self._latches) >= MAX_PENDING_LATCHES:
                self._latches.popleft()
                self.skipped_frames += 1
                self._faults(
                    "latch_overflow", "frame thread far behind the reader: oldest latched slot dropped"
                )
            self._latches.append(latch)
            self._cv.notify_all()
        self._next_slot += 1

    def _next_latch(self, catch_up: bool) -> Latch | None:
        """Frame thread, replay: the next slot to render (blocking), None when the replay is over.
        ``catch_up``: a renderer behind real time jumps to the newest slot (the skipped are counted)."""
        with self._cv:
            while not self._latches:
                if self._stop.is_set() or self._reader_done:
                    return None
                if self._snapshot_requests or self.config["render.fps"] == "max":
                    return None  # let the caller serve snapshots or switch to free-running, then come back
                self._cv.wait(0.25)
            if catch_up and len(self._latches) > 1:
                self.skipped_frames += len(self._latches) - 1
                while len(self._latches) > 1:
                    self._latches.popleft()
            return self._latches.popleft()

    # ----------------------------------------------------------------- frame thread

    def _frame_loop(self) -> None:
        renderer = None
        try:
            try:
                if self._renderer_factory is not None and self.config["render.enabled"]:
                    renderer = self._renderer_factory(self.config)
            finally:
                self._renderer_ready.set()
            if self._reader_latches or self.source.kind == "replay":
                self._replay_frames(renderer)
            else:
                self._live_frames(renderer)
        except Exception as exc:
            self.error = f"frame loop crashed: {exc!r}"
            log.exception("frame thread crashed")
        finally:
            if renderer is not None:
                try:
                    if self.frames and self._last_image is None:
                        self._last_image = renderer.read_image()
                except Exception:
                    log.exception("could not read back the last frame")
                renderer.close()
            self._serve_snapshots(None)
            self._writer_q.put(None)
            self._done.set()

    def _replay_frames(self, renderer: Any) -> None:
        free_running = False
        while not self._stop.is_set():
            if self.config["render.fps"] == "max":
                free_running = True
                if self._reader_done or self.tracker is None or self._t_host_last is None:
                    if self._reader_done:
                        return
                    time.sleep(0.001)
                    continue
                latch = self._make_latch(self.frames, self._t_host_last)
            else:
                if free_running:  # back from "max": new slots start at the reader's position
                    free_running = False
                latch = self._next_latch(catch_up=self.realtime and renderer is not None)
                if latch is None:
                    self._serve_snapshots(renderer)
                    with self._cv:
                        over = (self._reader_done and not self._latches) or self._stop.is_set()
                    if over:
                        return
                    continue
            self._frame(renderer, latch)
            if self.max_frames is not None and self.frames >= self.max_frames:
                self.stop()
                return

    def _live_frames(self, renderer: Any) -> None:
        """Live: sleep to each slot on the source clock, latch the newest pose just before dispatch.
        No frame is made before the headset has delivered a sample (never invent a pose)."""
        clock = self.source.clock
        next_t = clock()
        index = 0
        while not self._stop.is_set():
            fps = self.config["render.fps"]
            if self.samples_fed == 0 or self.source.state != LinkState.CONNECTED:
                self._serve_snapshots(renderer)
                self._stop.wait(0.05)
                next_t = clock()
                continue
            if fps != "max":
                period = 1.0 / fps
                wait = next_t - clock()
                if wait > 0:
                    self._stop.wait(wait)
                elif -wait > period:
                    missed = int(-wait / period)
                    self.skipped_frames += missed
                    index += missed
                    next_t += missed * period
            else:
                next_t = clock()
            self._serve_snapshots(renderer)
            self._frame(renderer, self._make_latch(index, next_t))
            index += 1
            if fps != "max":
                next_t += 1.0 / fps
            if self.max_frames is not None and self.frames >= self.max_frames:
                self.stop()
                return

    def _frame(self, renderer: Any, latch: Latch) -> None:
        cfg = self.config
        if renderer is not None and self._config_version != self._renderer_version:
            self._renderer_version = self._config_version
            renderer.apply(cfg)
        wall0 = time.perf_counter()
        latch_ms = (wall0 - latch.latched_wall) * 1e3
        record: dict[str, Any] = {
            "index": latch.index,
            "t": latch.t,
            "t_sample": latch.t_sample,
            "t_display": latch.t_display,
            "prediction_s": latch.t_display - latch.t_sample,
            "q": [float(x) for x in latch.q],
            "samples": latch.samples,
            "mode": cfg["render.mode"],
            "chroma": cfg["render.chroma"],
            "rendered": renderer is not None,
        }
        if renderer is None:
            record.update(rays=empty_rays(), pixels_reconstructed=0, gpu_ms=0.0, wall_ms=0.0)
        else:
            with self._lock:
                eyes = self._tracker.eye_positions(latch.q, cfg["render.ipd_m"])
            record["t_latch_host"] = latch.t_latch_host
            record["t_dispatch_host"] = self.source.clock()
            # gaze comes from the settings (config); index tags what a presentation window shows
            stats = renderer.render(latch.q, eye_positions=eyes, index=latch.index)
            rays = empty_rays()
            rays.update(_jsonable(dict(stats.rays)))
            record.update(
                rays=rays,
                pixels_reconstructed=int(stats.pixels_reconstructed),
                gpu_ms=float(stats.gpu_ms),
                wall_ms=float(stats.wall_ms),
            )
        record["latch_to_dispatch_ms"] = latch_ms
        record.update(dict.fromkeys(PRESENT_KEYS))
        if self._stage is not None and renderer is not None:
            record.update(self._stage(renderer, record, getattr(stats, "present", None)))
        record["frame_ms"] = (time.perf_counter() - wall0) * 1e3
        self.rays_total += (
            int(record["rays"].get("primary", 0))
            + int(record["rays"].get("shadow", 0))
            + int(record["rays"].get("reflection", 0))
        )
        self._frames.append(record)
        self.frames += 1
        self._fps_window.append(time.monotonic())
        if renderer is not None and self.out_dir is not None:
            self._writer_q.put((renderer.read_image(), self.out_dir / f"frame_{latch.index:06d}.png", None))
        self._serve_snapshots(renderer)
        for fn in self._frame_listeners:
            try:
                fn(record)
            except Exception:
                self._faults("listener", "a frame listener raised; record kept", logging.ERROR)

    # ----------------------------------------------------------------- snapshots and PNG writer

    def request_snapshot(self, path: Path) -> concurrent.futures.Future:
        """PNG of the last rendered frame, written by the writer thread; the future gives the path."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        if self._renderer_factory is None or not self.config["render.enabled"]:
            fut.set_exception(RuntimeError("rendering is off (--no-render): there is no frame to snapshot"))
            return fut
        with self._cv:
            self._snapshot_requests.append((Path(path), fut))
            self._cv.notify_all()
        if self._done.is_set():
            self._serve_snapshots(None)
        return fut

    def _serve_snapshots(self, renderer: Any) -> None:
        with self._cv:
            requests, self._snapshot_requests = self._snapshot_requests, []
        if not requests:
            return
        image = self._last_image
        if renderer is not None and self.frames:
            image = renderer.read_image()
        for path, fut in requests:
            if image is None:
                fut.set_exception(RuntimeError("no frame has been rendered yet"))
            elif self._done.is_set() and renderer is None:
                _write_png(image, path, fut)  # writer thread is gone
            else:
                self._writer_q.put((image, path, fut))

    def _write_loop(self) -> None:
        while True:
            item = self._writer_q.get()
            if item is None:
                return
            _write_png(*item)

    # ----------------------------------------------------------------- queries (any thread)

    def set_config(self, params: dict[str, Any]) -> dict[str, Any]:
        """Validate and apply a runtime change (raises ConfigError); it takes effect from the next frame."""
        changes = validate(from_dotted(params), source="config.set", runtime=True)
        scene = changes.get("render", {}).get("scene")
        check_scene = getattr(self._renderer_factory, "check_scene", None)
        if scene is not None and check_scene is not None:
            check_scene(scene)  # raises ConfigError naming the scene file's problem
        self.config.set(changes)
        self._config_version += 1
        return changes

    def recenter(self) -> None:
        with self._lock:
            if self._tracker is None:
                raise RuntimeError("tracker not started")
            self._tracker.recenter()
            tr = self._tracker
            self.pose_snapshot = {
                "t": float(tr.t),
                "q": [float(x) for x in tr.orientation],
                "angular_velocity": [float(x) for x in tr.angular_velocity],
                "predicted": False,
            }

    def pose(self, at: float | None = None) -> dict[str, Any] | None:
        """Latest pose (lock-free snapshot), or the pose at device time ``at`` (history or prediction)."""
        if at is None:
            return self.pose_snapshot
        if self.pose_snapshot is None:
            return None
        with self._lock:
            return _pose_dict(self._tracker.pose_at(float(at)))

    def state(self) -> str:
        if self._done.is_set() and self.source.kind == "replay":
            return LinkState.ENDED.value
        st = self.source.state
        return st.value if hasattr(st, "value") else str(st)

    def status(self) -> dict[str, Any]:
        st = self.source.stats
        try:
            device = self.source.device.as_dict()
        except Exception:
            device = {}
        return {
            "source": self.source.kind,
            "state": self.state(),
            "device": device,
            "uptime_s": 0.0 if self.started_wall is None else time.monotonic() - self.started_wall,
            "samples": self.samples_fed,
            "dropped_samples": int(st.dropped_samples),
            "malformed_reports": int(st.malformed_reports),
            "frames": self.frames,
            "skipped_frames": self.skipped_frames,
            "t_device": self._t_device_last,
            "error": self.error,
        }

    def fps(self) -> float:
        w = list(self._fps_window)
        if len(w) < 2 or w[-1] <= w[0]:
            return 0.0
        return (len(w) - 1) / (w[-1] - w[0])

    def last_frame(self) -> dict[str, Any] | None:
        try:
            return self._frames[-1]
        except IndexError:
            return None

    def stats(self) -> dict[str, Any]:
        last = self.last_frame()
        out = {
            "frames": self.frames,
            "fps": self.fps(),
            "target_fps": self.config["render.fps"],
            "skipped_frames": self.skipped_frames,
            "rays_total": self.rays_total,
            "last_frame": last,
        }
        if self._stage is not None:
            out.update(self._stage.stats())  # "latency", "display"
        return out

    def recent_frames(self, n: int) -> list[dict[str, Any]]:
        frames = list(self._frames)
        return frames[-n:] if n > 0 else []

    def continuity(self) -> dict[str, int]:
        """Sample accounting: what the source delivered, what the tracker got, counter gaps."""
        """Sample accounting. ``lost_in_pipeline`` counts samples that the source delivered but the
        tracker never saw in sequence: extra sample_count gaps at the tracker's input over those at
        the source's output, plus (once the reader is done) samples read but never fed."""
        with self._count_lock:
            read, fed, flight = self.samples_read, self.samples_fed, self._in_flight
        src, trk = self._source_gaps, self._fed_gaps
        lost = max(0, trk.missing - src.missing) + abs(trk.gaps - src.gaps)
        if self._reader_done:
            lost += read - fed
        return {
            "samples_read": read,
            "samples_fed": fed,
            "in_flight": flight,
            "lost_in_pipeline": lost,
            "sample_gaps": src.gaps,
            "gap_samples": src.missing,
        }

    @property
    def sample_gaps(self) -> int:
        return self._source_gaps.gaps

    @property
    def gap_samples(self) -> int:
        return self._source_gaps.missing


class _CounterGaps:
    """Discontinuities of the unwrapped sample counter over a sequence of arrays."""

    def __init__(self) -> None:
        self.last: int | None = None
        self.gaps = 0  # places where the counter did not step by exactly 1
        self.missing = 0  # samples the counter skipped over at those places

    def check(self, counts: np.ndarray) -> None:
        if not len(counts):
            return
        c = counts.astype(np.int64)
        if self.last is not None:
            c = np.concatenate(([self.last], c))
        steps = np.diff(c)
        bad = steps != 1
        if bad.any():
            self.gaps += int(bad.sum())
            self.missing += int(np.clip(steps[bad] - 1, 0, None).sum())
        self.last = int(counts[-1])


def _write_png(image: np.ndarray, path: Path, fut: concurrent.futures.Future | None) -> None:
    try:
        from PIL import Image

        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.ascontiguousarray(image)).save(path)
        if fut is not None:
            fut.set_result(str(path))
    except Exception as exc:
        if fut is not None:
            fut.set_exception(exc)
        else:
            log.error("could not write %s: %s", path, exc)


def frames_expected(duration_s: float, fps: float) -> int:
    """Slots latched over a replay of ``duration_s`` (first to last sample arrival) at ``fps``: slot k
    at k/fps is latched when a sample arrives after it, so there are ceil(duration * fps) of them."""
    return max(0, math.ceil(duration_s * fps - 1e-9))
