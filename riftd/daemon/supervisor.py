"""The render process under supervision: a watchdog on every reply, restarts with backoff.

Tracking and the API never depend on the renderer; the frame loop does, so a fault of the render
process costs frames, not the daemon. ``RenderSupervision`` belongs to one daemon (the service creates
it through ``SupervisedRenderers``, the renderer factory, which holds it): ``shutdown()`` ends every
wait on that daemon's render processes, and ``status()`` is their health for ``status``.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Protocol, Required, TypedDict

import numpy as np
from numpy.typing import NDArray

from riftd.core.contracts import EyePositions, Gaze, RenderResult, empty_rays
from riftd.core.logs import RateLimitedLog
from riftd.daemon.config import Config
from riftd.daemon.render_process import (
    CLOSE_DEADLINE_S,
    Priority,
    RenderFault,
    RenderProcess,
    RenderStopped,
    ReplyWatch,
    check_scene,
)

__all__ = [
    "BACKOFF_FIRST_S",
    "BACKOFF_MAX_S",
    "FIRST_FRAME_HANG_S",
    "FrameWatch",
    "RenderHealth",
    "RenderSupervision",
    "SupervisedRenderer",
    "SupervisedRenderers",
]

log = logging.getLogger("riftd.render")

#: The first frame of a new render process may take this long before it counts as hung.
FIRST_FRAME_HANG_S = 120.0
#: Restart backoff: the first retry after this long, doubling up to BACKOFF_MAX_S.
BACKOFF_FIRST_S, BACKOFF_MAX_S = 0.5, 30.0


class RenderHealth(TypedDict, total=False):
    """The render process's health as ``status`` shows it (``render_process``)."""

    state: Required[str]  # running | overdue | error | restarting | stopped | closed
    pid: Required[int | None]
    restarts: Required[int]
    reason: Required[str | None]  # what happened last, where the state is not "running"
    unrendered_frames: int
    overdue_replies: int
    frame_errors: int  # frames the render process answered with an error
    retry_in_s: float | None


class Process(Protocol):
    """A render process as the supervisor drives it (:class:`RenderProcess`)."""

    @property
    def pid(self) -> int | None: ...
    @property
    def priority(self) -> Priority: ...

    def render(
        self,
        q: NDArray[np.float64],
        eye_positions: EyePositions | None,
        gaze: Gaze | None,
        index: int,
        watch: ReplyWatch | None,
    ) -> RenderResult: ...
    def read_image(self, watch: ReplyWatch | None) -> NDArray[np.uint8]: ...
    def apply(self, config: Config, watch: ReplyWatch | None) -> None: ...
    def close(self, deadline_s: float) -> None: ...


class StartProcess(Protocol):
    """Starts a render process (raises when it cannot start); :class:`RenderProcess` itself."""

    def __call__(self, config: Config, display: str | None, stopping: threading.Event) -> Process: ...


class FrameWatch:
    """The watchdog for one call: a reply overdue by ``budgets`` frame budgets is reported (in the
    supervisor's health, for ``status``); one overdue past ``hang_s`` is a fault (stopped or hung)."""

    def __init__(self, sup: SupervisedRenderer, what: str, budget_s: float):
        self.sup, self.what = sup, what
        self.t0 = sup.clock()
        self.overdue_after = sup.watchdog_budgets * budget_s
        # a fresh process compiles its shaders on the first frame: on a CPU rasteriser that can take long
        self.hang_s = sup.hang_s if sup.warm else max(sup.hang_s, FIRST_FRAME_HANG_S)
        self.reported = False

    def check(self) -> None:
        waited = self.sup.clock() - self.t0
        if not self.reported and waited > self.overdue_after:
            self.reported = True
            self.sup.overdue(
                f"{self.what} overdue: no reply after {waited * 1e3:.0f} ms "
                f"({self.sup.watchdog_budgets:g} frame budgets)"
            )
        if waited > self.hang_s:
            raise RenderFault(
                f"{self.what}: no reply for {waited:.1f} s (the render process is stopped or hung)"
            )


