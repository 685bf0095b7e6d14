"""Assembles GLSL from render/shaders/*.glsl for one scene and one set of options.

The only source text made in Python is the ``#version`` line and ``#define NAME VALUE`` lines.
``#include "file.glsl"`` is resolved here, and ``#ifdef`` / ``#ifndef`` / ``#else`` / ``#endif`` on
names are evaluated here too, so code for a feature the scene does not use (boxes, shadows, mirrors...)
is not in the generated source at all; ``#if`` expressions are left to the GLSL compiler.
"""

from __future__ import annotations

import re
from functools import cache
from importlib import resources

GLSL_VERSION = "#version 430"

_include = re.compile(r'^\s*#\s*include\s+"([^"]+)"\s*$')
_ifdef = re.compile(r"^\s*#\s*(ifdef|ifndef)\s+(\w+)\s*$")
_if = re.compile(r"^\s*#\s*if\b")
_else = re.compile(r"^\s*#\s*else\b")
_endif = re.compile(r"^\s*#\s*endif\b")
_define = re.compile(r"^\s*#\s*define\s+(\w+)")


class ShaderSourceError(RuntimeError):
    """A malformed shader file (missing include, unbalanced #ifdef): a bug in riftd, not user input."""


@cache
def shader_text(name: str) -> str:
    try:
        return resources.files("riftd.render").joinpath("shaders", name).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ShaderSourceError(f"no shader file render/shaders/{name}") from None


def _expand(name: str, defines: dict[str, object], out: list[str], stack: tuple[str, ...]) -> None:
    if name in stack:
        raise ShaderSourceError(f"include cycle: {' -> '.join((*stack, name))}")
    # Each entry: (evaluated_here, active). GLSL-evaluated #if blocks are passed through.
    conds: list[tuple[bool, bool]] = []

    def active() -> bool:
        return all(a for here, a in conds if here)

    for line in shader_text(name).splitlines():
        m = _ifdef.match(line)
        if m:
            on = (m.group(2) in defines) == (m.group(1) == "ifdef")
            conds.append((True, on))
            continue
        if _if.match(line):
            conds.append((False, True))
            if active():
                out.append(line)
            continue
        if _else.match(line):
            if not conds:
                raise ShaderSourceError(f"{name}: #else without #if")
            here, on = conds[-1]
            if here:
                conds[-1] = (True, not on)
            elif active():
                out.append(line)
            continue
        if _endif.match(line):
            if not conds:
                raise ShaderSourceError(f"{name}: #endif without #if")
            here, _ = conds.pop()
            if not here and active():
                out.append(line)
            continue
        if not active():
            continue
        m = _define.match(line)
        if m:
            defines[m.group(1)] = None  # later #ifdef tests in this source see it
        m = _include.match(line)
        if m:
            _expand(m.group(1), defines, out, (*stack, name))
        else:
            out.append(line)
    if conds:
        raise ShaderSourceError(f"{name}: unterminated #ifdef/#if")


def assemble(kernel: str, defines: dict[str, object]) -> str:
    """The complete source of ``kernel`` (a file in render/shaders) with ``defines`` applied."""
    head = [GLSL_VERSION]
    for key, value in sorted(defines.items()):
        if not re.fullmatch(r"[A-Z_][A-Z0-9_]*", key):
            raise ShaderSourceError(f"bad define name {key!r}")
        head.append(f"#define {key} {value}" if value is not None and value != "" else f"#define {key}")
    body: list[str] = []
    _expand(kernel, dict(defines), body, ())
    return "\n".join(head + body) + "\n"
