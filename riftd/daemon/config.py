"""riftd configuration: one schema, one validator, for files at start and `config.set` at runtime.

Layers, lowest first: the bundled defaults (configs/riftd.toml), then the user file
($XDG_CONFIG_HOME/riftd/riftd.toml) or the file given with ``--config`` (which replaces the user
file), then CLI flags. Every layer goes through ``validate``: unknown keys, wrong types and values out
of range are refused with the file, the line (when found) and the key, so a typo never silently
falls back to a default (the failure reported in OSVR-Core issue #563).

The bundled defaults hold every key and its value; this module holds only types and bounds.
"""

from __future__ import annotations

import copy
import errno
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, overload

from riftd.core import paths
from riftd.core.errors import ConfigError
from riftd.core.tomlschema import check_tables, parse_toml

__all__ = ["Config", "from_dotted", "load_file", "validate"]


def _config_error(source: str | None, line: int, key: str, reason: str) -> ConfigError:
    return ConfigError(key, reason, source, line)


@dataclass(frozen=True)
class Key:
    """Type and bounds of one key. ``check`` returns the normalised value or raises ValueError."""

    check: Callable[[Any], Any]
    runtime: bool = False  # may be changed by `config.set` while running


def _type_name(v: Any) -> str:
    return type(v).__name__


def choice(*options: str) -> Callable[[Any], str]:
    def check(v: Any) -> str:
        if not isinstance(v, str):
            raise ValueError(f"expected a string, one of {list(options)}, got {_type_name(v)} {v!r}")
        if v not in options:
            raise ValueError(f"{v!r} is not one of {list(options)}")
        return v

    return check


def number(lo: float, hi: float, integer: bool = False) -> Callable[[Any], float | int]:
    def check(v: Any) -> float | int:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ValueError(f"expected a {'integer' if integer else 'number'}, got {_type_name(v)} {v!r}")
        if integer and not isinstance(v, int):
            raise ValueError(f"expected an integer, got {v!r}")
        if isinstance(v, int) and abs(v) > 2**64:  # no setting is that large; float(v) could overflow
            raise ValueError(f"a {len(str(abs(v)))}-digit number is out of range [{lo}, {hi}]")
        if not math.isfinite(v) or not lo <= v <= hi:
            raise ValueError(f"{v!r} is out of range [{lo}, {hi}]")
        return int(v) if integer else float(v)

    return check


def boolean(v: Any) -> bool:
    if not isinstance(v, bool):
        raise ValueError(f"expected true or false, got {_type_name(v)} {v!r}")
    return v


#: The longest string value (PATH_MAX on Linux): names and paths, never bulk data.
MAX_STRING = 4096
#: A config file larger than this is refused before it is parsed (the shipped one is a few KiB).
CONFIG_MAX_BYTES = 1 << 20


def string(v: Any) -> str:
    if not isinstance(v, str):
        raise ValueError(f"expected a string, got {_type_name(v)} {v!r}")
    if len(v) > MAX_STRING:
        raise ValueError(f"a string of {len(v)} characters, over the limit of {MAX_STRING}")
    return v


def fps(v: Any) -> int | str:
    """Target frame rate: 1 .. 1000 Hz, or "max" (as fast as the renderer goes)."""
    if v == "max":
        return "max"
    if isinstance(v, str):
        raise ValueError(f'expected a frame rate in Hz or "max", got {v!r}')
    return int(number(1, 1000, integer=True)(v))


def budget(v: Any) -> str | float:
    """Frame-time budget in ms, or "display": the display period of the target rate (13.3 ms at 75 Hz)."""
    if v == "display":
        return "display"
    if isinstance(v, str):
        raise ValueError(f'expected a budget in ms or "display", got {v!r}')
    return number(1.0, 10_000.0)(v)


def lp_threads(v: Any) -> str | int:
    """llvmpipe rasteriser threads: "auto" (one core left to tracking and the API) or a count."""
    if v == "auto":
        return "auto"
    if isinstance(v, str):
        raise ValueError(f'expected a thread count or "auto", got {v!r}')
    return int(number(0, 64, integer=True)(v))


HMD = "hmd"  # "take this from the HMD description" (configs/hmd/dk2.toml), so no constant is copied here


