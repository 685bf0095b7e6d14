"""Presentation: the raycaster's frame on the DK2's panel (or a desktop mirror window), through glfw.

The DK2 in extended mode is a monitor beside the desktop: a portrait 1080 x 1920 OLED at 75 Hz. riftd
renders one landscape 1920 x 1080 frame (texel row 0 = top); the presenter draws it into a borderless
fullscreen window on that monitor, rotated for the portrait panel, with vsync on, and stamps the
latency tester's FrameID (frame index mod 256) into the green channel of the corner pixels.

No CPU read-back: the window's GL context *is* the raycaster's context. ``Presenter.open`` creates the
glfw window first and wraps its context with ``moderngl.create_context(require=430)``; the daemon then
builds the Raycaster on ``presenter.ctx``, so ``raycaster.output_texture`` is sampled directly by the
present shader. (A standalone EGL context cannot share objects with a GLX/Wayland window context.)

Display selection (``--display``):

* ``none``: no window (headless, as before).
* ``window``: an ordinary resizable desktop window, letterboxed mirror view, for development.
* ``auto``: the DK2's monitor if one is found (``find_dk2_monitor``), else none, with a log line saying
  why. Without a display server ($DISPLAY / $WAYLAND_DISPLAY unset) it is none at once.
* ``NAME``: the monitor whose glfw name is NAME (case-insensitive; a unique substring also matches).

glfw calls must come from the thread that opened the presenter (the daemon's frame thread).
"""

from __future__ import annotations

import logging
import math
import os
import re
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("riftd.render.present")

#: The panel's native mode and refresh (LibOVR 0.4.4's DK2 profile; dk2.toml [panel]).
DK2_NATIVE_SIZE = (1080, 1920)
DK2_REFRESH_HZ = 75.0
#: Case-insensitive patterns for a glfw monitor name. Windows and macOS give the EDID product name
#: ("Rift DK2"); Wayland compositors give a description holding the EDID make ("Oculus VR ...", "OVR ...").
#: On X11, glfw names monitors by RandR output ("HDMI-1"), so the EDID in /sys/class/drm decides there.
DK2_NAME_PATTERN = re.compile(r"rift|oculus|\bovr", re.IGNORECASE)
#: EDID: PNP manufacturer id of Oculus VR and the DK2's monitor-name descriptor.
DK2_EDID_VENDOR = "OVR"
DK2_EDID_NAME = re.compile(r"rift", re.IGNORECASE)

ROTATIONS = ("auto", "none", "left", "right")
_ROTATION_CODE = {"none": 0, "left": 1, "right": 2}


class DisplayError(RuntimeError):
    """The requested display cannot be used (no display server, no such monitor, no GL 4.3): says why."""


# -------------------------------------------------------------------------------------------------------
# Monitors
# -------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MonitorInfo:
    name: str
    width: int  # current video mode, pixels
    height: int
    refresh_hz: float  # 0 when the server does not say (Xvfb)
    handle: Any = field(default=None, compare=False, repr=False)


@dataclass(frozen=True)
class EdidInfo:
    connector: str  # DRM connector, e.g. "HDMI-A-1" (from /sys/class/drm/card0-HDMI-A-1)
    vendor: str  # 3-letter PNP id
    name: str  # monitor-name descriptor, "" if none


def parse_edid(data: bytes) -> tuple[str, str] | None:
    """(PNP vendor id, monitor name) from an EDID base block, or None if it is not one."""
    if len(data) < 128 or data[:8] != b"\x00\xff\xff\xff\xff\xff\xff\x00":
        return None
    v = (data[8] << 8) | data[9]
    vendor = "".join(chr(((v >> s) & 0x1F) + 64) for s in (10, 5, 0))
    name = ""
    for off in (54, 72, 90, 108):
        d = data[off : off + 18]
        if d[0] == 0 and d[1] == 0 and d[3] == 0xFC:  # display descriptor: monitor name
            name = d[5:18].split(b"\n")[0].decode("ascii", "replace").strip()
    return vendor, name


def read_drm_edids(root: str | Path = "/sys/class/drm") -> list[EdidInfo]:
    """Connected monitors' EDIDs from the kernel (Linux); empty where there is no /sys/class/drm."""
    out = []
    for path in sorted(Path(root).glob("card*-*/edid")):
        try:
            parsed = parse_edid(path.read_bytes())
        except OSError:
            continue
        if parsed:
            connector = path.parent.name.split("-", 1)[1]
            out.append(EdidInfo(connector, *parsed))
    return out


