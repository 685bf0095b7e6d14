"""``--display`` for the pipeline: the window where the raycaster renders, the FrameID in its corners.

Two halves, because the raycaster may live in its own process (riftd.daemon.render_process.RenderProcess):

* ``WindowPresenter`` lives where the GL context lives (the render process, or the frame thread): it
  opens the window *first* and the renderer is built on ``window.ctx``, so the raycaster's output
  texture is presented without a CPU read-back; ``present(renderer, index)`` after each render draws it
  (``riftd.render.present`` writes the FrameID, ``index mod 256``, into the corner pixels) and returns
  the present timing (a :class:`riftd.core.contracts.PresentReport`: plain values, it crosses the
  process pipe in the frame's :class:`riftd.core.contracts.RenderResult`).
* ``PresentStage`` lives in the daemon: a stage of the pipeline's frame loop, it turns that timing into
  the :class:`riftd.core.contracts.FrameRecord` fields ``presented``, ``missed_vsync``, ``present_ms``,
  ``t_present``, ``frame_id``, ``pose_to_dispatch_ms``, ``dispatch_to_present_ms`` and
  ``first_pixel_green``; ``stats()`` -> ``{"display": ...}`` for the socket API's ``stats``.

``wrap_renderer_factory`` joins both halves for an in-process renderer (tests). Latency measurement is
a stage of its own (riftd.daemon.latency_stage), which reads what this one set on the record.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, TypedDict

import numpy as np
from numpy.typing import NDArray

from riftd.core.contracts import (
    EyePositions,
    FrameRecord,
    Gaze,
    JsonObject,
    PresentReport,
    Renderer,
    RenderResult,
)
from riftd.daemon.config import Config

if TYPE_CHECKING:
    import moderngl

    from riftd.render.present import Presenter

log = logging.getLogger("riftd.present")


class Presentable(Protocol):
    """A renderer whose output is a texture in the window's context (``RaycastRenderer``)."""

    @property
    def output_texture(self) -> moderngl.Texture: ...


class PresentableRenderer(Renderer[Config], Presentable, Protocol):
    """An in-process renderer the window can present."""


class ContextRendererFactory(Protocol):
    """Builds an in-process renderer on ``ctx`` (a window's context), or on its own context."""

    def __call__(self, config: Config, ctx: moderngl.Context | None = None) -> PresentableRenderer: ...


class Clocked(Protocol):
    """Whatever gives the host clock that present times are taken on (a SensorSource)."""

    def clock(self) -> float: ...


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
        # present times on the reports' host clock (time.monotonic live); the size is the mirror
        # window's (a monitor keeps its own mode)
        self.presenter: Presenter | None = open_display(
            self.display,
            rotation=rotation,
            portrait_rotation=portrait,
            size=window_size,
            clock=time.monotonic if clock is None else clock,
        )

    @property
    def ctx(self) -> moderngl.Context | None:
        """The context to build the renderer on (None: headless, the renderer makes its own)."""
        return self.presenter.ctx if self.presenter is not None else None

    def now(self) -> float:
        """The presenter's clock (call it just before dispatching the render, for ``t_dispatch``)."""
        return self.presenter.clock() if self.presenter is not None else math.nan

    def present(self, renderer: Presentable, index: int, t_dispatch: float | None = None) -> PresentReport:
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


class PresentFields(TypedDict, total=False):
    """The FrameRecord fields the presentation stage sets."""

    presented: bool
    missed_vsync: int
    present_ms: float
    t_present: float
    frame_id: int
    pose_to_dispatch_ms: float | None
    dispatch_to_present_ms: float | None
    first_pixel_green: int


