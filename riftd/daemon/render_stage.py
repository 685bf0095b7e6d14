"""The pipeline's renderer: the raycaster built from the config, living on the frame thread.

The GL context is created here, on the thread that renders (GL contexts are bound to one thread);
``apply`` turns a runtime config change into ``update_settings`` or, for a new scene, a new
raycaster.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
import weakref
from collections.abc import Callable
from typing import Any

from riftd.core import paths
from riftd.daemon.config import HMD, Config, ConfigError

log = logging.getLogger("riftd.render")

#: How often a wait for the render process looks at the child's health and the shutdown flag.
POLL_S = 0.05
#: On shutdown the render process gets this long to exit by itself before it is killed; with the
#: frame-thread join this keeps a stop well inside the systemd unit's TimeoutStopSec (15 s).
CLOSE_DEADLINE_S = 2.0
#: The first frame of a new render process may take this long before it counts as hung.
FIRST_FRAME_HANG_S = 120.0
#: Restart backoff: the first retry after this long, doubling up to BACKOFF_MAX_S.
BACKOFF_FIRST_S, BACKOFF_MAX_S = 0.5, 30.0

#: Every render process and supervisor alive in this process; ``shutdown()`` sets each one's
#: ``stopping`` event. Per instance, not one global flag, so a daemon stopped earlier in the same
#: interpreter (tests, in-process CLI runs) leaves no stale state for the next one.
_LIVE: weakref.WeakSet[Any] = weakref.WeakSet()

#: [render] keys that RenderSettings takes as they are ("hmd" becomes None: the HMD config's value).
_SETTING_KEYS = ("mode", "chroma", "fov", "density", "tiers", "fovea_deg", "falloff_deg", "model", "ipd_m")


def render_settings(config: Config) -> Any:
    """RenderSettings from the [render] section."""
    from riftd.render.raycaster import RenderSettings

    kwargs: dict[str, Any] = {}
    for key in _SETTING_KEYS:
        value = config[f"render.{key}"]
        if value == HMD:
            value = None
        elif key == "tiers":
            value = tuple(value)
        kwargs[key] = value
    g = config["render.gaze"]
    if g:
        tan = (math.tan(math.radians(g[0])), math.tan(math.radians(g[1])))
        kwargs["gaze"] = (tan, tan)
    return RenderSettings(**kwargs).validate()


#: A scene file larger than this is refused before it is read (the bundled ones are a few KiB).
SCENE_MAX_BYTES = 1 << 20


def _load_scene(name: str) -> Any:
    """Only a regular file under SCENE_MAX_BYTES is read (a FIFO would block, /dev/zero never ends)."""
    from riftd.render.scene import parse_scene

    path = paths.scene_file(name)
    data = paths.read_regular_file(path, SCENE_MAX_BYTES, "scene file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"scene file {path}: not UTF-8 (byte {exc.start}: {exc.reason})") from None
    try:
        return parse_scene(text, path)
    except OverflowError as exc:  # a number of hundreds of digits where a float belongs
        raise ValueError(f"scene file {path}: a number is out of range ({exc})") from None


class RaycastRenderer:
    """Owns the context, the HMD model, the scene and the Raycaster for one frame thread."""

    def __init__(self, config: Config, ctx: Any = None):
        """``ctx``: a context to render on (a presentation window's, which owns it), else a headless one."""
        from riftd.render.context import create_context
        from riftd.render.optics import Hmd
        from riftd.render.raycaster import Raycaster

        self._Raycaster = Raycaster
        self._own_ctx = ctx is None
        self.ctx = create_context() if ctx is None else ctx
        self.hmd = Hmd.load(paths.config_file("hmd/dk2.toml"))
        self.scene_name = config["render.scene"]
        self.governor: Any = None
        self.raycaster = Raycaster(self.ctx, self.hmd, _load_scene(self.scene_name), self._governed(config))

    @staticmethod
    def check_scene(name: str) -> None:
        """Refuse a scene that does not load (used by `config.set` before accepting the change)."""
        try:
            _load_scene(name)
        except Exception as exc:
            raise ConfigError("render.scene", str(exc)) from None

    def render(self, q: Any, eye_positions: Any = None, gaze: Any = None, index: int = 0) -> Any:
        """``index``: the frame slot (used by the render process to tag what it presents)."""
        stats = self.raycaster.render(q, eye_positions=eye_positions, gaze=gaze)
        self._govern(stats)
        return stats

    # ---- frame-time governor (riftd/daemon/governor.py): the settings each frame is rendered with

    def _governed(self, config: Config) -> Any:
        """RenderSettings for ``config``, through the governor when ``render.governor`` is on; a new
        governor only when what it governs (settings, budget, floor) changed."""
        from riftd.daemon.governor import Floor, RenderGovernor, budget_from_config

        base = render_settings(config)
        if not config["render.governor"]:
            self.governor = None
            return base
        budget = budget_from_config(config["render.budget_ms"], config["render.fps"])
        floor = Floor(
            density=config["render.floor_density"],
            chroma=config["render.floor_chroma"],
            scale=int(config["render.floor_scale"]),
        )
        if self.governor is None or self.governor.key != (base, budget, floor):
            prior = self.governor.governor.ms_per_cost() if self.governor is not None else None
            self.governor = RenderGovernor(base, self.hmd.config["sampling"], budget, floor, prior)
        return self.governor.settings()

    def _govern(self, stats: Any) -> None:
        """Judge the frame just rendered (its state goes out with its stats), then switch settings
        for the next one if the governor chose other ones."""
        if self.governor is None:
            return
        frame = self.governor.state()  # the rung this frame was rendered on
        changed = self.governor.observe(float(stats.wall_ms))
        after = self.governor.state()
        after.update(
            level=frame["level"],
            choice=frame["choice"],
            next_level=after["level"],
            wall_ms=float(stats.wall_ms),
        )
        stats.extra["governor"] = after
        if changed:
            self.raycaster.update_settings(self.governor.settings())

    def read_image(self) -> Any:
        return self.raycaster.read_image()

    @property
    def output_texture(self) -> Any:
        return self.raycaster.output_texture

    def apply(self, config: Config) -> None:
        if config["render.scene"] != self.scene_name:
            self.scene_name = config["render.scene"]
            old = self.raycaster
            self.raycaster = self._Raycaster(
                self.ctx, self.hmd, _load_scene(self.scene_name), self._governed(config)
            )
            release = getattr(old, "release", None)
            if release:
                release()
        else:
            self.raycaster.update_settings(self._governed(config))

    def close(self) -> None:
        release = getattr(self.raycaster, "release", None)
        if release:
            release()
        if self._own_ctx:
            self.ctx.release()


class _Stats:
    """FrameStats as it comes back from the render process (the fields the pipeline reads)."""

    __slots__ = ("extra", "gpu_ms", "pixels_reconstructed", "present", "rays", "wall_ms")

    def __init__(self, d: dict[str, Any]):
        self.rays = d["rays"]
        self.pixels_reconstructed = d["pixels_reconstructed"]
        self.gpu_ms = d["gpu_ms"]
        self.wall_ms = d["wall_ms"]
        self.extra = {**d.get("extra", {}), "governor": d.get("governor")}  # governor: as FrameStats.extra
        self.present = d.get("present", {})


def _lower_priority(config: Config) -> dict[str, Any]:
    """When the CPU is short (llvmpipe renders on it), tracking and the socket API come first: a late
    frame is skipped and counted, a late sample read could be lost (riftd/daemon/priority.py). Runs before
    any GL library is loaded, so LP_NUM_THREADS takes effect."""
    from riftd.daemon.priority import apply_render_priority

    return apply_render_priority(config["render.nice"], config["render.sched"], config["render.lp_threads"])


def _worker(conn: Any, values: dict[str, Any], display: str | None) -> None:
    """The render process: one RaycastRenderer (on a presentation window's context when ``display``
    asks for one: glfw then runs on this process's main thread), driven by the frame thread."""

    import numpy as np

    config = Config(values, ["render process"])
    priority = _lower_priority(config)
    window = None
    try:
        if display not in (None, "none"):
            from riftd.daemon.present_stage import WindowPresenter

            window = WindowPresenter(display)
        renderer = RaycastRenderer(config, ctx=window.ctx if window is not None else None)
    except Exception as exc:
        if window is not None:
            window.close()
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", priority))
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            break
        op = msg[0]
        try:
            if op == "render":
                _, q, eyes, index = msg
                t0 = window.now() if window is not None else None  # dispatch, on the window's clock
                s = renderer.render(np.asarray(q), eye_positions=eyes)
                present = window.present(renderer, index, t_dispatch=t0) if window is not None else None
                conn.send(
                    (
                        "ok",
                        {
                            "rays": s.rays,
                            "pixels_reconstructed": int(s.pixels_reconstructed),
                            "gpu_ms": float(s.gpu_ms),
                            "wall_ms": float(s.wall_ms),
                            "present": present,
                            "governor": s.extra.get("governor"),
                        },
                    )
                )
            elif op == "read_image":
                img = np.ascontiguousarray(renderer.read_image())
                conn.send(("ok", (img.shape, str(img.dtype))))
                conn.send_bytes(memoryview(img).cast("B"))
            elif op == "apply":
                renderer.apply(Config(msg[1], ["render process"]))
                conn.send(("ok", None))
            elif op == "close":
                break
            else:
                conn.send(("error", f"unknown request {op!r}"))
        except Exception as exc:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
    if window is not None:
        window.release_gl()
    renderer.close()
    if window is not None:
        window.close()


class RenderProcess:
    """The raycaster in its own process, behind the same interface as RaycastRenderer.

    Why a process: a GL call that waits for the GPU (on llvmpipe, for the whole frame) holds Python's
    GIL, which would stall the sensor reader and the socket server for as long as a frame takes.
    Waiting on a pipe releases the GIL, so the reader and the server keep running while a frame renders.
    """

    check_scene = staticmethod(RaycastRenderer.check_scene)

    def __init__(self, config: Config, display: str | None = None):
        """``display``: ``--display``; the window opens in the render process, where the
        context lives, and each render reply carries its present timing (``stats.present``)."""
        import multiprocessing as mp

        #: set by ``shutdown()``: every wait on this render process ends at once
        self.stopping = threading.Event()
        _LIVE.add(self)
        ctx = mp.get_context("spawn")  # never fork a process that has threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_worker, args=(child, config.as_dict(), display), name="riftd-render", daemon=True
        )
        self._proc.start()
        child.close()
        #: what the render process applied to stay out of tracking's way (riftd/daemon/priority.py)
        self.priority: dict[str, Any] = self._call_reply() or {}  # or the error that kept it from starting

    def _call_reply(self, watch: FrameWatch | None = None) -> Any:
        """Wait for the render process's reply in short slices: a process that died, a shutdown, or
        (with ``watch``) a reply overdue past the watchdog's limits ends the wait with RenderFault
        instead of blocking the frame thread for as long as the child is stopped or hung."""
        while not self._conn.poll(POLL_S):
            if self.stopping.is_set():
                raise RenderFault("shutting down")
            if not self._proc.is_alive():
                raise RenderFault(f"the render process died (exit code {self._proc.exitcode})")
            if watch is not None:
                watch.check()  # raises RenderFault past the hang limit
        try:
            status, value = self._conn.recv()
        except (EOFError, OSError):
            raise RenderFault(f"the render process died (exit code {self._proc.exitcode})") from None
        if status == "error":
            raise RuntimeError(f"render process: {value}")
        return value

    def _send(self, msg: tuple[Any, ...]) -> None:
        try:
            self._conn.send(msg)
        except (OSError, ValueError):
            raise RenderFault(f"the render process is gone (exit code {self._proc.exitcode})") from None

    def render(
        self,
        q: Any,
        eye_positions: Any = None,
        gaze: Any = None,
        index: int = 0,
        watch: FrameWatch | None = None,
    ) -> _Stats:
        eyes = None if eye_positions is None else [list(map(float, e)) for e in eye_positions]
        self._send(("render", [float(x) for x in q], eyes, int(index)))
        return _Stats(self._call_reply(watch))

    def read_image(self, watch: FrameWatch | None = None) -> Any:
        import numpy as np

        self._send(("read_image",))
        shape, dtype = self._call_reply(watch)
        return np.frombuffer(self._conn.recv_bytes(), dtype=dtype).reshape(shape)

    def apply(self, config: Config, watch: FrameWatch | None = None) -> None:
        self._send(("apply", config.as_dict()))
        self._call_reply(watch)

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    def close(self, deadline_s: float = CLOSE_DEADLINE_S) -> None:
        """Ask the child to finish, give it ``deadline_s``, then kill it (SIGKILL works on a stopped
        process too): shutdown never waits on a render process that does not answer."""
        with contextlib.suppress(OSError, ValueError):
            self._conn.send(("close",))
        self._proc.join(deadline_s)
        if self._proc.is_alive():
            if deadline_s > 0:
                log.warning(
                    "render process %s did not exit in %.1f s; killing it", self._proc.pid, deadline_s
                )
            self._proc.kill()
            self._proc.join(5)
        self._conn.close()