def _connector_key(name: str) -> tuple[str, int] | None:
    """("HDMI", 1) from "HDMI-A-1", "HDMI-1", "HDMI1"; ("DP", 2) from "DisplayPort-2" / "DP-2"."""
    m = re.match(r"([A-Za-z]+)(?:-[A-Z])?-?(\d+)$", name.strip())
    if not m:
        return None
    kind = m.group(1).upper()
    kind = {"DISPLAYPORT": "DP", "HDMIA": "HDMI"}.get(kind, kind)
    return kind, int(m.group(2))


def _is_dk2_mode(m: MonitorInfo) -> bool:
    return (m.width, m.height) in (DK2_NATIVE_SIZE, DK2_NATIVE_SIZE[::-1]) and (
        m.refresh_hz == 0 or abs(m.refresh_hz - DK2_REFRESH_HZ) < 1.5
    )


def find_dk2_monitor(
    monitors: Sequence[MonitorInfo], edids: Iterable[EdidInfo] = ()
) -> tuple[MonitorInfo | None, str]:
    """The DK2's monitor and the rule that found it (for the log), or (None, why not).

    In order: a glfw monitor name matching ``DK2_NAME_PATTERN``; an EDID with vendor "OVR" or a "Rift"
    name whose connector matches a monitor's name; with such an EDID present, the one monitor in the DK2's
    mode (1080 x 1920 or 1920 x 1080 at 75 Hz). A 75 Hz portrait monitor alone is not taken for a DK2.
    """
    named = [m for m in monitors if DK2_NAME_PATTERN.search(m.name)]
    if len(named) >= 1:
        return named[0], f"monitor name {named[0].name!r} matches {DK2_NAME_PATTERN.pattern!r}"
    rifts = [e for e in edids if e.vendor == DK2_EDID_VENDOR or DK2_EDID_NAME.search(e.name)]
    if not rifts:
        names = ", ".join(repr(m.name) for m in monitors) or "none"
        return None, f"no DK2 among the monitors ({names}) and no Oculus EDID connected"
    for e in rifts:
        key = _connector_key(e.connector)
        for m in monitors:
            if key is not None and _connector_key(m.name) == key:
                return m, f"EDID {e.vendor} {e.name!r} on connector {e.connector} = monitor {m.name!r}"
    sized = [m for m in monitors if _is_dk2_mode(m)]
    if len(sized) == 1:
        return (
            sized[0],
            f"EDID {rifts[0].vendor} {rifts[0].name!r} connected; {sized[0].name!r} is the only monitor in the DK2's mode",
        )
    return None, (
        f"an Oculus EDID is connected ({rifts[0].connector}) but no monitor could be matched to it "
        f"({len(sized)} in the DK2's mode); is the DK2 in extended mode and enabled? name it with --display NAME"
    )


def pick_monitor(spec: str, monitors: Sequence[MonitorInfo]) -> MonitorInfo:
    """``--display NAME``: exact name (case-insensitive), else a unique substring; DisplayError otherwise."""
    names = ", ".join(repr(m.name) for m in monitors) or "none"
    exact = [m for m in monitors if m.name.lower() == spec.lower()]
    if exact:
        return exact[0]
    part = [m for m in monitors if spec.lower() in m.name.lower()]
    if len(part) == 1:
        return part[0]
    if part:
        raise DisplayError(f"--display {spec!r} matches several monitors: {', '.join(m.name for m in part)}")
    raise DisplayError(f"--display {spec!r}: no such monitor (monitors: {names})")


def display_server_available(env: Mapping[str, str] | None = None) -> bool:
    env = os.environ if env is None else env
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


# -------------------------------------------------------------------------------------------------------
# Rotation
# -------------------------------------------------------------------------------------------------------


def rotation_from_config(presentation: Mapping[str, Any] | None) -> tuple[str, str]:
    """(rotation, portrait_rotation) from dk2.toml ``[presentation]`` (D's section).

    ``orientation = "landscape"``: the OS shows the frame as is (the user rotated the output), "none".
    ``"portrait"``: "auto", rotating by ``portrait_rotation_deg`` (90 = counter-clockwise = "left",
    Monado's rotate-left; 270 or -90 = clockwise = "right") whenever the framebuffer is portrait.
    """
    p = dict(presentation or {})
    deg = int(p.get("portrait_rotation_deg", 90)) % 360
    if deg not in (90, 270):
        raise ValueError(f"presentation.portrait_rotation_deg must be 90 or 270 (-90), got {deg}")
    portrait = "left" if deg == 90 else "right"
    return ("none" if p.get("orientation", "portrait") == "landscape" else "auto"), portrait