class PresentStage:
    """The presentation stage of the frame loop (see the module docstring)."""

    def __init__(
        self,
        display: str | None,
        source: Clocked,
        *,
        hmd_config: str | Path | None = None,
        window_size: tuple[int, int] = (960, 540),
    ):
        self.display = display or "none"
        self.source = source
        self.hmd_config = hmd_config
        self.window: WindowPresenter | None = None  # in-process renderers only (wrap_renderer_factory)
        self.window_size = window_size
        self._last_display: JsonObject | None = None
        self.presented = 0
        #: ``fn(green, t_present)`` per presented frame: what went out (a simulated headset listens here).
        self.delivered_listeners: list[Callable[[int, float], None]] = []

    @property
    def presenter(self) -> Presenter | None:
        return self.window.presenter if self.window is not None else None

    # -- in-process renderer (frame thread) ----------------------------------------------------------------
    def wrap_renderer_factory(
        self, factory: ContextRendererFactory | None
    ) -> Callable[[Config], Renderer[Config]] | None:
        """``factory(config, ctx=...)`` built on the window's context, on the calling (frame) thread; the
        renderer it returns presents each frame it renders."""
        if factory is None:
            return None

        def build(config: Config) -> Renderer[Config]:
            self.window = WindowPresenter(
                self.display,
                hmd_config=self.hmd_config,
                window_size=self.window_size,
                clock=self.source.clock,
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

    # -- the frame loop's stage (frame thread) -------------------------------------------------------------
    def on_open(self) -> None:
        """Nothing to do when the source opens: the window opens with the renderer."""

    def on_rendered(self, record: FrameRecord, present: PresentReport | None) -> None:
        record.update(self.fields(record, present))

    def fields(self, record: FrameRecord, present: PresentReport | None) -> PresentFields:
        """FrameRecord fields for one rendered frame; ``present``: the render side's present timing
        (``WindowPresenter.present``), None where nothing presented it."""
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
        out: PresentFields = {
            "presented": True,
            "missed_vsync": int(present.get("missed_vsync", 0)),
            "present_ms": _num(present.get("present_ms")),
            "t_present": t_present,
            "frame_id": int(record.index) % 256,
            "pose_to_dispatch_ms": p2d if math.isfinite(p2d) else None,
            "dispatch_to_present_ms": d2p if math.isfinite(d2p) else None,
        }  # no "latency": the latency stage's match may already have set it on the record
        first = present.get("first_pixel")
        if first is not None and len(first) == 3:
            out["first_pixel_green"] = int(first[1])
            for fn in self.delivered_listeners:
                fn(int(first[1]), t_present)
        return out

    def stats(self) -> JsonObject:
        display = self._last_display
        presenter = self.presenter
        if display is None and presenter is not None:
            display = presenter.stats()
        return {"display": display}


class _PresentedRenderer:
    """The pipeline's renderer, built on the window's context: it presents each frame it renders, and
    closing it closes the window too."""

    def __init__(self, inner: PresentableRenderer, window: WindowPresenter):
        self._inner = inner
        self.window = window

    def render(
        self,
        q: NDArray[np.float64],
        eye_positions: EyePositions | None = None,
        gaze: Gaze | None = None,
        index: int = 0,
    ) -> RenderResult:
        t0 = self.window.now()  # dispatch, on the window's clock
        stats = self._inner.render(q, eye_positions, gaze, index)
        return RenderResult.of(stats, self.window.present(self._inner, index, t_dispatch=t0))

    def read_image(self) -> NDArray[np.uint8]:
        return self._inner.read_image()

    def apply(self, config: Config) -> None:
        self._inner.apply(config)

    @property
    def output_texture(self) -> moderngl.Texture:
        return self._inner.output_texture

    def close(self) -> None:
        try:
            self.window.release_gl()
            self._inner.close()
        finally:
            self.window.close()


def _num(v: object) -> float:
    if isinstance(v, int | float | np.floating | np.integer) and not isinstance(v, bool):
        return float(v)
    return math.nan


def _rotation_settings(hmd_config: str | Path | None) -> tuple[str, str]:
    """(rotation, portrait_rotation) from dk2.toml [presentation]; the defaults if it has none."""
    from riftd.render.hmd_config import HmdConfigError, load_hmd_config
    from riftd.render.screen_layout import rotation_from_config

    try:
        data = load_hmd_config(hmd_config, partial=True)
    except HmdConfigError as exc:
        log.warning("HMD config unusable for the display rotation (%s): defaults", exc)
        return "auto", "left"
    return rotation_from_config(data.get("presentation"))
