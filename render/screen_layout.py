"""Where the landscape frame lands on the panel: the rotation for a portrait framebuffer, the letterbox
in a window of another aspect, and the inverse of both for finding a frame point on screen.

riftd renders one landscape 1920 x 1080 frame (texel row 0 = top); the DK2's panel is portrait, so the
present pass rotates it (shaders/present.frag.glsl); ``rotate_image`` is the reference it must match.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

ScalarT = TypeVar("ScalarT", bound=np.generic)

ROTATIONS = ("auto", "none", "left", "right")
ROTATION_CODE = {"none": 0, "left": 1, "right": 2}  # present.frag.glsl's `rotation` uniform


def rotation_from_config(presentation: Mapping[str, object] | None) -> tuple[str, str]:
    """(rotation, portrait_rotation) from dk2.toml ``[presentation]``.

    ``orientation = "landscape"``: the OS shows the frame as is (the user rotated the output), "none".
    ``"portrait"``: "auto", rotating by ``portrait_rotation_deg`` (90 = counter-clockwise = "left",
    Monado's rotate-left; 270 or -90 = clockwise = "right") whenever the framebuffer is portrait.
    """
    p = dict(presentation or {})
    raw = p.get("portrait_rotation_deg", 90)
    if not isinstance(raw, int | float | str):
        raise ValueError(f"presentation.portrait_rotation_deg must be 90 or 270 (-90), got {raw!r}")
    deg = int(raw) % 360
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


def rotate_image(img: NDArray[ScalarT], rotation: str) -> NDArray[ScalarT]:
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
    if rotation not in ROTATION_CODE:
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
