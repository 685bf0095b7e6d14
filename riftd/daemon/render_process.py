"""The pipeline's renderer: the raycaster built from the config, in a process of its own.

``RaycastRenderer`` is the adapter between the daemon and the raycaster: it creates the GL context on
the thread that renders (GL contexts are bound to one thread), turns the [render] config into
RenderSettings (through the frame-time governor when ``render.governor`` is on), and turns a runtime
config change into ``update_settings`` or, for a new scene, a new raycaster.

``RenderProcess`` runs one RaycastRenderer in a child process behind the same interface (see its
docstring for why); ``riftd.daemon.supervisor`` restarts it when it dies or hangs. Nothing here loads
the raycaster or GL before a renderer is built, so a run without rendering never imports them.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from riftd.core import paths
from riftd.core.contracts import (
    EyePositions,
    Gaze,
    GovernorReport,
    RenderResult,
    ray_counts,
)
from riftd.core.errors import ConfigError
from riftd.daemon.config import HMD, Config
from riftd.daemon.governor import Floor, RaycasterLimits, RenderGovernor, budget_from_config

if TYPE_CHECKING:
    import moderngl

    from riftd.daemon.present import WindowPresenter
    from riftd.render.frame_stats import FrameStats
    from riftd.render.raycaster import Raycaster
    from riftd.render.scene import Scene
    from riftd.render.settings import RenderSettings

log = logging.getLogger("riftd.render")

#: How often a wait for the render process looks at the child's health and the shutdown flag.
POLL_S = 0.05
#: On shutdown the render process gets this long to exit by itself before it is killed; with the
#: frame-thread join this keeps a stop well inside the systemd unit's TimeoutStopSec (15 s).
CLOSE_DEADLINE_S = 2.0

#: What the render process applied to stay out of tracking's way (riftd/daemon/priority.py).
Priority = dict[str, int | str]


def render_settings(config: Config) -> RenderSettings:
    """RenderSettings from the [render] section (its values already checked by the config schema)."""
    from riftd.render.settings import RenderSettings

    tiers = config["render.tiers"]
    fovea, falloff, model = config["render.fovea_deg"], config["render.falloff_deg"], config["render.model"]
    g = config["render.gaze"]
    gaze = None
    if g:
        tan = (math.tan(math.radians(g[0])), math.tan(math.radians(g[1])))
        gaze = (tan, tan)
    return RenderSettings(
        mode=config["render.mode"],
        chroma=config["render.chroma"],
        fov=config["render.fov"],
        density=config["render.density"],
        tiers=None if tiers == HMD else (float(tiers[0]), float(tiers[1])),
        fovea_deg=None if fovea == "hmd" else fovea,
        falloff_deg=None if falloff == "hmd" else falloff,
        model=None if model == HMD else model,
        ipd_m=config["render.ipd_m"],
        gaze=gaze,
    ).validate()


def raycaster_limits() -> RaycasterLimits:
    """What the raycaster accepts, for the governor (which knows no GL)."""
    from riftd.render.settings import DENSITY_RANGE, RENDER_SCALES

    return RaycasterLimits(density_range=DENSITY_RANGE, render_scales=RENDER_SCALES)


#: A scene file larger than this is refused before it is read (the bundled ones are a few KiB).
SCENE_MAX_BYTES = 1 << 20


def _load_scene(name: str) -> Scene:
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


def check_scene(name: str) -> None:
    """Refuse a scene that does not load (``config.set`` asks before it accepts the change)."""
    try:
        _load_scene(name)
    except Exception as exc:
        raise ConfigError("render.scene", str(exc)) from None


class RaycastRenderer:
    """Owns the context, the HMD model, the scene and the Raycaster for one frame thread."""

    def __init__(self, config: Config, ctx: moderngl.Context | None = None):
        """``ctx``: a context to render on (a presentation window's, which owns it), else a headless one."""
        from riftd.render.context import create_context
        from riftd.render.optics import Hmd

        self._own_ctx = ctx is None
        self.ctx = create_context() if ctx is None else ctx
        self.hmd = Hmd.load(paths.config_file("hmd/dk2.toml"))
        self.scene_name: str = config["render.scene"]
        self.governor: RenderGovernor[RenderSettings] | None = None
        self.last_frame: FrameStats | None = None  # the raycaster's own account of the last frame
        self.raycaster = self._raycaster(config)

    def _raycaster(self, config: Config) -> Raycaster:
        from riftd.render.raycaster import Raycaster

        return Raycaster(self.ctx, self.hmd, _load_scene(self.scene_name), self._governed(config))

    check_scene = staticmethod(check_scene)

    def render(
        self,
        q: NDArray[np.float64],
        eye_positions: EyePositions | None = None,
        gaze: Gaze | None = None,
        index: int = 0,
    ) -> RenderResult:
        """``index``: the frame slot (a presenting wrapper tags what it presents with it)."""
        stats = self.raycaster.render(q, eye_positions=eye_positions, gaze=gaze)
        self.last_frame = stats
        return RenderResult(
            ray_counts(stats.rays),
            int(stats.pixels_reconstructed),
            float(stats.gpu_ms),
            float(stats.wall_ms),
            governor=self._govern(float(stats.wall_ms)),
            temporal=stats.temporal,
        )

    # ---- frame-time governor (riftd/daemon/governor.py): the settings each frame is rendered with

    def _governed(self, config: Config) -> RenderSettings:
        """RenderSettings for ``config``, through the governor when ``render.governor`` is on; a new
        governor only when what it governs (settings, budget, floor) changed."""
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
            self.governor = RenderGovernor(
                base, self.hmd.config["sampling"], budget, floor, prior, limits=raycaster_limits()
            )
        return self.governor.settings()

    def _govern(self, wall_ms: float) -> GovernorReport | None:
        """Judge the frame just rendered (its state goes out with its stats), then switch settings
        for the next one if the governor chose other ones."""
        if self.governor is None:
            return None
        frame = self.governor.state()  # the rung this frame was rendered on
        changed = self.governor.observe(wall_ms)
        after = self.governor.state()
        after["level"], after["choice"] = frame["level"], frame["choice"]
        after["next_level"] = self.governor.governor.level
        after["wall_ms"] = wall_ms
        if changed:
            self.raycaster.update_settings(self.governor.settings())
        return after

    def read_image(self) -> NDArray[np.uint8]:
        return self.raycaster.read_image()

    @property
    def output_texture(self) -> moderngl.Texture:
        return self.raycaster.output_texture

    def apply(self, config: Config) -> None:
        if config["render.scene"] != self.scene_name:
            self.scene_name = config["render.scene"]
            old, self.raycaster = self.raycaster, self._raycaster(config)
            old.release()
        else:
            self.raycaster.update_settings(self._governed(config))

    def close(self) -> None:
        self.raycaster.release()
        if self._own_ctx:
            self.ctx.release()


# ----------------------------------------------------------------------------- the render process


def _lower_priority(config: Config) -> Priority:
    """When the CPU is short (llvmpipe renders on it), tracking and the socket API come first: a late
    frame is skipped and counted, a late sample read could be lost (riftd/daemon/priority.py). Runs before
    any GL library is loaded, so LP_NUM_THREADS takes effect."""
    from riftd.daemon.priority import apply_render_priority

    return apply_render_priority(config["render.nice"], config["render.sched"], config["render.lp_threads"])


def _eyes(value: object) -> EyePositions | None:
    if value is None:
        return None
    if not (isinstance(value, list | tuple) and len(value) == 2):
        raise ValueError(f"eye positions: expected two 3-vectors, got {value!r}")
    return (np.asarray(value[0], dtype=np.float64), np.asarray(value[1], dtype=np.float64))


class _Worker:
    """The render process's side of the pipe: one RaycastRenderer (on a presentation window's context
    when one is open: glfw then runs on this process's main thread), driven by the frame thread."""

    def __init__(self, conn: Connection, renderer: RaycastRenderer, window: WindowPresenter | None):
        self.conn, self.renderer, self.window = conn, renderer, window

    def serve(self) -> None:
        while True:
            try:
                msg = self.conn.recv()
            except EOFError:
                break
            op = msg[0] if isinstance(msg, tuple) and msg else None
            if op == "close":
                break
            try:
                self._handle(op, msg)
            except Exception as exc:
                self.conn.send(("error", f"{type(exc).__name__}: {exc}"))

    def _handle(self, op: object, msg: tuple[object, ...]) -> None:
        if op == "render":
            _, q, eyes, index = msg
            if not isinstance(index, int):
                raise ValueError(f"frame index {index!r} is not an integer")
            self.conn.send(("ok", self._render(np.asarray(q, dtype=np.float64), _eyes(eyes), index)))
        elif op == "read_image":
            img = np.ascontiguousarray(self.renderer.read_image(), dtype=np.uint8)
            self.conn.send(("ok", img.shape))
            self.conn.send_bytes(img.tobytes())
        elif op == "apply" and isinstance(msg[1], dict):
            self.renderer.apply(Config(msg[1], ["render process"]))
            self.conn.send(("ok", None))
        else:
            self.conn.send(("error", f"unknown request {op!r}"))

    def _render(self, q: NDArray[np.float64], eyes: EyePositions | None, index: int) -> RenderResult:
        window = self.window
        t0 = window.now() if window is not None else None  # dispatch, on the window's clock
        result = self.renderer.render(q, eye_positions=eyes)
        if window is None:
            return result
        return RenderResult.of(result, window.present(self.renderer, index, t_dispatch=t0))

    def close(self) -> None:
        if self.window is not None:
            self.window.release_gl()
        self.renderer.close()
        if self.window is not None:
            self.window.close()


def _worker(conn: Connection, values: dict[str, dict[str, object]], display: str | None) -> None:
    """The render process's entry point: start the renderer (and the window), say ready, serve."""
    config = Config(values, ["render process"])
    priority = _lower_priority(config)
    window = None
    try:
        if display not in (None, "none"):
            from riftd.daemon.present import WindowPresenter

            window = WindowPresenter(display)
        renderer = RaycastRenderer(config, ctx=window.ctx if window is not None else None)
    except Exception as exc:
        if window is not None:
            window.close()
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", priority))
    worker = _Worker(conn, renderer, window)
    worker.serve()
    worker.close()


class RenderFault(RuntimeError):
    """The render process died, hangs, or the daemon is stopping: the frame goes unrendered."""


class ReplyWatch(Protocol):
    """Looked at while a reply is awaited (``riftd.daemon.supervisor.FrameWatch``): raises RenderFault
    when the reply is overdue past its limit."""

    def check(self) -> None: ...


class RenderProcess:
    """The raycaster in its own process, behind the same interface as RaycastRenderer.

    Why a process: a GL call that waits for the GPU (on llvmpipe, for the whole frame) holds Python's
    GIL, which would stall the sensor reader and the socket server for as long as a frame takes.
    Waiting on a pipe releases the GIL, so the reader and the server keep running while a frame renders.
    """

    check_scene = staticmethod(check_scene)

    def __init__(self, config: Config, display: str | None = None, stopping: threading.Event | None = None):
        """``display``: ``--display``; the window opens in the render process, where the context
        lives, and each render reply carries its present timing (``RenderResult.present``).
        ``stopping``: set when the daemon stops (every wait on this process then ends at once)."""
        import multiprocessing as mp

        self.stopping = stopping if stopping is not None else threading.Event()
        ctx = mp.get_context("spawn")  # never fork a process that has threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_worker, args=(child, config.as_dict(), display), name="riftd-render", daemon=True
        )
        self._proc.start()
        child.close()
        ready = self._call_reply()  # or the error that kept it from starting
        #: what the render process applied to stay out of tracking's way (riftd/daemon/priority.py)
        self.priority: Priority = (
            {str(k): v for k, v in ready.items() if isinstance(v, int | str)}
            if isinstance(ready, dict)
            else {}
        )

    def _call_reply(self, watch: ReplyWatch | None = None) -> object:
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
            reply = self._conn.recv()
        except (EOFError, OSError):
            raise RenderFault(f"the render process died (exit code {self._proc.exitcode})") from None
        if not (isinstance(reply, tuple) and len(reply) == 2):
            raise RenderFault(f"the render process answered {reply!r}, not (status, value)")
        status, value = reply
        if status == "error":
            raise RuntimeError(f"render process: {value}")
        return value

    def _send(self, msg: tuple[object, ...]) -> None:
        try:
            self._conn.send(msg)
        except (OSError, ValueError):
            raise RenderFault(f"the render process is gone (exit code {self._proc.exitcode})") from None

    def render(
        self,
        q: NDArray[np.float64],
        eye_positions: EyePositions | None = None,
        gaze: Gaze | None = None,
        index: int = 0,
        watch: ReplyWatch | None = None,
    ) -> RenderResult:
        """``gaze`` is the config's (``render.gaze``), which the render process has already."""
        eyes = None if eye_positions is None else [[float(x) for x in e] for e in eye_positions]
        self._send(("render", [float(x) for x in q], eyes, int(index)))
        reply = self._call_reply(watch)
        if not isinstance(reply, RenderResult):
            raise RenderFault(f"the render process answered a frame with {reply!r}")
        return reply

    def read_image(self, watch: ReplyWatch | None = None) -> NDArray[np.uint8]:
        self._send(("read_image",))
        shape = self._call_reply(watch)
        if not (isinstance(shape, tuple) and all(isinstance(n, int) for n in shape)):
            raise RenderFault(f"the render process answered an image read-back with {shape!r}")
        return np.frombuffer(self._conn.recv_bytes(), dtype=np.uint8).reshape(shape)

    def apply(self, config: Config, watch: ReplyWatch | None = None) -> None:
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
