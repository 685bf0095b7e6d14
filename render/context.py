"""Headless OpenGL 4.3+ contexts for compute shaders (EGL; Mesa llvmpipe works, so does a GPU)."""

from __future__ import annotations

from typing import Any

import moderngl

REQUIRED_GL = 430

_EGL_HELP = (
    "could not create a headless OpenGL {req} context through EGL ({err}). "
    "riftd renders with GL compute shaders; on Debian/Ubuntu install the packages libegl1 and "
    "libgl1-mesa-dri (Mesa's llvmpipe runs them on the CPU), or a GPU driver with EGL."
)


class GLUnavailable(RuntimeError):
    """No usable OpenGL context: the message names the packages to install."""


def create_context(backend: str = "egl") -> moderngl.Context:
    """A standalone context with compute shaders, or GLUnavailable with a message saying what to install."""
    try:
        # moderngl's stub types **settings as dicts; the backend name is a plain keyword string.
        settings: dict[str, Any] = {"backend": backend}
        ctx = moderngl.create_standalone_context(require=REQUIRED_GL, **settings)
    except Exception as exc:  # moderngl/glcontext raise plain Exceptions with loader messages
        raise GLUnavailable(
            _EGL_HELP.format(req=f"{REQUIRED_GL // 100}.{REQUIRED_GL % 100 // 10}", err=exc)
        ) from exc
    if ctx.version_code < REQUIRED_GL:
        version = ctx.info.get("GL_VERSION", ctx.version_code)
        ctx.release()
        raise GLUnavailable(_EGL_HELP.format(req="4.3", err=f"got GL {version}"))
    return ctx


def describe(ctx: moderngl.Context) -> dict[str, str]:
    info = ctx.info
    return {k: str(info.get(k, "")) for k in ("GL_VENDOR", "GL_RENDERER", "GL_VERSION")}
