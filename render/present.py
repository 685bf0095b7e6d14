"""Presentation: the raycaster's frame on the DK2's panel (or a desktop mirror window), through glfw.

riftd renders one landscape 1920 x 1080 frame (texel row 0 = top); the presenter draws it into a
borderless fullscreen window on the DK2's monitor, rotated for the portrait panel (render/screen_layout.py),
with vsync on, and stamps the latency tester's FrameID (frame index mod 256) into the green channel of
the corner pixels.

No CPU read-back: the window's GL context *is* the raycaster's context. ``Presenter.open`` creates the
glfw window first and wraps its context with ``moderngl.create_context(require=430)``; the daemon then
builds the Raycaster on ``presenter.ctx``, so ``raycaster.output_texture`` is sampled directly by the
present shader. (A standalone EGL context cannot share objects with a GLX/Wayland window context.)

Display selection (``--display``, the monitors and the DK2 among them: render/displays.py):

* ``none``: no window (headless).
* ``window``: an ordinary resizable desktop window, letterboxed mirror view, for development.
* ``auto``: the DK2's monitor if one is found (``find_dk2_monitor``), else none, with a log line saying
  why. Without a display server ($DISPLAY / $WAYLAND_DISPLAY unset) it is none at once.
* ``NAME``: the monitor whose glfw name is NAME (case-insensitive; a unique substring also matches).

glfw calls must come from the thread that opened the presenter (the daemon's frame thread).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, TypedDict, Unpack

import moderngl
import numpy as np
from numpy.typing import NDArray
from riftd.render.displays import (
    DK2_REFRESH_HZ,
    DisplayError,
    EdidInfo,
    MonitorInfo,
    display_server_available,
    find_dk2_monitor,
    list_monitors,
    pick_monitor,
    read_drm_edids,
    require_glfw,
)
from riftd.render.gl_shaders import GLSL_VERSION, shader_text
from riftd.render.screen_layout import (
    ROTATION_CODE,
    ROTATIONS,
    letterbox,
    resolve_rotation,
)

from riftd.core.contracts import JsonObject

try:
    import glfw
except ImportError:  # reported by require_glfw() before any use
    pass

if TYPE_CHECKING:
    # glfw's stubs name its pointer types only there (the package itself has no such attribute).
    from glfw import _GLFWwindowPointerT as Window

__all__ = ["PresentTiming", "Presenter", "PresenterOptions", "egl_context_current", "open_display"]

log = logging.getLogger("riftd.render.present")


@dataclass
class PresentTiming:
    """One present, host times on the presenter's clock (seconds) and durations in ms."""

    index: int
    frame_id: int
    t_start: float  # present() entered
    t_swap: float  # draw submitted, swap called
    t_present: float  # swap returned (and the GPU finished, with finish=True)
    present_ms: float  # t_present - t_start
    interval_ms: float  # since the previous present (NaN for the first)
    missed_vsync: int  # vsync periods skipped before this present (from the interval)
    missed_total: int
    rotation: str
    first_pixel: tuple[int, int, int] | None = None  # RGB of the framebuffer's top-left, when probed

    def as_record(self) -> JsonObject:
        """Keys for the daemon's frame record."""
        return {
            "presented": True,
            "missed_vsync": self.missed_vsync,
            "present_ms": self.present_ms,
            "t_present": self.t_present,
            "frame_id": self.frame_id,
        }

    def stages_ms(self, t_pose: float, t_dispatch: float) -> dict[str, float]:
        """Pose-to-dispatch and dispatch-to-present (timewarp-free: nothing moves the image after dispatch)."""
        return {
            "pose_to_dispatch_ms": (t_dispatch - t_pose) * 1e3,
            "dispatch_to_present_ms": (self.t_present - t_dispatch) * 1e3,
        }