# ----------------------------------------------------------------------------- supervision

_SUPERVISORS: weakref.WeakSet[SupervisedRenderer] = weakref.WeakSet()


def shutdown() -> None:
    """The daemon is stopping: no frame thread may wait on its render process any more."""
    for obj in list(_LIVE):
        obj.stopping.set()


def supervision_status() -> dict[str, Any] | None:
    """The render process's health for ``status`` (None when no supervised renderer exists)."""
    for sup in list(_SUPERVISORS):
        return sup.health
    return None


class RenderFault(RuntimeError):
    """The render process died, hangs, or the daemon is stopping: the frame goes unrendered."""


class FrameWatch:
    """The watchdog for one call: a reply overdue by ``budgets`` frame budgets is reported (in the
    supervisor's health, for ``status``); one overdue past ``hang_s`` is a fault (stopped or hung)."""

    def __init__(self, sup: SupervisedRenderer, what: str, budget_s: float):
        self.sup, self.what = sup, what
        self.t0 = time.monotonic()
        self.overdue_after = sup.watchdog_budgets * budget_s
        # a fresh process compiles its shaders on the first frame: on a CPU rasteriser that can take long
        self.hang_s = sup.hang_s if sup.warm else max(sup.hang_s, FIRST_FRAME_HANG_S)
        self.reported = False

    def check(self) -> None:
        waited = time.monotonic() - self.t0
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