def _unrendered() -> RenderResult:
    return RenderResult(empty_rays(), 0, 0.0, 0.0, unrendered=True)


class SupervisedRenderer:
    """A RenderProcess under a watchdog, restarted with backoff when it dies or hangs.

    A fault kills the hung or dead child; frames go on unrendered (counted) and a new child is started
    after BACKOFF_FIRST_S, doubling up to BACKOFF_MAX_S while starts keep failing. ``health`` (swapped
    whole, read by the server thread) says what happened and why. ``clock``: monotonic seconds, for
    the backoff and the watchdog.
    """

    check_scene = staticmethod(check_scene)

    def __init__(
        self,
        config: Config,
        display: str | None = None,
        start: StartProcess = RenderProcess,
        *,
        stopping: threading.Event | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        #: set by the supervision's ``shutdown()``: no restart, and a fault is final
        self.stopping = stopping if stopping is not None else threading.Event()
        self.clock = clock
        self._start = start
        self._config, self._display = config, display
        self.watchdog_budgets = float(config["render.watchdog_budgets"])
        self.hang_s = float(config["render.hang_s"])
        # a first start that fails is an error
        self._proc: Process | None = start(config, display, self.stopping)
        self.priority: Priority = self._proc.priority
        self.restarts = 0
        self.unrendered = 0
        self.warm = False  # the current process has answered a frame
        self.overdue_replies = 0
        self.frame_errors = 0  # frames the render process answered with an error
        self._faults = RateLimitedLog(log)
        self._backoff = BACKOFF_FIRST_S
        self._retry_at = 0.0
        self.health: RenderHealth = {"state": "running", "pid": self._pid(), "restarts": 0, "reason": None}

    def _pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def _set(self, changes: RenderHealth | None = None) -> None:
        health = self.health.copy()
        if changes is not None:
            health.update(changes)
        health["restarts"] = self.restarts
        health["unrendered_frames"] = self.unrendered
        self.health = health

    def _state(self, state: str) -> RenderHealth:
        """A health update that changes the state only (pid, restarts and reason as they are)."""
        h = self.health
        return {"state": state, "pid": h["pid"], "restarts": h["restarts"], "reason": h["reason"]}

    def overdue(self, reason: str) -> None:
        self.overdue_replies += 1
        update = self._state("overdue")
        update["reason"], update["overdue_replies"] = reason, self.overdue_replies
        self._set(update)
        self._faults("render_overdue", f"render watchdog: {reason}")  # one line per interval

    def _budget_s(self) -> float:
        fps = self._config["render.fps"]
        return 1.0 / (75.0 if fps == "max" else float(fps))

    def _fault(self, exc: BaseException) -> None:
        proc, self._proc = self._proc, None
        self.warm = False
        if proc is not None:
            with contextlib.suppress(Exception):
                proc.close(0.0 if not self.stopping.is_set() else CLOSE_DEADLINE_S)
        if self.stopping.is_set():
            self._set({"state": "stopped", "reason": str(exc), "pid": None, "restarts": self.restarts})
            return
        self._retry_at = self.clock() + self._backoff
        log.error(
            "render process fault: %s; restarting in %.1f s (tracking and the API go on)", exc, self._backoff
        )
        update: RenderHealth = {
            "state": "restarting",
            "reason": str(exc),
            "pid": None,
            "restarts": self.restarts,
        }
        update["retry_in_s"] = self._backoff
        self._set(update)
        self._backoff = min(self._backoff * 2, BACKOFF_MAX_S)

    def _live(self) -> Process | None:
        """The running process, or a new one when the backoff has passed (None meanwhile)."""
        if self._proc is not None or self.stopping.is_set() or self.clock() < self._retry_at:
            return self._proc
        try:
            self._proc = self._start(self._config, self._display, self.stopping)
        except Exception as exc:
            self._fault(exc)
            return None
        self.restarts += 1
        self.priority = self._proc.priority
        self._backoff = BACKOFF_FIRST_S
        log.warning("render process restarted (pid %s, restart %d)", self._pid(), self.restarts)
        update = self._state("running")
        update["pid"], update["retry_in_s"] = self._pid(), None
        self._set(update)
        return self._proc

    def render(
        self,
        q: NDArray[np.float64],
        eye_positions: EyePositions | None = None,
        gaze: Gaze | None = None,
        index: int = 0,
    ) -> RenderResult:
        proc = self._live()
        if proc is not None:
            try:
                watch = FrameWatch(self, f"frame {index}", self._budget_s())
                stats = proc.render(q, eye_positions, gaze, index, watch)
                self.warm = True
                if self.health["state"] in ("overdue", "error"):
                    self._set(self._state("running"))
                return stats
            except RenderFault as exc:
                self._fault(exc)
            except RuntimeError as exc:  # the process answered with an error: this frame is lost, not the run
                self.frame_errors += 1
                update = self._state("error")
                update["reason"], update["frame_errors"] = str(exc), self.frame_errors
                self._set(update)
                self._faults("render_error", f"frame {index} not rendered: {exc}", logging.ERROR)
        self.unrendered += 1
        self._set()
        return _unrendered()

    def read_image(self) -> NDArray[np.uint8]:
        """The newest frame's image; RenderStopped once the daemon is stopping (a requested stop)."""
        proc = self._live()
        if proc is None:
            if self.stopping.is_set():
                raise RenderStopped("shutting down")
            raise RuntimeError(f"no render process ({self.health['state']}: {self.health['reason']})")
        try:
            return proc.read_image(FrameWatch(self, "image read-back", self._budget_s()))
        except RenderFault as exc:
            self._fault(exc)
            if self.stopping.is_set():
                raise RenderStopped("shutting down") from None
            raise RuntimeError(f"render process fault: {exc}") from None

    def apply(self, config: Config) -> None:
        self._config = config  # a restarted process starts with the newest settings
        proc = self._live()
        if proc is None:
            return
        try:
            proc.apply(config, FrameWatch(self, "settings change", self._budget_s()))
        except RenderFault as exc:
            self._fault(exc)

    def close(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None:
            proc.close(CLOSE_DEADLINE_S)
        update = self._state("closed")
        update["pid"] = None
        self._set(update)


class RenderSupervision:
    """One daemon's supervised renderers. ``shutdown()``: the daemon is stopping, so no frame thread
    may wait on a render process any more (each supervised renderer and the processes it starts share
    ``stopping``). Per daemon, so that one stopped earlier in the same interpreter (tests, in-process
    CLI runs) leaves nothing behind for the next one."""

    def __init__(self) -> None:
        self.stopping = threading.Event()
        self._current: SupervisedRenderer | None = None

    def adopt(self, renderer: SupervisedRenderer) -> None:
        """``renderer`` is the one whose health ``status()`` reports (the newest built)."""
        self._current = renderer

    def shutdown(self) -> None:
        self.stopping.set()

    def priority(self) -> Priority | None:
        """What the current render process applied to its own priority (None before one exists)."""
        current = self._current
        return None if current is None else current.priority

    def status(self) -> RenderHealth | None:
        """The render process's health for ``status`` (None before a supervised renderer exists)."""
        current = self._current
        return None if current is None else current.health


class SupervisedRenderers:
    """The renderer factory of a daemon that renders: a supervised render process per call (the
    pipeline calls it on its frame thread), presenting on ``display``. Holds the supervision."""

    check_scene = staticmethod(check_scene)

    def __init__(
        self,
        display: str | None = None,
        *,
        start: StartProcess = RenderProcess,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.display = display
        self.supervision = RenderSupervision()
        self._start, self._clock = start, clock

    def __call__(self, config: Config) -> SupervisedRenderer:
        renderer = SupervisedRenderer(
            config, self.display, self._start, stopping=self.supervision.stopping, clock=self._clock
        )
        self.supervision.adopt(renderer)
        return renderer
