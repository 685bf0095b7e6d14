"""One pipeline, live or replayed: sensor source -> tracker -> frame loop -> frame records and stats.

Threads, and why:
- the *reader* thread (:mod:`riftd.daemon.reader`) pulls batches from the SensorSource and feeds the
  tracker. It never waits for rendering, so no sample is lost to a slow frame; with a virtual clock
  it also latches the frame slots;
- the *frame* thread (:mod:`riftd.daemon.frames`) owns the GL context (contexts are bound to one
  thread), latches a predicted pose for each frame (live) or takes the reader's latches (replay),
  and renders it;
- the *writer* thread encodes PNGs (snapshots, ``--out``; :mod:`riftd.daemon.snapshots`) so the frame
  thread does not stall on zlib.

Frame slot k has time T_k on the source's clock (``source.clock()``): the wall clock live, the
capture's clock in replay (:mod:`riftd.daemon.frame_slots`). A runtime config change takes effect at
one slot (:mod:`riftd.daemon.runtime_config`). The API reads the pipeline through its
:class:`riftd.daemon.view.View` (``Pipeline`` is one), which reads the shared state
(:mod:`riftd.daemon.state`) the threads swap in whole.

The tracker is thread-safe (its own lock; :class:`riftd.core.contracts.Tracker`); everything else shared
between threads is swapped as a whole (pose snapshot, config snapshot) or guarded by short locks that
are never held across I/O.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

from riftd.core.contracts import PipelineObserver, Tracker
from riftd.core.sensor import SensorError, SensorSource
from riftd.daemon.config import Config
from riftd.daemon.frames import FrameLoop, FrameStage, RendererFactory
from riftd.daemon.priority import ThreadPriorities
from riftd.daemon.reader import (
    LIVE_OPEN_RETRY_S,
    Reader,
    TraceOutput,
    TrackerFactory,
    default_tracker_factory,
)
from riftd.daemon.state import PipelineState
from riftd.daemon.view import Supervises, View

__all__ = ["Pipeline"]

log = logging.getLogger("riftd.daemon.pipeline")


class Pipeline(View):
    """Runs a SensorSource through the tracker and the frame loop; the server reads from it (the
    :class:`riftd.daemon.view.View` it is).

    ``renderer_factory(config)`` is called on the frame thread and returns a
    :class:`riftd.core.contracts.Renderer` (``riftd.daemon.supervisor.SupervisedRenderers`` builds render
    processes under supervision); ``None`` ticks frames without raycasting (``--no-render``).

    ``stages``: :class:`riftd.daemon.frames.FrameStage` s, which fill in frame records after each
    render (``riftd.daemon.present.PresentStage``, ``riftd.daemon.latency_stage.LatencyStage``); each is
    told when the source opens, adds its part to ``stats()``, and is an observer too.

    ``observers`` (and ``add_observer``): :class:`riftd.core.contracts.PipelineObserver` s.

    ``clock``: monotonic seconds, for the uptime and the frame rate.

    ``priorities``: raises the reader thread's priority (and keeps what the server thread got), for
    ``status``; None asks nothing (:class:`riftd.daemon.priority.ThreadPriorities`).
    """

    def __init__(
        self,
        source: SensorSource,
        config: Config,
        *,
        renderer_factory: RendererFactory | None = None,
        tracker_factory: TrackerFactory = default_tracker_factory,
        realtime: bool = True,
        max_frames: int | None = None,
        out_dir: Path | None = None,
        trace_out: TraceOutput | None = None,
        stages: Sequence[FrameStage] = (),
        observers: Iterable[PipelineObserver] = (),
        clock: Callable[[], float] = time.monotonic,
        priorities: ThreadPriorities | None = None,
    ):
        if not realtime and config["render.governor"]:
            # no frame deadline when every slot is rendered: the configured settings, frame for frame
            config.set({"render": {"governor": False}})
        state = PipelineState(source, config, realtime=realtime, clock=clock)
        state.priorities = priorities
        state.renders = renderer_factory is not None and bool(config["render.enabled"])
        super().__init__(state, renderer_factory, stages)
        self.max_frames = max_frames
        self.out_dir = Path(out_dir) if out_dir else None
        for obs in (*stages, *observers):
            state.observers.add(obs)
        self._reader = Reader(state, tracker_factory=tracker_factory, stages=stages, trace_out=trace_out)
        self._frame_loop = FrameLoop(
            state,
            renderer_factory=renderer_factory,
            stages=stages,
            max_frames=max_frames,
            out_dir=self.out_dir,
        )
        self._threads: list[threading.Thread] = []

    @property
    def priorities(self) -> ThreadPriorities | None:
        return self._state.priorities

    def use_priorities(self, priorities: ThreadPriorities) -> None:
        """Raise the reader thread's priority with ``priorities`` (before ``start``)."""
        if self._threads:
            raise RuntimeError("use_priorities after start")
        self._state.priorities = priorities

    def start(self) -> None:
        """Open the source, build the tracker and start the threads. Raises SensorError on open of a
        source that does not come back by itself (a capture)."""
        s = self._state
        try:
            self._reader.open()
        except SensorError as exc:
            if not s.source.capabilities.reconnects:
                raise
            # No headset (yet): serve that fact and keep trying; never make up a pose meanwhile.
            s.error = str(exc)
            log.warning("%s (retrying every %g s)", exc, LIVE_OPEN_RETRY_S)
        s.started_wall = s.clock()
        for name, target in (("riftd-reader", self._reader.run), ("riftd-frames", self._frame_loop.run)):
            t = threading.Thread(target=target, name=name, daemon=True)
            self._threads.append(t)
            t.start()
        self._threads.append(s.snapshots.start())

    def stop(self) -> None:
        """Ask every thread to finish (returns at once; ``join`` waits)."""
        self._state.request_stop()

    def shutdown_renderer(self) -> None:
        """The daemon is stopping: no frame may wait on a stopped or hung render process any more (the
        supervision of a factory that supervises its renderers; nothing otherwise)."""
        factory: object = self._renderer_factory
        if isinstance(factory, Supervises):
            factory.supervision.shutdown()

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the threads, close the observers, then the source. True when all finished."""
        deadline = None if timeout is None else time.monotonic() + timeout
        for t in self._threads:
            t.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
        alive = [t.name for t in self._threads if t.is_alive()]
        if alive:
            log.error("pipeline threads still running after stop: %s", ", ".join(alive))
        else:
            # the latency stage restores the headset's Display report: before the link closes
            for close in self._state.observers.close:
                try:
                    close()
                except Exception as exc:
                    log.error("observer %r: close failed: %s", close, exc)
            self._state.source.close()
        return not alive

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the pipeline has finished by itself (end of capture, --frames reached)."""
        return self._state.done.wait(timeout)

    @property
    def finished(self) -> bool:
        return self._state.done.is_set()

    @property
    def tracker(self) -> Tracker | None:
        """The tracker (None until the source has opened)."""
        return self._state.tracker
