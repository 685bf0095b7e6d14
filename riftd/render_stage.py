"""The pipeline's renderer: the raycaster built from the config, living on the frame thread.

The GL context is created here, on the thread that renders (GL contexts are bound to one thread);
``apply`` turns a runtime config change into ``update_settings`` or, for a new scene, a new
raycaster.
"""

from __future__ import annotations

import math
from typing import Any

from riftd import paths
from riftd.config import HMD, Config, ConfigError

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


def _load_scene(name: str) -> Any:
    from riftd.render.scene import load_scene

    return load_scene(paths.scene_file(name))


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

    # ---- frame-time governor (riftd/governor.py): the settings each frame is rendered with

    def _governed(self, config: Config) -> Any:
        """RenderSettings for ``config``, through the governor when ``render.governor`` is on; a new
        governor only when what it governs (settings, budget, floor) changed."""
        from riftd.governor import Floor, RenderGovernor, budget_from_config

        base = render_settings(config)
        if not config["render.governor"]:
            self.governor = None
            return base
        budget = budget_from_config(config["render.budget_ms"], config["render.fps"])
        floor = Floor(density=config["render.floor_density"], chroma=config["render.floor_chroma"])
        if self.governor is None or self.governor.key != (base, budget, floor):
            self.governor = RenderGovernor(base, self.hmd.config["sampling"], budget, floor)
        return self.governor.settings()

    def _govern(self, stats: Any) -> None:
        """Judge the frame just rendered (its state goes out with its stats), then switch settings
        for the next one if the governor chose other ones."""
        if self.governor is None:
            return
        frame = self.governor.state()  # the rung this frame was rendered on
        changed = self.governor.observe(float(stats.wall_ms))
        after = self.governor.state()
        after.update(level=frame["level"], choice=frame["choice"], next_level=after["level"])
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
    frame is skipped and counted, a late sample read could be lost (riftd/priority.py). Runs before
    any GL library is loaded, so LP_NUM_THREADS takes effect."""
    from riftd.priority import apply_render_priority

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
            from riftd.present_stage import WindowPresenter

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

        ctx = mp.get_context("spawn")  # never fork a process that has threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_worker, args=(child, config.as_dict(), display), name="riftd-render", daemon=True
        )
        self._proc.start()
        child.close()
        #: what the render process applied to stay out of tracking's way (riftd/priority.py)
        self.priority: dict[str, Any] = self._call_reply() or {}  # or the error that kept it from starting

    def _call_reply(self) -> Any:
        try:
            status, value = self._conn.recv()
        except EOFError:
            raise RuntimeError(f"the render process died (exit code {self._proc.exitcode})") from None
        if status == "error":
            raise RuntimeError(f"render process: {value}")
        return value

    def render(self, q: Any, eye_positions: Any = None, gaze: Any = None, index: int = 0) -> _Stats:
        eyes = None if eye_positions is None else [list(map(float, e)) for e in eye_positions]
        self._conn.send(("render", [float(x) for x in q], eyes, int(index)))
        return _Stats(self._call_reply())

    def read_image(self) -> Any:
        import numpy as np

        self._conn.send(("read_image",))
        shape, dtype = self._call_reply()
        return np.frombuffer(self._conn.recv_bytes(), dtype=dtype).reshape(shape)

    def apply(self, config: Config) -> None:
        self._conn.send(("apply", config.as_dict()))
        self._call_reply()

    def close(self) -> None:
        try:
            self._conn.send(("close",))
        except (OSError, ValueError):
            pass
        self._proc.join(10)
        if self._proc.is_alive():
            self._proc.kill()
        self._conn.close()