def egl_context_current() -> bool:
    """True if this thread has a current EGL context (e.g. ``riftd.render.context.create_context``).

    libglvnd allows one client API per thread: a GLX make-current then fails with BadAccess, and Xlib's
    default error handler exits the process. The presenter refuses instead, with the reason.
    """
    name = ctypes.util.find_library("EGL") or "libEGL.so.1"
    try:
        egl = ctypes.CDLL(name)
    except OSError:
        return False
    fn = egl.eglGetCurrentContext
    fn.restype = ctypes.c_void_p
    return bool(fn())


def _window_hints(visible: bool) -> None:
    """A GL 4.3 core, double-buffered window whose bytes go to the panel as they are."""
    glfw.default_window_hints()
    glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, 4)
    glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, 3)
    glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
    glfw.window_hint(glfw.OPENGL_FORWARD_COMPAT, True)
    glfw.window_hint(glfw.DOUBLEBUFFER, True)
    glfw.window_hint(glfw.SRGB_CAPABLE, False)  # the raycaster's bytes go to the panel as they are
    glfw.window_hint(glfw.VISIBLE, visible)


def _create_window(
    monitor: MonitorInfo | None, size: tuple[int, int], title: str
) -> tuple[Window | None, float, Exception | None]:
    """(window or None, the monitor's refresh rate or 0, the error glfw raised)."""
    try:
        if monitor is not None:
            if monitor.handle is None:
                raise ValueError(f"monitor {monitor.name!r} has no glfw handle (not from list_monitors)")
            mode = glfw.get_video_mode(monitor.handle)
            # "Windowed full screen": the monitor's current mode, so no mode switch happens.
            glfw.window_hint(glfw.RED_BITS, mode.bits.red)
            glfw.window_hint(glfw.GREEN_BITS, mode.bits.green)
            glfw.window_hint(glfw.BLUE_BITS, mode.bits.blue)
            glfw.window_hint(glfw.REFRESH_RATE, mode.refresh_rate)
            glfw.window_hint(glfw.AUTO_ICONIFY, False)  # stay up when focus moves to the desktop
            glfw.window_hint(glfw.DECORATED, False)
            window = glfw.create_window(mode.size.width, mode.size.height, title, monitor.handle, None)
            return (window or None), float(mode.refresh_rate), None
        glfw.window_hint(glfw.RESIZABLE, True)
        return (glfw.create_window(int(size[0]), int(size[1]), title, None, None) or None), 0.0, None
    except Exception as exc:
        return None, 0.0, exc


