"""The pipeline's frame loop: latched poses -> renderer -> frame records, on the thread that owns the
renderer (a GL context is bound to one thread).

Pacing (riftd.daemon.frame_slots):
- live, the loop sleeps to each slot on the source clock and latches the newest pose just before
  dispatch; no frame is made before the headset has delivered a sample (never invent a pose);
- with a virtual clock (replay) the reader latches the slots; with ``realtime`` (speed > 0) a renderer
  slower than the target rate renders the newest latched slot and counts the ones it skipped; at
  speed 0 (``realtime=False``) it renders every slot, waiting for the reader, never the reverse;
- at ``render.fps = "max"`` frames run free, each latched from the newest pose.

After each render the frame stages (presentation, latency) set their fields on the record, which then
goes to the ring, the observers and (``--out``) the PNG writer; snapshot requests are served between
frames. A latch carries the config snapshot it was latched under: the renderer is given a new one
(``apply``) when a frame's snapshot is newer than the last it was given.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

from riftd.core.contracts import (
    FrameRecord,
    JsonObject,
    PresentReport,
    Renderer,
    RenderResult,
    Tracker,
    ray_counts,
)
from riftd.core.sensor import LinkState
from riftd.daemon.config import Config
from riftd.daemon.frame_slots import Latch
from riftd.daemon.render_process import RenderStopped
from riftd.daemon.state import PipelineState

log = logging.getLogger("riftd.daemon.pipeline")

#: Builds the frame thread's renderer, on that thread.
RendererFactory = Callable[[Config], Renderer[Config]]

#: How long the live loop waits between looks at a source that has delivered no sample yet.
LIVE_IDLE_S = 0.05


class FrameStage(Protocol):
    """A stage of the frame loop that fills in frame records (the presentation and the latency stage).

    ``on_open()`` after the source opened (reader thread), ``on_rendered(record, present)`` on the
    frame thread after each render, in the order the stages were given (``present``: the renderer's
    present timing; the fields a stage sets are on the record before the next stage and the observers
    see it); ``stats()`` is merged into the pipeline's ``stats``. A stage that also implements
    observer methods (``on_batch``, ``close``) is an observer too.
    """

    def on_open(self) -> None: ...
    def on_rendered(self, record: FrameRecord, present: PresentReport | None) -> None: ...
    def stats(self) -> JsonObject: ...


class FrameLoop:
    """The frame thread's loop over one pipeline's shared state (``run`` is the thread's target)."""

    def __init__(
        self,
        state: PipelineState,
        *,
        renderer_factory: RendererFactory | None,
        stages: Sequence[FrameStage],
        max_frames: int | None,
        out_dir: Path | None,
    ):
        self.state = state
        self._renderer_factory = renderer_factory
        self._stages = stages
        self._max_frames = max_frames
        self._out_dir = out_dir
        self._renderer_version = 0

    def run(self) -> None:
        s = self.state
        renderer: Renderer[Config] | None = None
        # it holds the interpreter while the reader and server wait for it (riftd/daemon/priority.py)
        s.frames_priority = s.raise_priority("frames", companion=True)
        try:
            try:
                if self._renderer_factory is not None and s.config["render.enabled"]:
                    renderer = self._renderer_factory(s.settings.current.config)
            finally:
                s.renderer_ready.set()
            if s.source.capabilities.virtual_clock:
                self._replay_frames(renderer)
            else:
                self._live_frames(renderer)
        except RenderStopped:  # a stop asked while the renderer started or rendered: a clean end
            log.info("frame loop: stopping")
        except Exception as exc:
            s.error = f"frame loop crashed: {exc!r}"
            log.exception("frame thread crashed")
        finally:
            if renderer is not None:
                self._keep_last_image(renderer)
                renderer.close()
            s.snapshots.close()
            s.done.set()

    def _keep_last_image(self, renderer: Renderer[Config]) -> None:
        """The last frame's image, for snapshot requests after the end of the run (none when the
        daemon is stopping: nobody will ask, and the render process is already told to go)."""
        s = self.state
        if not s.frames.count or s.snapshots.last_image is not None:
            return
        try:
            s.snapshots.last_image = renderer.read_image()
        except RenderStopped:
            log.info("the last frame is not kept: the daemon is stopping")
        except Exception as exc:
            log.error("could not read back the last frame: %s", exc)

    def _serve_snapshots(self, renderer: Renderer[Config] | None) -> None:
        s = self.state
        if s.snapshots.pending:
            s.snapshots.serve(renderer.read_image if renderer is not None and s.frames.count else None)

    def _interrupt_wait(self) -> bool:
        s = self.state
        return s.stop.is_set() or s.snapshots.pending or s.settings.current.config["render.fps"] == "max"

    def _enough(self, renderer: Renderer[Config] | None) -> bool:
        """``--frames`` reached (rendered frames; ticked ones without a renderer): the run stops."""
        frames = self.state.frames
        made = frames.rendered if renderer is not None else frames.count
        if self._max_frames is not None and made >= self._max_frames:
            self.state.request_stop()
            return True
        return False

    def _replay_frames(self, renderer: Renderer[Config] | None) -> None:
        s = self.state
        while not s.stop.is_set():
            settings = s.settings.current
            if settings.config["render.fps"] == "max" and s.latches.empty():
                # free-running (slots latched before the switch are rendered first: they are due)
                tracker = s.tracker
                t_last = s.accounting.t_host_last
                if tracker is None or t_last is None:
                    if s.latches.closed:
                        return
                    s.latches.wait_for(self._first_pose_or_over, 0.5)
                    continue
                latch = s.latch(tracker, s.claim_index(), t_last, settings)
                if s.settings.current is not settings:
                    continue  # changed meanwhile: slots may have restarted behind t_last
            else:
                got = s.latches.take(
                    catch_up=s.realtime and renderer is not None, interrupt=self._interrupt_wait
                )
                if got is None:
                    self._serve_snapshots(renderer)
                    if s.latches.drained() or s.stop.is_set():
                        return
                    continue
                last = s.frames.last()
                if last is not None and got.index <= last.index:
                    # latched as fps "max" ended, after a free-running frame was numbered past it:
                    # passed over (counted), so that frame indices only grow
                    s.latches.count_skipped()
                    continue
                latch = got
            self._frame(renderer, latch)
            if self._enough(renderer):
                return

    def _first_pose_or_over(self) -> bool:
        s = self.state
        return (
            s.stop.is_set()
            or s.latches.closed
            or s.snapshots.pending
            or (s.tracker is not None and s.accounting.t_host_last is not None)
        )

    def _live_tracker(self) -> Tracker | None:
        """The tracker, once the headset is connected and has delivered a sample."""
        s = self.state
        tracker = s.tracker
        if tracker is None or s.accounting.fed == 0 or s.source.state != LinkState.CONNECTED:
            return None
        return tracker

    def _live_frames(self, renderer: Renderer[Config] | None) -> None:
        """Live: sleep to each slot on the source clock, latch the newest pose just before dispatch."""
        s = self.state
        clock = s.source.clock
        next_t = clock()
        index = 0
        while not s.stop.is_set():
            settings = s.settings.current
            fps = settings.config["render.fps"]
            tracker = self._live_tracker()
            if tracker is None:
                self._serve_snapshots(renderer)
                s.stop.wait(LIVE_IDLE_S)
                next_t = clock()
                continue
            if fps != "max":
                period = 1.0 / fps
                wait = next_t - clock()
                if wait > 0:
                    s.stop.wait(wait)
                    settings = s.settings.current  # a change made while sleeping applies to this slot
                elif -wait > period:
                    missed = int(-wait / period)
                    s.frames.live_skipped += missed
                    index += missed
                    next_t += missed * period
            else:
                next_t = clock()
            self._serve_snapshots(renderer)
            self._frame(renderer, s.latch(tracker, index, next_t, settings))
            index += 1
            if fps != "max":
                next_t += 1.0 / fps
            if self._enough(renderer):
                return

    def _frame(self, renderer: Renderer[Config] | None, latch: Latch) -> None:
        s = self.state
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
        )
        present: PresentReport | None = None
        tracker = s.tracker
        if renderer is not None and tracker is not None:
            eyes = tracker.eye_positions(latch.q, cfg["render.ipd_m"])
            record.t_latch_host = latch.t_latch_host
            record.t_dispatch_host = s.source.clock()
            # gaze comes from the settings (config); index tags what a presentation window shows
            stats = renderer.render(latch.q, eye_positions=eyes, index=latch.index)
            record.rays = ray_counts(stats.rays)
            record.pixels_reconstructed = int(stats.pixels_reconstructed)
            record.gpu_ms = float(stats.gpu_ms)
            record.wall_ms = float(stats.wall_ms)
            record.governor = stats.governor
            # a supervised renderer whose process is down answers "unrendered": nothing was traced
            record.rendered = not (isinstance(stats, RenderResult) and stats.unrendered)
            if isinstance(stats, RenderResult):  # the state a temporal renderer carries between frames
                record.temporal = stats.temporal
            present = stats.present
        record.latch_to_dispatch_ms = (wall0 - latch.latched_wall) * 1e3
        if renderer is not None:
            for stage in self._stages:
                stage.on_rendered(record, present)
        record.frame_ms = (time.perf_counter() - wall0) * 1e3
        s.frames.add(record)
        s.settings.made(latch.config_version, latch.index)
        if renderer is not None and self._out_dir is not None:
            s.snapshots.write(renderer.read_image(), self._out_dir / f"frame_{latch.index:06d}.png")
        self._serve_snapshots(renderer)
        s.observers.frame(record)
