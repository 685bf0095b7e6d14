"""The HMD description file (configs/hmd/dk2.toml): its schema and the one reader that checks it.

Every leaf of ``SCHEMA`` is a predicate whose docstring is the expectation an error message quotes
(``file:line: key: must be <doc>, got <value>``, riftd.core.tomlschema).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeGuard

from riftd.core.tomlschema import Check, TomlError, check_tables, read_toml, satisfies

MODEL_IDS = {"sdk": 0, "power": 1, "panotools": 2}
SPLINE_VARIANTS = {"0.4.4": 0, "0.5": 1}

#: A leaf of the schema: true when the value is acceptable; its docstring says what is.
Predicate = Callable[[object], bool]
#: The validated file: tables of TOML values, as the schema lays them out.
HmdConfig = dict[str, Any]


class HmdConfigError(TomlError):
    """A broken HMD config: ``file:line: key: reason`` (:class:`riftd.core.tomlschema.TomlError`)."""


def _is_number(v: object) -> TypeGuard[int | float]:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _spec(doc: str, fn: Predicate) -> Predicate:
    """Attach the human-readable expectation used in error messages."""
    fn.__doc__ = doc
    return fn


def _num_list(n: int) -> Predicate:
    def check(v: object) -> bool:
        return isinstance(v, list) and len(v) == n and all(_is_number(x) for x in v)

    return _spec(f"a list of {n} numbers", check)


def _is(kind: type | tuple[type, ...], what: str) -> Predicate:
    return _spec(what, lambda v: isinstance(v, kind) and not isinstance(v, bool))


def _one_of(*names: object) -> Predicate:
    return _spec("one of " + ", ".join(repr(n) for n in names), lambda v: v in names)


def _numbers(v: object) -> list[int | float]:
    """The numbers of a list (for comparisons between the entries of one _num_list has checked)."""
    return [x for x in v if _is_number(x)] if isinstance(v, list) else []


def _positive(v: object) -> bool:
    """a positive number"""
    return _is_number(v) and v > 0


def _chroma_spec(v: object) -> bool:
    """ "relief" or a list of 3 positive numbers (constant R, G, B scales)"""
    return v == "relief" or (_num_list(3)(v) and all(x > 0 for x in _numbers(v)))


def _ca_table(v: object) -> bool:
    """a list of 2 lists of 4 numbers"""
    return isinstance(v, list) and len(v) == 2 and all(_num_list(4)(row) for row in v)


def _in_range(lo: float, hi: float, lo_open: bool, hi_open: bool) -> Predicate:
    def check(v: object) -> bool:
        if not _is_number(v):
            return False
        return (lo < v if lo_open else lo <= v) and (v < hi if hi_open else v <= hi)

    return check


def _positive_ints(v: object) -> bool:
    return _num_list(2)(v) and isinstance(v, list) and all(isinstance(x, int) and x > 0 for x in v)


_NUMBER = _is((int, float), "a number")
_STRING = _is(str, "a string")

SCHEMA: dict[str, Any] = {
    "name": _STRING,
    "panel": {
        "resolution_px": _spec("a list of 2 positive integers", _positive_ints),
        "size_m": _spec("a list of 2 positive numbers", lambda v: _num_list(2)(v) and min(_numbers(v)) > 0),
        "lens_centre_from_top_m": _positive,
        "refresh_hz": _spec("a finite number > 0", _in_range(0, math.inf, True, True)),
        "persistence": _spec("a number in (0, 1]", _in_range(0, 1, True, False)),
        "vsync_to_first_scanline_s": _spec("a finite number >= 0", _in_range(0, math.inf, False, True)),
        "first_to_last_scanline_s": _spec("a finite number >= 0", _in_range(0, math.inf, False, True)),
        "scan_direction": _one_of("right_to_left", "left_to_right"),
        "pentile_offset_px": _num_list(2),
    },
    "presentation": {
        "native_resolution_px": _num_list(2),
        "orientation": _one_of("landscape", "portrait"),
        "orientations": _spec(
            "a list of 'landscape'/'portrait'",
            lambda v: isinstance(v, list) and all(x in ("landscape", "portrait") for x in v),
        ),
        "portrait_rotation_deg": _one_of(90, -90, 270),
    },
    "lens": {
        "separation_m": _positive,
        "diameter_m": _positive,
        "surface_to_midplate_m": _positive,
        "meters_per_tan_angle_at_centre": _positive,
        "model": _one_of(*MODEL_IDS),
    },
    "eye": {"relief_m": _positive, "ipd_m": _positive},
    "chroma": {
        "eye_relief_m": _spec(
            "a list of 2 increasing numbers", lambda v: _num_list(2)(v) and _numbers(v)[1] > _numbers(v)[0]
        ),
        "ca": _ca_table,
        "out_of_range": _one_of("clamp", "extrapolate"),
    },
    "model": {
        "sdk": {
            "spline": _one_of(*SPLINE_VARIANTS),
            "k": _spec("a list of 11 positive numbers", lambda v: _num_list(11)(v) and min(_numbers(v)) > 0),
            "max_r": _positive,
            "chroma": _chroma_spec,
        },
        "power": {
            "p": _positive,
            "centre": _one_of("viewport", "lens"),
            "r_ref": _positive,
            "tan_ref": _positive,
            "chroma": _chroma_spec,
        },
        "panotools": {
            "abcd": _num_list(4),
            "warp_scale_m": _positive,
            "meters_per_tan_angle": _positive,
            "chroma": _chroma_spec,
        },
    },
    "sampling": {
        "adaptive_radii_deg": _spec(
            "a list of 2 ascending angles >= 0",
            lambda v: _num_list(2)(v) and 0 <= _numbers(v)[0] <= _numbers(v)[1],
        ),
        "fovea_deg": _spec("a number >= 0", _in_range(0, math.inf, False, False)),
        "falloff_deg": _positive,
        "matched_quality": _positive,
        "mar0_arcmin": _positive,
        "mar_e2_deg": _positive,
    },
}


def _leaf(fn: Predicate) -> Check:
    return satisfies(fn, fn.__doc__ or "a valid value")


def load_hmd_config(path: str | Path | None = None, *, partial: bool = False) -> HmdConfig:
    """The one reader of the HMD description (default: the bundled configs/hmd/dk2.toml), validated
    against ``SCHEMA``. ``partial``: keys may be missing (a file holding only the sections a caller
    reads, e.g. ``[panel]`` for the scan timing); what is there is still checked."""
    path = Path(path) if path is not None else default_config_path()
    data, text = read_toml(path, HmdConfigError)
    check_tables(
        data,
        SCHEMA,
        source=str(path),
        text=text,
        error=HmdConfigError,
        leaf=_leaf,
        required=not partial,
    )
    return data


def default_config_path() -> Path:
    """The bundled configs/hmd/dk2.toml.

    configs/ sits next to render/ both in the source tree and installed (riftd/configs beside riftd/render),
    so a path relative to this file works in both; importlib.resources cannot resolve the data-only
    riftd.configs namespace under an editable install.
    """
    return Path(__file__).resolve().parents[1] / "configs" / "hmd" / "dk2.toml"