def resolve_rotation(rotation: str, fb_size: tuple[int, int], portrait_rotation: str = "left") -> str:
    if rotation not in ROTATIONS:
        raise ValueError(f"rotation must be one of {ROTATIONS}, got {rotation!r}")
    if rotation != "auto":
        return rotation
    w, h = fb_size
    return portrait_rotation if h > w else "none"


def rotate_image(img: np.ndarray, rotation: str) -> np.ndarray:
    """What the panel shows for a landscape image (rows top first): the reference the shader must match."""
    if rotation == "left":
        return np.rot90(img, 1)  # counter-clockwise: the right edge goes to the top
    if rotation == "right":
        return np.rot90(img, -1)
    if rotation == "none":
        return img
    raise ValueError(f"rotation must be none, left or right, got {rotation!r}")


def frame_point_on_screen(
    point: tuple[float, float], frame_size: tuple[int, int], fb_size: tuple[int, int], rotation: str
) -> tuple[float, float]:
    """Where a point of the landscape frame (x, y in pixels, top-left origin) lands in the framebuffer
    (x, y from its top-left), after the present pass's rotation and letterbox: the inverse of
    ``present.frag.glsl``'s mapping, for finding on the panel what the frame draws at a given spot."""
    if rotation not in _ROTATION_CODE:
        raise ValueError(f"rotation must be none, left or right, got {rotation!r}")
    tw, th = frame_size
    if tw <= 0 or th <= 0:
        raise ValueError(f"frame size must be positive, got {frame_size}")
    sx, sy = point[0] / tw, point[1] / th  # 0..1 in the frame
    if rotation == "left":  # the shader's st = (1 - uv.y, uv.x)
        u, v = sy, 1.0 - sx
    elif rotation == "right":  # st = (uv.y, 1 - uv.x)
        u, v = 1.0 - sy, sx
    else:
        u, v = sx, sy
    shown = (th, tw) if rotation in ("left", "right") else (tw, th)
    vx, vy, vw, vh = letterbox(fb_size, shown)
    return vx + u * vw, vy + v * vh


def letterbox(fb: tuple[int, int], image: tuple[int, int]) -> tuple[int, int, int, int]:
    """The largest rectangle of the image's aspect centred in the framebuffer (x, y from top-left, w, h)."""
    fw, fh = fb
    iw, ih = image
    if fw <= 0 or fh <= 0 or iw <= 0 or ih <= 0:
        return 0, 0, max(fw, 0), max(fh, 0)
    scale = min(fw / iw, fh / ih)
    w, h = max(1, round(iw * scale)), max(1, round(ih * scale))
    return (fw - w) // 2, (fh - h) // 2, w, h


# -------------------------------------------------------------------------------------------------------
# The presenter
# -------------------------------------------------------------------------------------------------------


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

    def as_record(self) -> dict[str, Any]:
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


def _shader(name: str) -> str:
    return resources.files("riftd.render").joinpath("shaders", name).read_text(encoding="utf-8")


