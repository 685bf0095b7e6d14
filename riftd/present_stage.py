"""``--display`` for the pipeline: the presenter on the frame thread, latency from the DK2's FrameID.

The pipeline (riftd/pipeline.py, F's) calls into one ``PresentStage``:

* ``wrap_renderer_factory(factory)``: on the frame thread, opens the presenter first and builds the
  renderer on the window's GL context (``factory(config, ctx=presenter.ctx)``), so the raycaster's
  output texture is presented without a CPU read-back. The wrapped renderer's ``close`` closes the
  presenter too, on the same thread.
* ``stage(renderer, record) -> dict``: the pipeline's ``presenter`` hook after each render: presents,
  fills ``presented``, ``missed_vsync``, ``present_ms``, ``pose_to_dispatch_ms``,
  ``dispatch_to_present_ms`` and leaves ``latency`` None until the frame's vsync is seen (then the
  same record dict gets the frame's latency in ms).
* ``on_open()`` after the source opened: ReadPixel on (live headset only); ``on_batch(batch)`` from the
  reader thread; ``close()`` at the end: the Display report restored, the frame log closed.
* ``stats()`` -> ``{"display": ..., "latency": ...}`` for the socket API's ``stats``.

Latency is measured live only (``source.kind == "hid"``): a replay's FrameIDs belong to the frames of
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

from riftd.latency import FrameLogWriter, FrameRecord, LatencyTracker, ReadPixelSwitch, ScanTiming, row_ms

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


class PresentStage:
    def __init__(
        self,
        display: str,
        source: Any,
        *,
        frame_log: str | Path | None = None,
        hmd_config: str | Path | None = None,
        measure_latency: bool | None = None,
        window_size: tuple[int, int] = (960, 540),
    ):
        self.display = display or "auto"
        self.source = source
        self.presenter: Any = None
        self.open_error: str | None = None
        self.measure = (getattr(source, "kind", "") == "hid") if measure_latency is None else measure_latency
        self.tracker = LatencyTracker(timing=ScanTiming.from_hmd_config(hmd_config)) if self.measure else None
        self._switch: ReadPixelSwitch | None = None
        self._frame_log = FrameLogWriter(frame_log, {"display": self.display}) if frame_log else None
        self._rotation, self._portrait = _rotation_settings(hmd_config)
        self._window_size = window_size
        self._records: collections.OrderedDict[int, dict] = collections.OrderedDict()
        self._records_lock = threading.Lock()
        if self.tracker is not None:
            self.tracker.listeners.append(self._on_match)

    # -- frame thread ------------------------------------------------------------------------------------
    def open_presenter(self) -> Any:
        """Open the window (frame thread). None for headless; DisplayError for an impossible request."""
        from riftd.render.present import open_display

        clock = getattr(self.source, "clock", None)
        kwargs: dict[str, Any] = {"rotation": self._rotation, "portrait_rotation": self._portrait}
        if callable(clock):
            kwargs["clock"] = clock  # present times on the reports' host clock: they line up
        if self.display == "window":
            kwargs["size"] = self._window_size
        self.presenter = open_display(self.display, **kwargs)
        return self.presenter

    def wrap_renderer_factory(self, factory: Callable[..., Any] | None) -> Callable[[Any], Any] | None:
        if factory is None:
            return None

        def build(config: Any) -> Any:
            presenter = self.open_presenter()
            if presenter is None:
                return factory(config)
            try:
                inner = factory(config, ctx=presenter.ctx)
            except BaseException:
                presenter.close()
                raise
            return _PresentedRenderer(inner, presenter)

        return build

    def __call__(self, renderer: Any, record: dict) -> dict:
        p = self.presenter
        if p is None:
            return {"presented": False}
        timing, _ = p.present(renderer.output_texture, int(record["index"]))
        t_pose = _num(record.get("t_latch_host", record.get("t")))
        t_dispatch = _num(record.get("t_dispatch_host"))
        if not math.isfinite(t_dispatch) and math.isfinite(t_pose):
            t_dispatch = t_pose + _num(record.get("latch_to_dispatch_ms", math.nan)) / 1e3
        out = timing.as_record()
        out.update(timing.stages_ms(t_pose, t_dispatch))
        out["latency"] = None
        frame = FrameRecord(int(record["index"]), _num(record.get("t_sample")), t_pose, t_dispatch,
                            timing.t_present)
        if self._frame_log is not None:
            self._frame_log.write(frame)
        if self.tracker is not None and math.isfinite(frame.t_imu_device_s):
            with self._records_lock:
                self._records[frame.index] = record
                while len(self._records) > 512:
                    self._records.popitem(last=False)
            try:
                self.tracker.add_frame(frame)
            except ValueError as exc:  # a repeated index (replay --loop restarting): counted by the log
                log.debug("latency: %s", exc)
        return out

    # -- reader thread / lifecycle -----------------------------------------------------------------------
    def on_open(self) -> None:
        """After the source opened: switch the latency tester on (live headset only)."""
        if self.measure:
            self._switch = ReadPixelSwitch(self.source)
            self._switch.enable()

    def on_batch(self, batch: Any) -> None:
        if self.tracker is not None and len(batch.reports):
            self.tracker.feed_reports(batch.reports)

    def close(self) -> None:
        """Restore the Display report and close the frame log (the presenter closes with the renderer)."""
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
            record["latency"] = row_ms(row)  # the key exists already: no resize while serialised

    def stats(self) -> dict[str, Any]:
        return {
            "display": self.presenter.stats() if self.presenter is not None else None,
            "latency": self.tracker.stats() if self.tracker is not None else None,
        }


class _PresentedRenderer:
    """The pipeline's renderer, built on the presenter's context; closing it closes the window too."""

    def __init__(self, inner: Any, presenter: Any):
        self._inner = inner
        self.presenter = presenter

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def close(self) -> None:
        try:
            self.presenter.release_gl()
            self._inner.close()
        finally:
            self.presenter.close()


def _num(v: Any) -> float:
    try:
        return float(v) if v is not None else math.nan
    except (TypeError, ValueError):
        return math.nan


def _rotation_settings(hmd_config: str | Path | None) -> tuple[str, str]:
    """(rotation, portrait_rotation) from dk2.toml [presentation]; the defaults if it has none."""
    import tomllib

    from riftd.render.present import rotation_from_config

    try:
        if hmd_config is None:
            from riftd.paths import config_file

            hmd_config = config_file("hmd/dk2.toml")
        data = tomllib.loads(Path(hmd_config).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        log.warning("HMD config unreadable for the display rotation (%s): defaults", exc)
        return "auto", "left"
    return rotation_from_config(data.get("presentation"))