class SupervisedRenderer:
    """A RenderProcess under a watchdog, restarted with backoff when it dies or hangs.

    Tracking and the API never depend on the renderer; the frame loop does, so here a fault costs
    frames, not the daemon: the hung or dead child is killed, frames go on unrendered (counted) and a
    new child is started after BACKOFF_FIRST_S, doubling up to BACKOFF_MAX_S while starts keep failing.
    ``health`` (swapped whole, read by the server thread) says what happened and why.
    """

    check_scene = staticmethod(RaycastRenderer.check_scene)

    def __init__(self, config: Config, display: str | None = None, start: Callable[..., Any] | None = None):
        #: set by ``shutdown()``: no restart, and a fault is final
        self.stopping = threading.Event()
        _LIVE.add(self)
        self._start = start or RenderProcess
        self._config, self._display = config, display
        self.watchdog_budgets = float(config["render.watchdog_budgets"])
        self.hang_s = float(config["render.hang_s"])
        self._proc: Any = self._start(config, display=display)  # a first start that fails is an error
        self.priority: dict[str, Any] = getattr(self._proc, "priority", {})
        self.restarts = 0
        self.unrendered = 0
        self.warm = False  # the current process has answered a frame
        self.overdue_replies = 0
        self.frame_errors = 0  # frames the render process answered with an error
        from riftd.core.logs import RateLimitedLog

        self._faults = RateLimitedLog(log)
        self._backoff = BACKOFF_FIRST_S
        self._retry_at = 0.0
        self.health: dict[str, Any] = {"state": "running", "pid": self._pid(), "restarts": 0, "reason": None}
        _SUPERVISORS.add(self)

    def _pid(self) -> int | None:
        return getattr(self._proc, "pid", None)

    def _set(self, **changes: Any) -> None:
        self.health = {
            **self.health,
            **changes,
            "restarts": self.restarts,
            "unrendered_frames": self.unrendered,
        }

    def overdue(self, reason: str) -> None:
        self.overdue_replies += 1
        self._set(state="overdue", reason=reason, overdue_replies=self.overdue_replies)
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
            self._set(state="stopped", reason=str(exc), pid=None)
            return
        self._retry_at = time.monotonic() + self._backoff
        log.error(
            "render process fault: %s; restarting in %.1f s (tracking and the API go on)", exc, self._backoff
        )
        self._set(state="restarting", reason=str(exc), pid=None, retry_in_s=self._backoff)
        self._backoff = min(self._backoff * 2, BACKOFF_MAX_S)

    def _live(self) -> Any:
        """The running process, or a new one when the backoff has passed (None meanwhile)."""
        if self._proc is not None or self.stopping.is_set() or time.monotonic() < self._retry_at:
            return self._proc
        try:
            self._proc = self._start(self._config, display=self._display)
        except Exception as exc:
            self._fault(exc)
            return None
        self.restarts += 1
        self._backoff = BACKOFF_FIRST_S
        log.warning("render process restarted (pid %s, restart %d)", self._pid(), self.restarts)
        self._set(state="running", pid=self._pid(), retry_in_s=None)
        return self._proc

    def render(self, q: Any, eye_positions: Any = None, gaze: Any = None, index: int = 0) -> Any:
        proc = self._live()
        if proc is not None:
            try:
                stats = proc.render(
                    q, eye_positions, gaze, index, watch=FrameWatch(self, f"frame {index}", self._budget_s())
                )
                self.warm = True
                if self.health["state"] in ("overdue", "error"):
                    self._set(state="running")
                return stats
            except RenderFault as exc:
                self._fault(exc)
            except RuntimeError as exc:  # the process answered with an error: this frame is lost, not the run
                self.frame_errors += 1
                self._set(state="error", reason=str(exc), frame_errors=self.frame_errors)
                self._faults("render_error", f"frame {index} not rendered: {exc}", logging.ERROR)
        self.unrendered += 1
        self._set()
        return _Stats(
            {
                "rays": {},
                "pixels_reconstructed": 0,
                "gpu_ms": 0.0,
                "wall_ms": 0.0,
                "extra": {"unrendered": True},
            }
        )

    def read_image(self) -> Any:
        proc = self._live()
        if proc is None:
            raise RuntimeError(f"no render process ({self.health['state']}: {self.health['reason']})")
        try:
            return proc.read_image(watch=FrameWatch(self, "image read-back", self._budget_s()))
        except RenderFault as exc:
            self._fault(exc)
            raise RuntimeError(f"render process fault: {exc}") from None

    def apply(self, config: Config) -> None:
        self._config = config  # a restarted process starts with the newest settings
        proc = self._live()
        if proc is None:
            return
        try:
            proc.apply(config, watch=FrameWatch(self, "settings change", self._budget_s()))
        except RenderFault as exc:
            self._fault(exc)

    def close(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None:
            proc.close(CLOSE_DEADLINE_S)
        self._set(state="closed", pid=None)