def egl_context_current() -> bool:
    """True if this thread has a current EGL context (e.g. ``riftd.render.context.create_context``).

    libglvnd allows one client API per thread: a GLX make-current then fails with BadAccess, and Xlib's
    default error handler exits the process. The presenter refuses instead, with the reason.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("EGL") or "libEGL.so.1"
    try:
        egl = ctypes.CDLL(name)
    except OSError:
        return False
    fn = egl.eglGetCurrentContext
    fn.restype = ctypes.c_void_p
    return bool(fn())


def _glfw():
    try:
        import glfw
    except ImportError as exc:  # pragma: no cover - a dependency
        raise DisplayError(f"the presenter needs the glfw package ({exc})") from exc
    return glfw


class Presenter:
    """A glfw window whose GL context the raycaster renders into; ``present(texture, index)`` per frame.

    Use ``Presenter.open`` (or ``open_display`` for the ``--display`` semantics). ``ctx`` is the moderngl
    context to build the Raycaster on.
    """

    def __init__(
        self,
        window: Any,
        ctx: Any,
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
        import moderngl

        self._glfw = _glfw()
        self.window = window
        self.ctx = ctx
        self.monitor = monitor
        self.rotation_setting = rotation
        self.portrait_rotation = portrait_rotation
        self.refresh_hz = refresh_hz if refresh_hz and refresh_hz > 0 else DK2_REFRESH_HZ
        self.clock = clock
        self.vsync = vsync
        self.finish = finish
        self.row0_top = row0_top
        self.prog = ctx.program(
            vertex_shader="#version 430\n" + _shader("fullscreen.vert.glsl"),
            fragment_shader="#version 430\n" + _shader("present.frag.glsl"),
        )
        self.vao = ctx.vertex_array(self.prog, [])
        self._nearest = ctx.sampler(
            filter=(moderngl.NEAREST, moderngl.NEAREST), repeat_x=False, repeat_y=False
        )
        self._linear = ctx.sampler(filter=(moderngl.LINEAR, moderngl.LINEAR), repeat_x=False, repeat_y=False)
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
        glfw = _glfw()
        if rotation not in ROTATIONS or portrait_rotation not in ("left", "right"):
            raise ValueError(f"rotation {rotation!r} / portrait_rotation {portrait_rotation!r}")
        if egl_context_current():
            raise DisplayError(
                "a headless EGL context is current on this thread; open the presenter on a thread without "
                "one (the frame thread) and build the raycaster on presenter.ctx"
            )
        if init and not glfw.init():
            raise DisplayError("glfw could not initialise (no usable display server?)")
        glfw.default_window_hints()
        glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, 4)
        glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, 3)
        glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
        glfw.window_hint(glfw.OPENGL_FORWARD_COMPAT, True)
        glfw.window_hint(glfw.DOUBLEBUFFER, True)
        glfw.window_hint(glfw.SRGB_CAPABLE, False)  # the raycaster's bytes go to the panel as they are
        glfw.window_hint(glfw.VISIBLE, visible)
        refresh = 0.0
        try:
            if monitor is not None:
                mode = glfw.get_video_mode(monitor.handle)
                # "Windowed full screen": the monitor's current mode, so no mode switch happens.
                glfw.window_hint(glfw.RED_BITS, mode.bits.red)
                glfw.window_hint(glfw.GREEN_BITS, mode.bits.green)
                glfw.window_hint(glfw.BLUE_BITS, mode.bits.blue)
                glfw.window_hint(glfw.REFRESH_RATE, mode.refresh_rate)
                glfw.window_hint(glfw.AUTO_ICONIFY, False)  # stay up when focus moves to the desktop
                glfw.window_hint(glfw.DECORATED, False)
                refresh = float(mode.refresh_rate)
                window = glfw.create_window(mode.size.width, mode.size.height, title, monitor.handle, None)
            else:
                glfw.window_hint(glfw.RESIZABLE, True)
                window = glfw.create_window(int(size[0]), int(size[1]), title, None, None)
        except Exception as exc:
            window = None
            err: Exception | None = exc
        else:
            err = None
        if not window:
            if init:
                glfw.terminate()
            raise DisplayError(f"could not open a GL 4.3 core window ({err or 'glfw returned no window'})")
        glfw.make_context_current(window)
        glfw.swap_interval(1 if vsync else 0)
        try:
            import moderngl

            ctx = moderngl.create_context(require=430)
        except Exception as exc:
            glfw.destroy_window(window)
            if init:
                glfw.terminate()
            raise DisplayError(f"the window's GL context is below 4.3 or unusable ({exc})") from exc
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

    # -- per frame -------------------------------------------------------------------------------------
    @property
    def framebuffer_size(self) -> tuple[int, int]:
        w, h = self._glfw.get_framebuffer_size(self.window)
        return int(w), int(h)

    def current_rotation(self) -> str:
        return resolve_rotation(self.rotation_setting, self.framebuffer_size, self.portrait_rotation)

    def make_current(self) -> None:
        self._glfw.make_context_current(self.window)

    @property
    def should_close(self) -> bool:
        """The user closed the (mirror) window; presenting goes on until the daemon reacts."""
        return bool(self._glfw.window_should_close(self.window))

    def present(
        self, texture: Any, index: int, *, readback: bool = False, probe: bool = False
    ) -> tuple[PresentTiming, np.ndarray | None]:
        """Draw ``texture`` (landscape, moderngl.Texture) rotated into the window, FrameID ``index % 256``
        in the corner pixels, and swap. With ``readback`` also return the framebuffer as presented
        (uint8 [h, w, 3], rows top first; read before the swap, for tests). ``probe`` reads back only the
        top-left pixel (``PresentTiming.first_pixel``): what a headset's latency tester would see."""
        glfw = self._glfw
        t0 = self.clock()
        glfw.poll_events()
        fb = self.framebuffer_size
        rotation = resolve_rotation(self.rotation_setting, fb, self.portrait_rotation)
        tw, th = texture.size
        shown = (th, tw) if rotation in ("left", "right") else (tw, th)
        vp = letterbox(fb, shown)
        self.ctx.screen.use()
        self.ctx.viewport = (0, 0, fb[0], fb[1])
        texture.use(location=0)
        sampler = self._nearest if (vp[2], vp[3]) == shown else self._linear
        sampler.use(location=0)
        self.prog["frame"].value = 0
        self.prog["rotation"].value = _ROTATION_CODE[rotation]
        self.prog["viewport"].value = vp
        self.prog["fb_size"].value = fb
        self.prog["frame_id"].value = int(index) % 256
        self.prog["row0_top"].value = self.row0_top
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
        t1 = self.clock()
        glfw.swap_buffers(self.window)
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

    def next_vsync_estimate(self, now: float | None = None) -> float:
        """Host time of the next vsync, assuming presents land on vsyncs (for the pose's display time)."""
        now = self.clock() if now is None else now
        period = 1.0 / self.refresh_hz
        if self._last_present is None:
            return now + period
        n = max(1, math.ceil((now - self._last_present) / period))
        return self._last_present + n * period

    def stats(self) -> dict[str, Any]:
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
        for name in ("vao", "prog", "_nearest", "_linear"):
            obj = getattr(self, name, None)
            if obj is not None:
                try:
                    obj.release()
                except Exception:  # the context is gone already: nothing left to free
                    pass
                setattr(self, name, None)

    def close(self) -> None:
        if self.window is None:
            return
        glfw = self._glfw
        self.release_gl()
        glfw.destroy_window(self.window)
        self.window = None
        if self._owns_glfw:
            glfw.terminate()


