"""``--display`` for the pipeline: the window where the raycaster renders, latency from the DK2's FrameID.

Two halves, because the raycaster may live in its own process (riftd.daemon.render_stage.RenderProcess):

* ``WindowPresenter`` lives where the GL context lives (the render process, or the frame thread): it
  opens the window *first* and the renderer is built on ``window.ctx``, so the raycaster's output
  texture is presented without a CPU read-back; ``present(renderer, index) -> dict`` after each render
  returns the present timing (plain values, picklable: it crosses the process pipe).
* ``PresentStage`` lives in the daemon: the pipeline's presentation stage ``stage(renderer, record,
  present)`` turns that timing into the :class:`riftd.core.contracts.FrameRecord` fields ``presented``,
  ``missed_vsync``, ``present_ms``, ``pose_to_dispatch_ms``, ``dispatch_to_present_ms`` and ``latency``
  (None until the frame's vsync is seen, then set on the same record); ``on_open()`` after the source opened
  switches ReadPixel on (live headset only), ``on_batch(batch)`` from the reader thread feeds the
  FrameID stream, ``close()`` restores the Display report and closes the frame log; ``stats()`` ->
  ``{"display": ..., "latency": ...}`` for the socket API's ``stats``.

``wrap_renderer_factory`` joins both halves for an in-process renderer (tests, --render-inline).
Latency is measured live only (``source.capabilities.latency_tester``): a replay's FrameIDs belong to the frames of
the recorded run, which ``riftd replay CAPTURE --latency-report`` analyses from the frame log.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from riftd.core.contracts import FrameRecord
from riftd.core.sensor import LatencyTester
from riftd.latency import FrameLogWriter, LatencyTracker, PresentedFrame, ScanTiming, row_ms

log = logging.getLogger("riftd.present")

DISPLAY_CHOICES = "auto|NAME|none|window"


def add_display_flag(p: Any) -> None:
    """``--display`` for run and replay."""
    p.add_argument(
        "--display",
        default=None,
        metavar=DISPLAY_CHOICES,
        help="present frames: auto = the DK2's monitor if found (default for run), NAME = that monitor, "
        "window = a desktop mirror window, none = headless",
    )


class WindowPresenter:
    """The render side: a presenter window per ``--display`` (None inside when headless)."""

    def __init__(
        self,
        display: str | None,
        *,
        hmd_config: str | Path | None = None,
        window_size: tuple[int, int] = (960, 540),
        clock: Callable[[], float] | None = None,
    ):
        from riftd.render.present import open_display

        self.display = display or "none"
        rotation, portrait = _rotation_settings(hmd_config)
        kwargs: dict[str, Any] = {"rotation": rotation, "portrait_rotation": portrait}
        if clock is not None:
            kwargs["clock"] = clock  # present times on the reports' host clock (time.monotonic live)
        if self.display == "window":
            kwargs["size"] = window_size
        self.presenter = open_display(self.display, **kwargs)

    @property
    def ctx(self) -> Any:
        """The context to build the renderer on (None: headless, the renderer makes its own)."""
        return self.presenter.ctx if self.presenter is not None else None

    def now(self) -> float:
        """The presenter's clock (call it just before dispatching the render, for ``t_dispatch``)."""
        return self.presenter.clock() if self.presenter is not None else math.nan

    def present(self, renderer: Any, index: int, t_dispatch: float | None = None) -> dict[str, Any]:
        """Present the renderer's output texture as frame ``index``. ``t_dispatch``: ``now()`` before the
        render was dispatched, so dispatch-to-present is measured on one clock in one process."""
        if self.presenter is None:
            return {"presented": False}
        # probe: the top-left pixel as drawn (a 1-pixel read before the swap; the swap waits for the draw
        # anyway): the green that went out, for the record and for a simulated headset in tests.
        timing, _ = self.presenter.present(renderer.output_texture, int(index), probe=True)
        d2p = (timing.t_present - t_dispatch) * 1e3 if t_dispatch is not None else None
        return {
            "dispatch_to_present_ms": d2p,
            "first_pixel": list(timing.first_pixel) if timing.first_pixel else None,
            "presented": True,
            "index": timing.index,
            "frame_id": timing.frame_id,
            "t_start": timing.t_start,
            "t_swap": timing.t_swap,
            "t_present": timing.t_present,
            "present_ms": timing.present_ms,
            "interval_ms": timing.interval_ms,
            "missed_vsync": timing.missed_vsync,
            "missed_total": timing.missed_total,
            "rotation": timing.rotation,
            "window_closed": self.presenter.should_close,
            "display": self.presenter.stats(),
        }

    def release_gl(self) -> None:
        if self.presenter is not None:
            self.presenter.release_gl()

    def close(self) -> None:
        if self.presenter is not None:
            self.presenter.close()