class Presenter:
    """A glfw window whose GL context the raycaster renders into; ``present(texture, index)`` per frame.

    Use ``Presenter.open`` (or ``open_display`` for the ``--display`` semantics). ``ctx`` is the moderngl
    context to build the Raycaster on.
    """

    def __init__(
        self,
        window: Window,
        ctx: moderngl.Context,
        *,
        monitor: MonitorInfo | None,
        rotation: str,
        portrait_rotation: str,
        refresh_hz: float,
        clock: Callable[[], float],
        vsync: bool,
        finish: bool,
        row0_top: bool,
    ):
        require_glfw()
        self.window: Window | None = window
        self.ctx = ctx
        self.monitor = monitor
        self.rotation_setting = rotation
        self.portrait_rotation = portrait_rotation
        self.refresh_hz = refresh_hz if refresh_hz and refresh_hz > 0 else DK2_REFRESH_HZ
        self.clock = clock
        self.vsync = vsync
        self.finish = finish
        self.row0_top = row0_top
        self.prog: moderngl.Program | None = ctx.program(
            vertex_shader=f"{GLSL_VERSION}\n" + shader_text("fullscreen.vert.glsl"),
            fragment_shader=f"{GLSL_VERSION}\n" + shader_text("present.frag.glsl"),
        )
        self.vao: moderngl.VertexArray | None = ctx.vertex_array(self.prog, [])
        self._nearest: moderngl.Sampler | None = ctx.sampler(
            filter=(moderngl.NEAREST, moderngl.NEAREST), repeat_x=False, repeat_y=False
        )
        self._linear: moderngl.Sampler | None = ctx.sampler(
            filter=(moderngl.LINEAR, moderngl.LINEAR), repeat_x=False, repeat_y=False
        )
        self._owns_glfw = False  # set by open(): close() terminates glfw too
        self.found_by = ""  # how --display chose the monitor (for the user: stats()["found_by"])
        self._last_present: float | None = None
        self.presented = 0
        self.missed_total = 0
        self.last: PresentTiming | None = None

    # -- construction ----------------------------------------------------------------------------------
    @classmethod
    def open(
        cls,
        monitor: MonitorInfo | None = None,
        *,
        size: tuple[int, int] = (960, 540),
        rotation: str = "auto",
        portrait_rotation: str = "left",
        title: str = "riftd",
        clock: Callable[[], float] = time.monotonic,
        vsync: bool = True,
        finish: bool = True,
        visible: bool = True,
        row0_top: bool = True,
        init: bool = True,
    ) -> Presenter:
        """A borderless fullscreen window on ``monitor`` (keeping its current mode), or a desktop window
        of ``size`` when ``monitor`` is None. Raises DisplayError with the reason."""
        require_glfw()
        if rotation not in ROTATIONS or portrait_rotation not in ("left", "right"):
            raise ValueError(f"rotation {rotation!r} / portrait_rotation {portrait_rotation!r}")
        if egl_context_current():
            raise DisplayError(
                "a headless EGL context is current on this thread; open the presenter on a thread without "
                "one (the frame thread) and build the raycaster on presenter.ctx"
            )
        if init and not glfw.init():
            raise DisplayError("glfw could not initialise (no usable display server?)")
        _window_hints(visible)
        window, refresh, err = _create_window(monitor, size, title)
        if window is None:
            if init:
                glfw.terminate()
            raise DisplayError(f"could not open a GL 4.3 core window ({err or 'glfw returned no window'})")
        ctx = cls._window_context(window, vsync, init)
        try:
            p = cls(
                window,
                ctx,
                monitor=monitor,
                rotation=rotation,
                portrait_rotation=portrait_rotation,
                refresh_hz=refresh,
                clock=clock,
                vsync=vsync,
                finish=finish,
                row0_top=row0_top,
            )
        except Exception as exc:  # the present shader did not build: a bug, but no window may leak
            glfw.destroy_window(window)
            if init:
                glfw.terminate()
            raise DisplayError(f"the present pass could not be built ({exc})") from exc
        p._owns_glfw = init
        where = f"fullscreen on {monitor.name!r}" if monitor else f"window {size[0]}x{size[1]}"
        log.info(
            "presenting %s, GL %s, vsync %s, rotation %s",
            where,
            ctx.info.get("GL_VERSION"),
            vsync,
            p.current_rotation(),
        )
        return p

    @staticmethod
    def _window_context(window: Window, vsync: bool, init: bool) -> moderngl.Context:
        """The window's GL context, current on this thread, as a moderngl context (GL 4.3 at least)."""
        glfw.make_context_current(window)
        glfw.swap_interval(1 if vsync else 0)
        try:
            return moderngl.create_context(require=430)
        except Exception as exc:
            glfw.destroy_window(window)
            if init:
                glfw.terminate()
            raise DisplayError(f"the window's GL context is below 4.3 or unusable ({exc})") from exc

    # -- per frame -------------------------------------------------------------------------------------
    def _window(self) -> Window:
        if self.window is None:
            raise DisplayError("the presenter is closed")
        return self.window

    @property
    def framebuffer_size(self) -> tuple[int, int]:
        w, h = glfw.get_framebuffer_size(self._window())
        return int(w), int(h)

    def current_rotation(self) -> str:
        return resolve_rotation(self.rotation_setting, self.framebuffer_size, self.portrait_rotation)

    def make_current(self) -> None:
        glfw.make_context_current(self._window())

    @property
    def should_close(self) -> bool:
        """The user closed the (mirror) window; presenting goes on until the daemon reacts."""
        return bool(glfw.window_should_close(self._window()))

    def present(
        self, texture: moderngl.Texture, index: int, *, readback: bool = False, probe: bool = False
    ) -> tuple[PresentTiming, NDArray[np.uint8] | None]:
        """Draw ``texture`` (landscape) rotated into the window, FrameID ``index % 256`` in the corner
        pixels, and swap. With ``readback`` also return the framebuffer as presented (uint8 [h, w, 3],
        rows top first; read before the swap, for tests). ``probe`` reads back only the top-left pixel
        (``PresentTiming.first_pixel``): what a headset's latency tester would see."""
        t0 = self.clock()
        glfw.poll_events()
        fb = self.framebuffer_size
        rotation = resolve_rotation(self.rotation_setting, fb, self.portrait_rotation)
        image, first = self._draw(texture, index, fb, rotation, readback, probe)
        t1 = self.clock()
        glfw.swap_buffers(self._window())
        if self.finish:
            self.ctx.finish()  # the swap may only be queued: wait, so t_present is when it really happened
        t2 = self.clock()
        interval = (t2 - self._last_present) if self._last_present is not None else math.nan
        missed = 0
        if self.vsync and math.isfinite(interval):
            missed = max(0, round(interval * self.refresh_hz) - 1)
        self.missed_total += missed
        self._last_present = t2
        self.presented += 1
        self.last = PresentTiming(
            int(index),
            int(index) % 256,
            t0,
            t1,
            t2,
            (t2 - t0) * 1e3,
            interval * 1e3,
            missed,
            self.missed_total,
            rotation,
            first,
        )
        return self.last, image

    def _draw(
        self,
        texture: moderngl.Texture,
        index: int,
        fb: tuple[int, int],
        rotation: str,
        readback: bool,
        probe: bool,
    ) -> tuple[NDArray[np.uint8] | None, tuple[int, int, int] | None]:
        """The present pass into the window's back buffer; (the framebuffer, its first pixel) as read."""
        if self.prog is None or self.vao is None or self._nearest is None or self._linear is None:
            raise DisplayError("the presenter's GL objects were released")
        tw, th = texture.size
        shown = (th, tw) if rotation in ("left", "right") else (tw, th)
        vp = letterbox(fb, shown)
        self.ctx.screen.use()
        self.ctx.viewport = (0, 0, fb[0], fb[1])
        texture.use(location=0)
        sampler = self._nearest if (vp[2], vp[3]) == shown else self._linear
        sampler.use(location=0)
        for name, value in (
            ("frame", 0),
            ("rotation", ROTATION_CODE[rotation]),
            ("viewport", vp),
            ("fb_size", fb),
            ("frame_id", int(index) % 256),
            ("row0_top", self.row0_top),
        ):
            u = self.prog[name]
            if isinstance(u, moderngl.Uniform):
                u.value = value
        self.vao.render(vertices=3)
        image = None
        if readback:
            raw = self.ctx.screen.read(viewport=(0, 0, fb[0], fb[1]), components=3, alignment=1)
            image = np.frombuffer(raw, np.uint8).reshape(fb[1], fb[0], 3)[::-1].copy()
        first = None
        if probe:
            px = self.ctx.screen.read(viewport=(0, fb[1] - 1, 1, 1), components=3, alignment=1)
            first = (px[0], px[1], px[2])
        sampler.clear(location=0)
        return image, first

    def next_vsync_estimate(self, now: float | None = None) -> float:
        """Host time of the next vsync, assuming presents land on vsyncs (for the pose's display time)."""
        now = self.clock() if now is None else now
        period = 1.0 / self.refresh_hz
        if self._last_present is None:
            return now + period
        n = max(1, math.ceil((now - self._last_present) / period))
        return self._last_present + n * period

    def stats(self) -> JsonObject:
        """Safe from any thread (no glfw call) and after ``close``."""
        return {
            "presented": self.presented,
            "missed_vsync": self.missed_total,
            "monitor": self.monitor.name if self.monitor else None,
            "found_by": self.found_by,
            "rotation": self.last.rotation if self.last else None,
            "refresh_hz": self.refresh_hz,
            "last_present_ms": self.last.present_ms if self.last else None,
        }

    def release_gl(self) -> None:
        """Free the present pass's GL objects (before whoever owns ``ctx`` releases it). Idempotent."""
        for obj in (self.vao, self.prog, self._nearest, self._linear):
            if obj is not None:
                try:
                    obj.release()
                except Exception:  # the context is gone already: nothing left to free
                    pass
        self.vao = self.prog = None
        self._nearest = self._linear = None

    def close(self) -> None:
        if self.window is None:
            return
        self.release_gl()
        glfw.destroy_window(self.window)
        self.window = None
        if self._owns_glfw:
            glfw.terminate()


