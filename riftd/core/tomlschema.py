"""One way to read and check the project's TOML files: riftd's config, the HMD description, scenes.

tomllib keeps no positions, so errors would otherwise say what is wrong but not where. Everything here
reports ``file:line: key: reason``: :class:`TomlError` carries the four parts, :class:`KeyLocator`
finds the line of a key path by a light scan of the text (tables, arrays of tables, inline tables),
:func:`read_toml` names syntax errors by line too, and :func:`check_tables` walks a nested schema
whose leaves are checks (callables that return the normalised value or raise ``ValueError(reason)``).

It lives in ``render/`` because both sides read TOML: the renderer (HMD, scenes) must not import the
daemon, and the daemon (riftd/daemon/config.py) may import the renderer's package.
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

#: A key path: table names, array-of-table indices, the key.
KeyPath = tuple[str | int, ...]
#: Returns the normalised value or raises ValueError with the reason (e.g. "expected a number, got 'x'").
Check = Callable[[Any], Any]


class TomlError(ValueError):
    """A refused TOML file or value. ``str()`` is ``source:line: key: reason`` (parts left out when
    unknown); ``line`` is 1-based, 0 (or None) when unknown."""

    line: int | None

    def __init__(self, source: str | None, line: int, key: str, reason: str):
        self.source, self.line, self.key, self.reason = source, line, key, reason
        where = f"{source}:{line}: " if source and line else f"{source}: " if source else ""
        super().__init__(f"{where}{key}: {reason}" if key else f"{where}{reason}")


#: Builds the caller's error type from (source, line, key, reason).
ErrorFactory = Callable[[str | None, int, str, str], Exception]


def dotted(path: KeyPath) -> str:
    """``("spheres", 2, "radius")`` -> ``spheres[2].radius``."""
    return ".".join(f"[{p}]" if isinstance(p, int) else str(p) for p in path).replace(".[", "[")


class KeyLocator:
    """Finds the line of a key path in TOML text.

    Tracks ``[table]`` / ``[[array]]`` headers and counts array-of-table entries, so
    ``("spheres", 2, "radius")`` resolves to the ``radius =`` line inside the third ``[[spheres]]``.
    Falls back to the innermost table's header line, then 0 (unknown).
    """

    _header = re.compile(r"^\s*(\[\[?)\s*([^\]]+?)\s*\]\]?")
    _assign = re.compile(r"^\s*([A-Za-z0-9_\-\"'.]+)\s*=")

    def __init__(self, text: str | None):
        self.entries: list[tuple[KeyPath, str, int]] = []  # (table path, key, line)
        self.tables: dict[KeyPath, int] = {}
        counts: dict[str, int] = {}
        table: KeyPath = ()
        for n, line in enumerate((text or "").splitlines(), 1):
            m = self._header.match(line)
            if m:
                name = m.group(2).strip().strip('"')
                parts = tuple(p.strip().strip('"') for p in name.split("."))
                if m.group(1) == "[[":
                    i = counts.get(name, 0)
                    counts[name] = i + 1
                    table = (*parts, i)
                else:
                    table = parts
                self.tables.setdefault(table, n)
                continue
            m = self._assign.match(line)
            if m:
                key = m.group(1).strip().strip('"').strip("'")
                self.entries.append((table, key, n))
                # inline tables: record their keys too, with the same line
                for inner in re.findall(r"[{,]\s*([A-Za-z0-9_]+)\s*=", line):
                    self.entries.append(((*table, *key.split(".")), inner, n))

    def line(self, path: KeyPath) -> int:
        if not path:
            return 0
        table, key = tuple(path[:-1]), str(path[-1])
        for t, k, n in self.entries:
            if t == table and k == key:
                return n
        # dotted keys written inline at a parent level, e.g. `materials.red = {...}`
        for t, k, n in self.entries:
            if k == key and table[: len(t)] == t:
                return n
        for cut in range(len(path), 0, -1):
            if tuple(path[:cut]) in self.tables:
                return self.tables[tuple(path[:cut])]
        return 0


def parse_toml(text: str, source: str | None, error: ErrorFactory = TomlError) -> dict[str, Any]:
    """``tomllib.loads`` with a syntax error named by file and line."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        m = re.search(r"line (\d+)", str(exc))
        raise error(source, int(m.group(1)) if m else 0, "", f"TOML syntax error: {exc}") from None
    except RecursionError:  # tomllib recurses per nesting level: arrays thousands deep
        raise error(source, 0, "", "TOML nested too deeply") from None


def read_toml(path: str | Path, error: ErrorFactory = TomlError) -> tuple[dict[str, Any], str]:
    """The parsed file and its text (for :class:`KeyLocator`); unreadable and malformed files raise
    ``error`` naming the file (and the line of a syntax error)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(str(path), 0, "", "cannot read: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        reason = getattr(exc, "strerror", None) or str(exc)
        raise error(str(path), 0, "", f"cannot read: {reason}") from None
    return parse_toml(text, str(path), error), text


def _type_name(v: Any) -> str:
    return type(v).__name__


def check_tables(
    data: Any,
    schema: Mapping[str, Any],
    *,
    source: str | None,
    text: str | None,
    error: ErrorFactory = TomlError,
    leaf: Callable[[Any], Check] = lambda spec: spec,
    refuse: Callable[[str, Any], str | None] | None = None,
    required: bool = False,
) -> dict[str, Any]:
    """Check ``data`` against a nested ``schema`` (dicts are tables, anything else a leaf spec) and
    return it normalised. ``leaf(spec)`` gives a leaf's check; ``refuse(dotted_key, spec)`` may return
    a reason to refuse a key that exists (e.g. not settable at runtime); ``required``: every schema key
    must be present. Raises ``error(source, line, key, reason)`` at the first problem."""
    locator = KeyLocator(text)

    def fail(path: KeyPath, reason: str) -> Exception:
        return error(source, locator.line(path), dotted(path), reason)

    def walk(value: Any, spec: Mapping[str, Any], path: KeyPath) -> dict[str, Any]:
        if not isinstance(value, Mapping):
            if not path:
                raise error(
                    source, 0, "(top level)", f"expected a table of sections, got {_type_name(value)}"
                )
            raise fail(path, f"expected a table, got {_type_name(value)}")
        out: dict[str, Any] = {}
        for key, item in value.items():
            here = (*path, key)
            sub = spec.get(key)
            if sub is None:
                known = ", ".join(spec)
                what = (
                    f"unknown section (known: {known})"
                    if not path
                    else f"unknown key (known in [{dotted(path)}]: {known})"
                )
                raise fail(here, what)
            reason = refuse(dotted(here), sub) if refuse is not None else None
            if reason is not None:
                raise fail(here, reason)
            if isinstance(sub, Mapping):
                out[key] = walk(item, sub, here)
                continue
            try:
                out[key] = leaf(sub)(item)
            except (ValueError, OverflowError) as exc:  # OverflowError: a 400-digit integer as a float
                raise fail(here, str(exc)) from None
        if required:
            for key in spec:
                if key not in value:
                    raise error(source, 0, dotted((*path, key)), "missing")
        return out

    return walk(data, schema, ())


def satisfies(predicate: Callable[[Any], bool], what: str) -> Check:
    """A check from a predicate: refuses with ``must be <what>, got <value>``."""

    def check(v: Any) -> Any:
        if not predicate(v):
            raise ValueError(f"must be {what}, got {v!r}")
        return v

    return check
