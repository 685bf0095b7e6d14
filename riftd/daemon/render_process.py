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
import dataclasses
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
from riftd.daemon.scene_bounds import mesh_limits
from riftd.daemon.traced import describe

if TYPE_CHECKING:
    import moderngl

    from riftd.daemon.present import WindowPresenter
    from riftd.render.frame_stats import FrameStats
    from riftd.render.mesh_data import MeshLimits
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
    """RenderSettings from the [render] section (its values already checked by the config schema).
    ``render.temporal`` applies where the settings can accumulate: full mode's jittered accumulation
    (``RenderSettings.can_accumulate``: one ray per pixel, chroma off or resample) and the sampled modes'
    gap filling (``can_fill_gaps``: adaptive, foveated or matched on the whole panel, bilinear); other
    settings render without it."""
    from riftd.render.settings import RenderSettings

    tiers = config["render.tiers"]
    fovea, falloff, model = config["render.fovea_deg"], config["render.falloff_deg"], config["render.model"]
    g = config["render.gaze"]
    gaze = None
    if g:
        tan = (math.tan(math.radians(g[0])), math.tan(math.radians(g[1])))
        gaze = (tan, tan)
    settings = RenderSettings(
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
    )
    if config["render.temporal"] != "off" and (settings.can_accumulate or settings.can_fill_gaps):
        settings = dataclasses.replace(settings, temporal=config["render.temporal"])
    return settings.validate()


def raycaster_limits() -> RaycasterLimits:
    """What the raycaster accepts, for the governor (which knows no GL)."""
    from riftd.render.matched import ray_model
    from riftd.render.settings import DENSITY_RANGE, RENDER_SCALES

    return RaycasterLimits(density_range=DENSITY_RANGE, render_scales=RENDER_SCALES, ray_model=ray_model)


#: How long the check of a scene that ``config.set`` asks for may take before its process is killed:
#: under the API's CONFIG_SET_TIMEOUT_S (10 s, riftd/api/methods.py; a test holds the order), so a
#: load that runs too long has stopped, its memory returned, by the time the API answers.
SCENE_CHECK_TIMEOUT_S = 8.0
#: The check process's address space (RLIMIT_AS) is the scene bounds' peak (about 1 KiB a triangle
#: at the peak of a load, MeshLimits' docstring, plus the mesh files' bytes) with this much room for
#: Python, numpy and Pillow (6 GiB in all at the default bounds); past it the load fails, not the daemon.
SCENE_CHECK_AS_ROOM = 4 << 30
PEAK_BYTES_PER_TRIANGLE = 1 << 10


def scene_check_address_space(limits: MeshLimits) -> int:
    """RLIMIT_AS for the check of a scene under ``limits``: a scene within its bounds fits."""
    return SCENE_CHECK_AS_ROOM + limits.max_triangles * PEAK_BYTES_PER_TRIANGLE + limits.max_bytes


def _load_scene(name: str, limits: MeshLimits) -> Scene:
    """The scene ``name`` (bundled name or path), read under the safe-file rule with every file its
    meshes pull in (render/scene.py, render/mesh_data.py: regular files only, O_NOFOLLOW|O_NONBLOCK,
    checked on the descriptor, size-capped, side files inside the model's folder), its meshes within
    ``limits`` (the config's scene bounds, riftd/daemon/scene_bounds.py)."""
    from riftd.render.scene import load_scene

    return load_scene(paths.scene_file(name), limits)


def _check_worker(conn: Connection, name: str, limits: MeshLimits, as_bytes: int) -> None:
    """The scene check's process: load the scene under an address-space bound, say what came of it."""
    import resource

    with contextlib.suppress(ValueError, OSError):  # a lower hard limit stays
        resource.setrlimit(resource.RLIMIT_AS, (as_bytes, resource.getrlimit(resource.RLIMIT_AS)[1]))
    try:
        _load_scene(name, limits)
    except MemoryError:
        conn.send(("error", f"scene {name}: loading it needs more than {as_bytes >> 20} MiB; refused"))
    except Exception as exc:  # what the load says is the reply: one line, no traceback
        conn.send(("error", str(exc) or type(exc).__name__))
    else:
        conn.send(("ok", ""))
    conn.close()