def or_hmd(check: Callable[[Any], Any]) -> Callable[[Any], Any]:
    def wrapped(v: Any) -> Any:
        if v == HMD:
            return HMD
        try:
            return check(v)
        except ValueError as exc:
            raise ValueError(f'{exc} (or "hmd" for the HMD description\'s value)') from None

    return wrapped


def tiers(v: Any) -> list[float]:
    """Adaptive ring radii in degrees of eccentricity: [inner, outer], ascending, within (0, 90)."""
    if not isinstance(v, list) or len(v) != 2:
        raise ValueError(f"expected [inner_deg, outer_deg], got {v!r}")
    out = [number(0.0, 90.0)(x) for x in v]
    if not 0 < out[0] <= out[1]:
        raise ValueError(f"ring radii must be positive and ascending, got {out}")
    return out


def gaze(v: Any) -> list[float]:
    """[] for the lens axis, or [x_deg, y_deg]: the gaze direction in each eye (within +-60 deg)."""
    if not isinstance(v, list) or len(v) not in (0, 2):
        raise ValueError(f"expected [] or [x_deg, y_deg], got {v!r}")
    return [number(-60.0, 60.0)(x) for x in v]


def accel_range_g(v: Any) -> int:
    """The MPU-6500's accelerometer full scales (docs/dk2-protocol.md §3.4)."""
    if isinstance(v, bool) or not isinstance(v, int) or v not in (2, 4, 8, 16):
        raise ValueError(f"expected 2, 4, 8 or 16 (g), got {_type_name(v)} {v!r}")
    return v


#: The most a config may raise the scene bounds to ([render] mesh_max_triangles, mesh_max_mib): at
#: about 1 KiB a triangle at the peak of a load and BVH build (riftd.render.mesh_data.MeshLimits),
#: 50 M triangles is about 50 GiB, and 16 GiB of mesh files is more than such a scene holds.
MESH_MAX_TRIANGLES = 50_000_000
MESH_MAX_MIB = 16 * 1024

SCHEMA: dict[str, dict[str, Key]] = {
    "tracking": {
        "mode": Key(choice("6d", "9d")),
        "prediction": Key(choice("constant_velocity", "constant_acceleration", "off"), runtime=True),
        "speed_scaled": Key(boolean, runtime=True),
        "display_delay_s": Key(number(0.0, 0.1), runtime=True),
        "history_s": Key(number(0.1, 60.0)),
    },
    "render": {
        "enabled": Key(boolean),
        "scene": Key(string, runtime=True),
        "mode": Key(choice("full", "adaptive", "foveated", "matched", "conventional"), runtime=True),
        "chroma": Key(choice("off", "rgb", "resample"), runtime=True),
        "temporal": Key(choice("off", "accumulate"), runtime=True),
        "fov": Key(choice("panel", "sdk"), runtime=True),
        "density": Key(number(0.1, 3.0), runtime=True),
        "model": Key(or_hmd(choice("sdk", "power", "panotools")), runtime=True),
        "tiers": Key(or_hmd(tiers), runtime=True),
        "fovea_deg": Key(or_hmd(number(0.0, 90.0)), runtime=True),
        "falloff_deg": Key(or_hmd(number(0.1, 90.0)), runtime=True),
        "gaze": Key(gaze, runtime=True),
        "fps": Key(fps, runtime=True),
        "ipd_m": Key(number(0.04, 0.09), runtime=True),
        "snapshot_dir": Key(string),
        "watchdog_budgets": Key(number(1.0, 100_000.0)),
        "hang_s": Key(number(0.5, 3600.0)),
        "ring_frames": Key(number(1, 100_000, integer=True)),
        "governor": Key(boolean, runtime=True),
        "budget_ms": Key(budget, runtime=True),
        "floor_density": Key(number(0.01, 1.0), runtime=True),
        "floor_scale": Key(number(1, 2, integer=True), runtime=True),
        "floor_chroma": Key(choice("off", "resample", "rgb"), runtime=True),
        "nice": Key(number(0, 19, integer=True)),
        "sched": Key(choice("auto", "batch", "idle", "other")),
        "lp_threads": Key(lp_threads),
        # start only: the operator's bound on what a scene may cost the daemon's memory (a socket
        # client may not raise it), and the scene check's address space is sized from it
        "mesh_max_triangles": Key(number(1, MESH_MAX_TRIANGLES, integer=True)),
        "mesh_max_mib": Key(number(1, MESH_MAX_MIB, integer=True)),
    },
    "server": {
        "socket": Key(string),
        "max_clients": Key(number(32, 4096, integer=True)),
        "max_line_bytes": Key(number(1024, 16 * 1024 * 1024, integer=True)),
        "status_rate_hz": Key(number(0.01, 1000.0)),
        "max_batch": Key(number(1, 4096, integer=True)),
        "max_reply_bytes": Key(number(64 * 1024, 256 * 1024 * 1024, integer=True)),
        "connect_rate_hz": Key(number(1.0, 100_000.0)),
        "insecure_socket_dir": Key(boolean),
        "thread_priority": Key(choice("auto", "off")),
    },
    "display": {
        "output": Key(string),
    },
    "hmd": {
        "accel_range_g": Key(accel_range_g),
    },
}