def list_monitors() -> list[MonitorInfo]:
    """glfw's monitors with their current modes (glfw must be initialised)."""
    glfw = _glfw()
    out = []
    for h in glfw.get_monitors() or []:
        mode = glfw.get_video_mode(h)
        name = glfw.get_monitor_name(h)
        name = name.decode("utf-8", "replace") if isinstance(name, bytes) else str(name)
        out.append(MonitorInfo(name, mode.size.width, mode.size.height, float(mode.refresh_rate), h))
    return out


def probe_displays(
    env: Mapping[str, str] | None = None, edids: Iterable[EdidInfo] | None = None
) -> dict[str, Any]:
    """What ``--display auto`` would find, for ``riftd doctor``: the display server, the monitors and
    their modes, the Oculus EDIDs, and the DK2's monitor with the rule that found it (or why none)."""
    edids = list(read_drm_edids() if edids is None else edids)
    out: dict[str, Any] = {
        "display_server": display_server_available(env),
        "monitors": [],
        "oculus_edids": [
            e.__dict__ for e in edids if e.vendor == DK2_EDID_VENDOR or DK2_EDID_NAME.search(e.name)
        ],
        "dk2_monitor": None,
        "why": "",
    }
    if not out["display_server"]:
        out["why"] = "no display server ($DISPLAY / $WAYLAND_DISPLAY unset): riftd runs headless"
        return out
    glfw = _glfw()
    if not glfw.init():
        out["why"] = "glfw could not connect to the display server"
        return out
    try:
        monitors = list_monitors()
        out["monitors"] = [
            {"name": m.name, "width": m.width, "height": m.height, "refresh_hz": m.refresh_hz}
            for m in monitors
        ]
        monitor, why = find_dk2_monitor(monitors, edids)
        out["dk2_monitor"] = monitor.name if monitor else None
        out["why"] = why
    finally:
        glfw.terminate()
    return out


def _owning(p: Presenter) -> Presenter:
    p._owns_glfw = True  # open_display initialised glfw: closing the presenter terminates it
    return p


def open_display(
    spec: str,
    *,
    env: Mapping[str, str] | None = None,
    edids: Iterable[EdidInfo] | None = None,
    required: bool = False,
    **presenter_kwargs: Any,
) -> Presenter | None:
    """``--display auto|NAME|none|window``: a Presenter, or None to run headless (logged, with the reason).

    ``auto`` never fails: anything missing means headless. ``window`` and ``NAME`` were asked for, so
    anything missing raises DisplayError. ``required``: a window is needed (``auto`` without a DK2
    raises DisplayError saying why, and so does ``none``).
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
    glfw = _glfw()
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
        if spec == "window":
            p = _owning(Presenter.open(None, init=False, **presenter_kwargs))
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
        p = _owning(Presenter.open(monitor, init=False, **presenter_kwargs))
        p.found_by = why
        return p
    except DisplayError as exc:
        glfw.terminate()
        if soft:
            log.warning("display auto: %s: running headless", exc)
            return None
        raise
    except BaseException:
        glfw.terminate()
        raise