class PresentStage:
    def __init__(
        self,
        display: str | None,
        source: Any,
        *,
        frame_log: str | Path | None = None,
        frame_log_meta: dict[str, Any] | None = None,
        hmd_config: str | Path | None = None,
        measure_latency: bool | None = None,
        window_size: tuple[int, int] = (960, 540),
    ):
        self.display = display or "none"
        self.source = source
        self.hmd_config = hmd_config
        self.window: WindowPresenter | None = None  # in-process renderers only (wrap_renderer_factory)
        self.window_size = window_size
        if measure_latency is None:  # live and presenting: a replay's FrameIDs are the recorded run's
            caps = getattr(source, "capabilities", None)
            measure_latency = bool(getattr(caps, "latency_tester", False)) and self.display != "none"
        self.measure = bool(measure_latency)
        self.tracker = LatencyTracker(timing=ScanTiming.from_hmd_config(hmd_config)) if self.measure else None
        self._switch: LatencyTester | None = None
        meta = {"display": self.display} | dict(frame_log_meta or {})
        try:
            self._frame_log = FrameLogWriter(frame_log, meta) if frame_log else None
        except OSError as exc:
            from riftd.core.errors import UserError

            raise UserError(str(exc)) from None
        self._records: collections.OrderedDict[int, FrameRecord] = collections.OrderedDict()
        self._records_lock = threading.Lock()
        self._last_display: dict[str, Any] | None = None
        self.presented = 0
        #: ``fn(green, t_present)`` per presented frame: what went out (a simulated headset listens here).
        self.delivered_listeners: list[Callable[[int, float], None]] = []
        if self.tracker is not None:
            self.tracker.listeners.append(self._on_match)
        hooks = getattr(source, "on_connect", None)
        if self.measure and isinstance(hooks, list):
            hooks.append(self._on_connect)  # Dk2Link: after every open and reconnect
        self._connects = 0

    @property
    def presenter(self) -> Any:
        return self.window.presenter if self.window is not None else None

    # -- in-process renderer (frame thread) ----------------------------------------------------------------
    def wrap_renderer_factory(self, factory: Callable[..., Any] | None) -> Callable[[Any], Any] | None:
        """``factory(config, ctx=...)`` built on the window's context, on the calling (frame) thread."""
        if factory is None:
            return None

        def build(config: Any) -> Any:
            clock = getattr(self.source, "clock", None)
            self.window = WindowPresenter(
                self.display,
                hmd_config=self.hmd_config,
                window_size=self.window_size,
                clock=clock if callable(clock) else None,
            )
            if self.window.ctx is None:
                return factory(config)
            try:
                inner = factory(config, ctx=self.window.ctx)
            except BaseException:
                self.window.close()
                raise
            return _PresentedRenderer(inner, self.window)

        return build

    # -- the pipeline's presenter hook (frame thread) ------------------------------------------------------
    def __call__(
        self, renderer: Any, record: FrameRecord, present: dict[str, Any] | None = None
    ) -> dict[str, Any]:
        """FrameRecord fields for one rendered frame. ``present``: the render side's
        ``WindowPresenter.present`` result (from the render process); without it an in-process window
        presents now."""
        if present is None and self.window is not None and renderer is not None:
            present = self.window.present(renderer, int(record.index))
        if not present or not present.get("presented"):
            return {"presented": False}
        self.presented += 1
        self._last_display = present.get("display")
        t_present = _num(present.get("t_present"))
        t_pose = _num(record.t if record.t_latch_host is None else record.t_latch_host)
        t_dispatch = _num(record.t_dispatch_host)
        p2d = _num(record.latch_to_dispatch_ms)
        if not math.isfinite(t_dispatch) and math.isfinite(t_pose):
            t_dispatch = t_pose + p2d / 1e3
        # Durations from one clock each: latch -> dispatch as the frame loop timed it, dispatch -> present
        # as the render side timed it (a replay's source clock is the capture's, not the window's).
        if not math.isfinite(p2d):
            p2d = (t_dispatch - t_pose) * 1e3
        d2p = _num(present.get("dispatch_to_present_ms"))
        if not math.isfinite(d2p):
            d2p = (t_present - t_dispatch) * 1e3
        out = {
            "presented": True,
            "missed_vsync": int(present.get("missed_vsync", 0)),
            "present_ms": _num(present.get("present_ms")),
            "t_present": t_present,
            "frame_id": int(record.index) % 256,
            "pose_to_dispatch_ms": p2d if math.isfinite(p2d) else None,
            "dispatch_to_present_ms": d2p if math.isfinite(d2p) else None,
        }  # no "latency": the match may already have set it on the record (vsync seen before this)
        first = present.get("first_pixel")
        if first is not None and len(first) == 3:
            out["first_pixel_green"] = int(first[1])
            for fn in self.delivered_listeners:
                fn(int(first[1]), t_present)
        frame = PresentedFrame(int(record.index), _num(record.t_sample), t_pose, t_dispatch, t_present)
        if self._frame_log is not None:
            self._frame_log.write(frame)
        if self.tracker is not None and math.isfinite(frame.t_imu_device_s):
            with self._records_lock:
                self._records[frame.index] = record
                while len(self._records) > 512:
                    self._records.popitem(last=False)
            try:
                self.tracker.add_frame(frame)
            except ValueError as exc:  # a repeated index (a restarted loop): not a frame to match
                log.debug("latency: %s", exc)
        return out

    # -- reader thread / lifecycle -----------------------------------------------------------------------
    def on_open(self) -> None:
        """After the source opened: switch the latency tester on (live headset only). Idempotent."""
        if self.measure:
            if self._switch is None:
                make = getattr(self.source, "latency_tester", None)
                self._switch = make() if callable(make) else None
                if self._switch is None:
                    log.warning("the source has no latency tester switch: latency will not be measured")
                    return
            self._switch.enable()

    def _on_connect(self, link: Any) -> None:
        """Dk2Link's hook. A replugged DK2 powers up with ReadPixel off and its clocks restarted."""
        self._connects += 1
        if self._connects > 1:
            log.info("headset reconnected: ReadPixel on again, latency clock fit restarted")
            if self.tracker is not None:
                self.tracker.reset_stream()
            with self._records_lock:
                self._records.clear()
        self.on_open()

    def on_batch(self, batch: Any) -> None:
        if self.tracker is not None and len(batch.reports):
            self.tracker.feed_reports(batch.reports)

    def close(self) -> None:
        """Restore the Display report and close the frame log (the window closes with the renderer)."""
        if self._switch is not None:
            self._switch.restore()
            self._switch = None
        if self._frame_log is not None:
            self._frame_log.close()
        if self.tracker is not None:
            self.tracker.finish()

    def _on_match(self, row: Any) -> None:
        with self._records_lock:
            record = self._records.pop(int(row["index"]), None)
        if record is not None:
            record.latency = row_ms(row)  # one attribute store: safe while another thread serialises

    def stats(self) -> dict[str, Any]:
        display = self._last_display
        if display is None and self.presenter is not None:
            display = self.presenter.stats()
        return {"display": display, "latency": self.tracker.stats() if self.tracker is not None else None}


class _PresentedRenderer:
    """The pipeline's renderer, built on the window's context; closing it closes the window too."""

    def __init__(self, inner: Any, window: WindowPresenter):
        self._inner = inner
        self.window = window

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def close(self) -> None:
        try:
            self.window.release_gl()
            self._inner.close()
        finally:
            self.window.close()


def _num(v: Any) -> float:
    try:
        return float(v) if v is not None else math.nan
    except (TypeError, ValueError):
        return math.nan


def _rotation_settings(hmd_config: str | Path | None) -> tuple[str, str]:
    """(rotation, portrait_rotation) from dk2.toml [presentation]; the defaults if it has none."""
    from riftd.render.optics import HmdConfigError, load_hmd_config
    from riftd.render.present import rotation_from_config

    try:
        data = load_hmd_config(hmd_config, partial=True)
    except HmdConfigError as exc:
        log.warning("HMD config unusable for the display rotation (%s): defaults", exc)
        return "auto", "left"
    return rotation_from_config(data.get("presentation"))