def check_scene(name: str, config: Config, timeout_s: float = SCENE_CHECK_TIMEOUT_S) -> None:
    """Refuse a scene that does not load within ``config``'s scene bounds (``config.set`` asks before
    it accepts the change; the bounds are start-only keys, so the render process loads under the same).

    The load runs in a process of its own, spawned for the check and killed past ``timeout_s``: a
    killable process rather than a cancel flag, because a flag is only seen between reads and nodes,
    while one numpy allocation or decode can take seconds and gigabytes; a process stops at once
    wherever it is, gives back all its memory, and runs under its own RLIMIT_AS."""
    import multiprocessing as mp

    limits = mesh_limits(config)
    ctx = mp.get_context("spawn")  # never fork a process that has threads
    reader, writer = ctx.Pipe(duplex=False)
    args = (writer, name, limits, scene_check_address_space(limits))
    proc = ctx.Process(target=_check_worker, args=args, name="riftd-scene-check", daemon=True)
    proc.start()
    writer.close()
    try:
        if not reader.poll(timeout_s):
            raise ConfigError("render.scene", f"scene {name}: loading took over {timeout_s:g} s; stopped it")
        try:
            status, message = reader.recv()
        except (EOFError, OSError, ValueError):
            raise ConfigError("render.scene", f"scene {name}: the load's process died") from None
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join(5)
        reader.close()
    if status != "ok":
        raise ConfigError("render.scene", str(message))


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
        self.limits = mesh_limits(config)  # start-only keys: every scene of this renderer has them
        self.governor: RenderGovernor[RenderSettings] | None = None
        self.last_frame: FrameStats | None = None  # the raycaster's own account of the last frame
        self.raycaster = self._raycaster(config)

    def _raycaster(self, config: Config) -> Raycaster:
        from riftd.render.raycaster import Raycaster

        return Raycaster(
            self.ctx, self.hmd, _load_scene(self.scene_name, self.limits), self._governed(config)
        )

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
        after["traced"] = describe(after["choice"], after["level"])
        if changed:  # a temporal history the rung change resets says "governor"
            self.raycaster.update_settings(self.governor.settings(), reset_reason="governor")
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
            self.raycaster.update_settings(self._governed(config), reset_reason="config")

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


def _warm_up(renderer: RaycastRenderer) -> None:
    """Render one frame (the identity pose) before saying ready: the first frame of a context compiles
    its shaders, which on llvmpipe under load takes seconds; "ready" then means the next frame comes
    in about one frame time (a replay starts its clock at ready). The governor does not judge the first
    frame on a rung, so this frame leaves it as it was; nor is a temporal history left from it (the
    first frame shown starts one, at frame 0 of the jitter)."""
    renderer.render(np.array([1.0, 0.0, 0.0, 0.0]))
    renderer.raycaster.reset_temporal("start")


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
    try:
        _warm_up(renderer)
    except Exception as exc:
        worker = _Worker(conn, renderer, window)
        worker.close()
        conn.send(("error", f"first frame: {type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", priority))
    worker = _Worker(conn, renderer, window)
    worker.serve()
    worker.close()


class RenderFault(RuntimeError):
    """The render process died, hangs, or the daemon is stopping: the frame goes unrendered."""


class RenderStopped(RenderFault):
    """The daemon is stopping: a requested stop, not a fault (nothing to log, nothing to restart)."""


#: How long a dead render process is waited for, so that its exit status can be told.
REAP_S = 1.0


def describe_exit(exitcode: int | None) -> str:
    """A render process's end as a person reads it (multiprocessing: a negative exit code is the
    signal that ended the process)."""
    import signal

    if exitcode is None:
        return "exit status not known"
    if exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit code {exitcode}"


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
        try:
            ready = self._call_reply()  # or the error that kept it from starting
        except BaseException:  # a failed or cancelled start (a stop): no child is left behind
            self.close(0.0)
            raise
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
                raise RenderStopped("shutting down")
            if not self._proc.is_alive():
                raise RenderFault(self._died())
            if watch is not None:
                watch.check()  # raises RenderFault past the hang limit
        try:
            reply = self._conn.recv()
        except (EOFError, OSError):
            if self.stopping.is_set():
                raise RenderStopped("shutting down") from None
            raise RenderFault(self._died()) from None
        if not (isinstance(reply, tuple) and len(reply) == 2):
            raise RenderFault(f"the render process answered {reply!r}, not (status, value)")
        status, value = reply
        if status == "error":
            raise RuntimeError(f"render process: {value}")
        return value

    def _died(self) -> str:
        """Why the process is gone: its pipe ends before the kernel has reaped it, so its exit status is
        waited for (REAP_S) before it is told."""
        self._proc.join(REAP_S)
        return f"the render process died ({describe_exit(self._proc.exitcode)})"

    def _send(self, msg: tuple[object, ...]) -> None:
        try:
            self._conn.send(msg)
        except (OSError, ValueError):
            if self.stopping.is_set():
                raise RenderStopped("shutting down") from None
            raise RenderFault(self._died()) from None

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