def validate(
    data: Mapping[str, Any], source: str | None = None, text: str | None = None, runtime: bool = False
) -> dict[str, dict[str, Any]]:
    """Check a (partial) nested config against SCHEMA; return it normalised. Raises ConfigError.

    ``runtime`` refuses keys that only take effect at start (the `config.set` path).
    """

    def refuse(name: str, spec: Any) -> str | None:
        if runtime and isinstance(spec, Key) and not spec.runtime:
            return "can only be set at start (config file or CLI flag), not at runtime"
        return None

    return check_tables(
        data,
        SCHEMA,
        source=source,
        text=text,
        error=_config_error,
        leaf=lambda spec: spec.check,
        refuse=refuse,
    )


def from_dotted(params: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """``{"render.mode": "full"}`` or ``{"render": {"mode": "full"}}`` -> nested form (both accepted)."""
    nested: dict[str, Any] = {}
    for k, v in params.items():
        if "." in k:
            section, _, key = k.partition(".")
            nested.setdefault(section, {})
            if not isinstance(nested[section], dict):
                raise ConfigError(k, "mixes a dotted key with a non-table value for its section")
            nested[section][key] = v
        elif isinstance(v, Mapping):
            nested.setdefault(k, {})
            nested[k].update(v)
        else:
            raise ConfigError(k, 'expected "section.key" or a section table')
    return nested


def load_file(path: Path) -> dict[str, dict[str, Any]]:
    """Read and validate one TOML file; TOML syntax errors name the file and line too. The file is
    read under the safe-file rule (a regular file of at most CONFIG_MAX_BYTES, never a FIFO or device)."""
    try:
        raw = paths.read_regular_file(path, CONFIG_MAX_BYTES, "config file")
    except paths.UnsafePathError as exc:
        if exc.errno == errno.ENOENT:
            raise _config_error(str(path), 0, "", "cannot read: no such file") from None
        raise _config_error(str(path), 0, "", str(exc.strerror)) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _config_error(str(path), 0, "", f"cannot read: not UTF-8 (byte {exc.start})") from None
    data = parse_toml(text, str(path), _config_error)
    return validate(data, source=str(path), text=text)


#: The value type of each key, as its validator in SCHEMA returns it (a test holds the two together):
#: ``config["render.mode"]`` is a str to the type checker, ``config["render.fps"]`` an int or "max".
StrKey = Literal[
    "tracking.mode",
    "tracking.prediction",
    "render.scene",
    "render.mode",
    "render.chroma",
    "render.temporal",
    "render.fov",
    "render.model",
    "render.snapshot_dir",
    "render.floor_chroma",
    "render.sched",
    "server.socket",
    "server.thread_priority",
    "display.output",
]
BoolKey = Literal["tracking.speed_scaled", "render.enabled", "render.governor", "server.insecure_socket_dir"]
FloatKey = Literal[
    "tracking.display_delay_s",
    "tracking.history_s",
    "render.density",
    "render.ipd_m",
    "render.watchdog_budgets",
    "render.hang_s",
    "render.floor_density",
    "server.status_rate_hz",
    "server.connect_rate_hz",
]
IntKey = Literal[
    "render.ring_frames",
    "render.floor_scale",
    "render.nice",
    "render.mesh_max_triangles",
    "render.mesh_max_mib",
    "server.max_clients",
    "server.max_line_bytes",
    "server.max_batch",
    "server.max_reply_bytes",
    "hmd.accel_range_g",
]
HmdNumberKey = Literal["render.fovea_deg", "render.falloff_deg"]  # a number, or "hmd"
BudgetKey = Literal["render.budget_ms"]  # ms, or "display"
FpsKey = Literal["render.fps"]  # Hz, or "max"
ThreadsKey = Literal["render.lp_threads"]  # a count, or "auto"
GazeKey = Literal["render.gaze"]  # [] or [x_deg, y_deg]
TiersKey = Literal["render.tiers"]  # [inner_deg, outer_deg], or "hmd"


class Config:
    """The effective configuration: defaults with the layers merged in. Thread-safe to read: every
    change builds a new nested dict and swaps the reference."""

    def __init__(self, values: dict[str, dict[str, Any]], sources: list[str]):
        self._values = values
        self.sources = sources

    @classmethod
    def load(
        cls,
        config_path: Path | str | None = None,
        overrides: Mapping[str, Any] | None = None,
        user_file: Path | None = None,
    ) -> Config:
        """Defaults, then ``config_path`` (or the user file if it exists), then CLI ``overrides``
        (dotted keys, ``None`` values ignored)."""
        defaults_path = paths.config_file("riftd.toml")
        values = load_file(defaults_path)
        missing = [f"{s}.{k}" for s, keys in SCHEMA.items() for k in keys if k not in values.get(s, {})]
        if missing:
            raise ConfigError(", ".join(missing), "missing from the bundled defaults", str(defaults_path))
        sources = [str(defaults_path)]
        layer_path = Path(config_path) if config_path else (user_file or paths.user_config())
        if config_path or layer_path.is_file():
            _merge(values, load_file(layer_path))
            sources.append(str(layer_path))
        if overrides:
            given = {k: v for k, v in overrides.items() if v is not None}
            if given:
                _merge(values, validate(from_dotted(given), source="command line"))
                sources.append("command line")
        return cls(values, sources)

    def get(self, dotted: str | None = None) -> Any:
        """A copy of one value (``"render.mode"``), one section (``"render"``) or everything."""
        if not dotted:
            return copy.deepcopy(self._values)
        section, _, key = dotted.partition(".")
        if section not in self._values or (key and key not in self._values[section]):
            raise ConfigError(dotted, "unknown key")
        return copy.deepcopy(self._values[section][key] if key else self._values[section])

    @overload
    def __getitem__(self, dotted: StrKey) -> str: ...
    @overload
    def __getitem__(self, dotted: BoolKey) -> bool: ...
    @overload
    def __getitem__(self, dotted: FloatKey) -> float: ...
    @overload
    def __getitem__(self, dotted: IntKey) -> int: ...
    @overload
    def __getitem__(self, dotted: HmdNumberKey) -> float | Literal["hmd"]: ...
    @overload
    def __getitem__(self, dotted: BudgetKey) -> float | Literal["display"]: ...
    @overload
    def __getitem__(self, dotted: FpsKey) -> int | Literal["max"]: ...
    @overload
    def __getitem__(self, dotted: ThreadsKey) -> int | Literal["auto"]: ...
    @overload
    def __getitem__(self, dotted: GazeKey) -> list[float]: ...
    @overload
    def __getitem__(self, dotted: TiersKey) -> list[float] | Literal["hmd"]: ...
    @overload
    def __getitem__(self, dotted: str) -> object: ...

    def __getitem__(self, dotted: str) -> object:
        section, _, key = dotted.partition(".")
        value: object = self._values[section][key]
        return value

    def set(self, params: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
        """Apply a runtime change (same validator, runtime keys only); returns what changed."""
        changes = validate(from_dotted(params), source="config.set", runtime=True)
        values = copy.deepcopy(self._values)
        _merge(values, changes)
        self._values = values
        return changes

    def as_dict(self) -> dict[str, dict[str, Any]]:
        return copy.deepcopy(self._values)

    def snapshot(self) -> Config:
        """A Config that later ``set`` calls do not change (cheap: ``set`` never mutates the values it
        replaces, so the snapshot shares them)."""
        return Config(self._values, list(self.sources))


def _merge(into: dict[str, dict[str, Any]], layer: Mapping[str, Mapping[str, Any]]) -> None:
    for section, values in layer.items():
        into.setdefault(section, {}).update(values)
