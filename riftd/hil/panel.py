"""The panel ``riftd hil`` draws its latency frames on, and where the light probe's patch sits.

Every frame is black except a square *probe patch*, white when the runner says so (the latency
trigger), and the frame's FrameID in the green channel of the corner pixels, written by the presenter's
own present pass (``riftd.render.present``, docs/presentation.md), which the DK2's latency tester reads
back. Two panels take these frames, both ``HilPanel``s:

* the simulated bench's panel (``--headset sim``);
* ``WindowPanel``: a window on the DK2's monitor (``--display``, default ``auto``: the monitor found by
  ``find_dk2_monitor``; borderless fullscreen in the monitor's mode, rotated for the portrait panel per
  ``dk2.toml [presentation]``, vsync on). It returns the host time the swap completed, so the run's
  frame log holds when each frame really went out.

The patch (``PatchPlacement``) is placed in the landscape frame riftd renders (1920 x 1080, left eye
the left half, origin top-left): by default centred on the left lens' axis, where a photodiode held
against the middle of the left lens looks (docs/hil.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    from riftd.render.present import Presenter

#: Side of the square patch in panel pixels: ~10.5 mm on the DK2's panel (15267 px/m, dk2.toml), so a
#: photodiode centred on the lens by hand lies well inside it.
DEFAULT_PATCH_PX = 160
#: A patch read back from the framebuffer is lit above this mean level (0..255): half-way.
LIT_LEVEL = 127.5


class HilPanel(Protocol):
    """What the HIL presenter thread drives: one ``present`` per frame, paced at ``period_s``."""

    @property
    def period_s(self) -> float: ...

    def present(self, t: float, frame_id: int, white: bool) -> float:
        """Show frame ``frame_id`` (0..255) with the patch white or black; ``t``: the run's clock when
        the frame was started. Returns the run-clock time the frame was presented."""
        ...

    def close(self) -> None: ...


class PanelClosed(RuntimeError):
    """The window was closed by the user or the desktop while the run needed it."""


class PatchError(ValueError):
    """A probe patch that cannot be placed (bad spec, outside the frame): says which and why."""


@dataclass(frozen=True)
class PatchPlacement:
    """The probe patch in the landscape frame: centre (pixels from the top-left) and side length."""

    centre_px: tuple[float, float]
    size_px: int
    frame_size: tuple[int, int]
    spec: str  # as given (``--probe-patch``)
    scan_s: float  # vsync to the moment scan-out lights the patch's centre (dk2.toml [panel])

    @property
    def eye(self) -> str:
        return "left" if self.centre_px[0] < self.frame_size[0] / 2 else "right"

    def rect(self) -> tuple[int, int, int, int]:
        """(x0, y0, x1, y1), x1/y1 exclusive, in frame pixels."""
        half = self.size_px / 2
        x0, y0 = round(self.centre_px[0] - half), round(self.centre_px[1] - half)
        return x0, y0, x0 + self.size_px, y0 + self.size_px

    def frames(self) -> tuple[np.ndarray, np.ndarray]:
        """The two frame images (uint8 [h, w, 3], rows top first): all black, and black with the patch."""
        w, h = self.frame_size
        dark = np.zeros((h, w, 3), np.uint8)
        lit = dark.copy()
        x0, y0, x1, y1 = self.rect()
        lit[y0:y1, x0:x1] = 255
        return dark, lit

    def as_dict(self) -> dict[str, object]:
        return {
            "spec": self.spec,
            "eye": self.eye,
            "centre_px": [round(self.centre_px[0], 1), round(self.centre_px[1], 1)],
            "size_px": self.size_px,
            "frame_size": list(self.frame_size),
            "rect_px": list(self.rect()),
            "scan_to_patch_ms": round(self.scan_s * 1e3, 3),
        }


def place_patch(
    spec: str = "left", size_px: int = DEFAULT_PATCH_PX, hmd_config: str | Path | None = None
) -> PatchPlacement:
    """``--probe-patch``: ``left`` / ``right`` (centred on that lens' axis), ``px:X,Y`` (centre in frame
    pixels) or ``frac:X,Y`` (centre as fractions of the frame's width and height). PatchError if the
    spec is malformed or the patch would not lie wholly inside the frame."""
    from riftd.latency import ScanTiming
    from riftd.render.hmd_config import HmdConfigError
    from riftd.render.optics import Hmd

    try:
        hmd = Hmd.load(hmd_config)
        timing = ScanTiming.from_hmd_config(hmd_config)
    except (HmdConfigError, OSError, ValueError) as exc:
        raise PatchError(f"probe patch: the HMD config is unusable: {exc}") from None
    w, h = hmd.resolution
    text = spec.strip().lower()
    if not (isinstance(size_px, int) and 2 <= size_px <= min(w, h)):
        raise PatchError(
            f"probe patch size must be a whole number of pixels in [2, {min(w, h)}], got {size_px}"
        )
    if text in ("left", "right"):
        centre = hmd.lens_centre_px(text)
    elif text.startswith(("px:", "frac:")):
        kind, _, rest = text.partition(":")
        parts = rest.split(",")
        try:
            x, y = (float(v) for v in parts) if len(parts) == 2 else (math.nan, math.nan)
        except ValueError:
            x = y = math.nan
        if not (math.isfinite(x) and math.isfinite(y)):
            raise PatchError(f"--probe-patch {spec!r}: expected {kind}:X,Y with two numbers")
        centre = (x * w, y * h) if kind == "frac" else (x, y)
    else:
        raise PatchError(f"--probe-patch {spec!r}: expected left, right, px:X,Y or frac:X,Y")
    placed = PatchPlacement(
        (float(centre[0]), float(centre[1])), size_px, (w, h), spec, float(timing.column_time_s(centre[0], w))
    )
    x0, y0, x1, y1 = placed.rect()
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        raise PatchError(
            f"--probe-patch {spec!r}: a {size_px} px patch at ({centre[0]:.0f}, {centre[1]:.0f}) does not fit "
            f"in the {w} x {h} frame"
        )
    return placed


@dataclass(frozen=True)
class PresentedPatch:
    """A frame as it went out, read back from the framebuffer before the swap (``WindowPanel.listeners``)."""

    frame_id: int  # asked for
    green: int  # the top-left pixel's green as drawn: the FrameID the latency tester would read
    patch_level: float  # mean of the patch's inner half as drawn, 0..255
    white: bool  # asked for
    t_present: float  # swap done, run clock

    @property
    def lit(self) -> bool:
        return self.patch_level > LIT_LEVEL


class WindowPanel:
    """A ``HilPanel`` in a presenter window. Open, present and close it on one thread (glfw's rule).

    ``listeners``: ``fn(PresentedPatch)`` after each swap; with any, the framebuffer is read back before
    each swap (to see what really went out, for simulated devices in tests). Without, only the top-left
    pixel is (a 1-pixel read, as the daemon's presenter does), recorded as ``last_green``.
    """

    def __init__(self, presenter: Presenter, placement: PatchPlacement):
        self.presenter = presenter
        self.placement = placement
        self.listeners: list[Callable[[PresentedPatch], None]] = []
        w, h = placement.frame_size
        dark, lit = placement.frames()
        self._dark = presenter.ctx.texture((w, h), 3, dark.tobytes())
        self._lit = presenter.ctx.texture((w, h), 3, lit.tobytes())
        self.last_green: int | None = None
        self.presented = 0
        self.green_mismatches = 0  # frames whose corner pixel did not carry their FrameID (counted)

    @classmethod
    def open(
        cls,
        display: str,
        placement: PatchPlacement,
        *,
        clock: Callable[[], float],
        hmd_config: str | Path | None = None,
        window_size: tuple[int, int] = (270, 480),
    ) -> WindowPanel:
        """The window per ``--display`` (``auto``, a monitor NAME, or ``window`` for a desktop window of
        ``window_size``); DisplayError saying why when there is no display server or no DK2 monitor."""
        from riftd.render.hmd_config import load_hmd_config
        from riftd.render.present import open_display
        from riftd.render.screen_layout import rotation_from_config

        rotation, portrait = rotation_from_config(
            load_hmd_config(hmd_config, partial=True).get("presentation")
        )
        kwargs: dict[str, Any] = {"rotation": rotation, "portrait_rotation": portrait, "clock": clock}
        if display == "window":
            kwargs["size"] = window_size
        presenter = open_display(display, required=True, title="riftd hil", **kwargs)
        assert presenter is not None  # required=True raises instead
        try:
            return cls(presenter, placement)
        except BaseException:
            presenter.close()
            raise

    @property
    def period_s(self) -> float:
        return 1.0 / float(self.presenter.refresh_hz)

    def present(self, t: float, frame_id: int, white: bool) -> float:
        """Draw the frame and swap; ``t`` is not used (the present time is measured after the swap).
        PanelClosed once the window was closed (the run cannot measure latency any more)."""
        if self.presenter.should_close:
            raise PanelClosed("the presenter window was closed")
        watch = bool(self.listeners)
        timing, image = self.presenter.present(
            self._lit if white else self._dark, int(frame_id) & 0xFF, readback=watch, probe=not watch
        )
        if image is not None:
            green = int(image[0, 0, 1])
            level = self.patch_level(image, timing.rotation)
        else:
            green = int(timing.first_pixel[1]) if timing.first_pixel else -1
            level = math.nan
        self.last_green = green
        self.presented += 1
        if green != int(frame_id) & 0xFF:
            self.green_mismatches += 1
        shown = PresentedPatch(int(frame_id) & 0xFF, green, level, bool(white), float(timing.t_present))
        for fn in self.listeners:
            fn(shown)
        return shown.t_present

    def patch_on_screen(self, fb_size: tuple[int, int], rotation: str) -> tuple[int, int, int, int]:
        """The patch's inner half in framebuffer pixels (x0, y0, x1, y1 from the top-left, exclusive):
        clear of the blur at its edges when the frame is scaled into a smaller window."""
        from riftd.render.screen_layout import frame_point_on_screen

        x0, y0, x1, y1 = self.placement.rect()
        q = self.placement.size_px / 4
        a = frame_point_on_screen((x0 + q, y0 + q), self.placement.frame_size, fb_size, rotation)
        b = frame_point_on_screen((x1 - q, y1 - q), self.placement.frame_size, fb_size, rotation)
        lo = (math.floor(min(a[0], b[0])), math.floor(min(a[1], b[1])))
        hi = (math.ceil(max(a[0], b[0])), math.ceil(max(a[1], b[1])))
        return lo[0], lo[1], max(hi[0], lo[0] + 1), max(hi[1], lo[1] + 1)

    def patch_level(self, image: np.ndarray, rotation: str) -> float:
        """Mean level (0..255) of the patch's inner half in a read-back framebuffer (rows top first)."""
        h, w = image.shape[:2]
        x0, y0, x1, y1 = self.patch_on_screen((w, h), rotation)
        region = image[max(y0, 0) : min(y1, h), max(x0, 0) : min(x1, w)]
        return float(region.mean()) if region.size else math.nan

    def stats(self) -> dict[str, Any]:
        stats: dict[str, Any] = self.presenter.stats()
        return stats | {
            "patch": self.placement.as_dict(),
            "green_mismatches": self.green_mismatches,
        }

    def close(self) -> None:
        for tex in (self._dark, self._lit):
            try:
                tex.release()
            except Exception:  # the context is gone already: nothing left to free
                pass
        self.presenter.close()