class PresenterOptions(TypedDict, total=False):
    """What open_display passes on to Presenter.open."""

    size: tuple[int, int]
    rotation: str
    portrait_rotation: str
    title: str
    clock: Callable[[], float]
    vsync: bool
    finish: bool
    visible: bool
    row0_top: bool


def _owning(p: Presenter) -> Presenter:
    p._owns_glfw = True  # open_display initialised glfw: closing the presenter terminates it
    return p


def open_display(
    spec: str,
    *,
    env: Mapping[str, str] | None = None,
    edids: Iterable[EdidInfo] | None = None,
    required: bool = False,
    **presenter_kwargs: Unpack[PresenterOptions],
) -> Presenter | None:
    """``--display auto|NAME|none|window``: a Presenter, or None to run headless (logged, with the reason).

    ``auto`` never fails: anything missing means headless. ``window`` and ``NAME`` were asked for, so
    anything missing raises DisplayError. ``required``: a window is needed (``auto`` without a DK2
    raises DisplayError saying why, and so does ``none``). ``presenter_kwargs`` go to Presenter.open.
    """
    spec = (spec or "auto").strip()
    if spec == "none":
        if required:
            raise DisplayError("--display none: this needs a window on the DK2's monitor")
        return None
    soft = spec == "auto" and not required  # auto may fall back to headless
    if not display_server_available(env):
        if soft:
            log.warning(
                "display auto: no display server ($DISPLAY / $WAYLAND_DISPLAY unset): running headless"
            )
            return None
        raise DisplayError(f"--display {spec}: no display server ($DISPLAY / $WAYLAND_DISPLAY unset)")
    require_glfw()
    if not glfw.init():
        if soft:
            log.warning("display auto: glfw could not connect to the display server: running headless")
            return None
        names = os.environ if env is None else env
        where = names.get("WAYLAND_DISPLAY") or names.get("DISPLAY")
        raise DisplayError(
            f"--display {spec}: glfw could not connect to the display server"
            + (f" ({where!r} from $WAYLAND_DISPLAY / $DISPLAY)" if where else "")
        )
    try:
        return _open_initialised(spec, edids, required, presenter_kwargs)
    except DisplayError as exc:
        glfw.terminate()
        if soft:
            log.warning("display auto: %s: running headless", exc)
            return None
        raise
    except BaseException:
        glfw.terminate()
        raise


def _open_initialised(
    spec: str, edids: Iterable[EdidInfo] | None, required: bool, kwargs: PresenterOptions
) -> Presenter | None:
    """open_display once glfw is initialised: the window the spec names (None: auto found no DK2)."""
    if spec == "window":
        p = _owning(Presenter.open(None, init=False, **kwargs))
        p.found_by = "--display window (desktop mirror window)"
        return p
    monitors = list_monitors()
    if spec == "auto":
        monitor, why = find_dk2_monitor(monitors, read_drm_edids() if edids is None else edids)
        if monitor is None:
            if required:
                raise DisplayError(f"--display auto: {why}; name the DK2's monitor with --display NAME")
            log.warning("display auto: %s: running headless (--display window for a mirror view)", why)
            glfw.terminate()
            return None
        log.info("display auto: DK2 found: %s", why)
    else:
        monitor = pick_monitor(spec, monitors)
        why = f"--display {spec!r}"
    p = _owning(Presenter.open(monitor, init=False, **kwargs))
    p.found_by = why
    return p
