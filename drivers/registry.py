"""Source specs and the scheme registry behind :func:`riftd.drivers.open_source`.

A spec names a sensor source the way a URL names a resource (in the spirit of pyserial's
``serial_for_url``): ``SCHEME:TARGET?key=value&key=value``.

* ``dk2:`` the first DK2 attached; ``dk2:serial=XYZ`` the one with that USB serial string;
  ``dk2:path=/dev/hidraw3`` a given hidraw node.
* ``replay:PATH?speed=1&loop=1&start=S&seconds=S&end=S&device=BUS:DEV`` a usbmon capture on its own clock.
* A bare path (no ``scheme:`` in front) means ``replay:PATH``, taken literally (no ``?query``).
* A target that starts with ``key=`` holds parameters (``a=1,b=2`` or ``a=1&b=2``), not a path.

Each scheme is a factory ``factory(spec, **opts) -> SensorSource``; ``opts`` are keyword options from
code (e.g. a fake hidapi module in tests) and take precedence over the spec's parameters. A factory
builds the source without opening it: ``open()`` connects (the pipeline calls it; so does ``with``).
The schemes are a :class:`riftd.core.registry.Registry` (``SCHEMES``): the built-in factories are
``"module:attr"`` references imported on first use, so importing the registry stays cheap.
"""

from __future__ import annotations

import re
import urllib.parse
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, TypeGuard

from riftd.core.registry import Registry, is_callable
from riftd.core.sensor import SensorError, SensorSource


class SourceSpecError(SensorError):
    """A spec that names no known scheme, or a parameter a scheme does not take; the message says which."""


@dataclass(frozen=True)
class SourceSpec:
    """A parsed spec. ``target``: what follows ``scheme:`` up to ``?`` (a path, or ``key=value`` pairs);
    ``params``: the ``?query`` (and for key=value targets, those pairs too); ``text``: the spec as given."""

    scheme: str
    target: str
    params: dict[str, str] = field(default_factory=dict)
    text: str = ""

    def check_params(self, allowed: Iterable[str]) -> None:
        """Refuse parameters the scheme does not know, naming them and the ones it does."""
        allowed = tuple(allowed)
        unknown = sorted(set(self.params) - set(allowed))
        if unknown:
            known = ", ".join(allowed) if allowed else "none"
            raise SourceSpecError(
                f"source {self.text!r}: unknown parameter {', '.join(unknown)} for {self.scheme}: "
                f"(it takes: {known})"
            )

    def get_float(self, name: str, default: float | None = None) -> float | None:
        raw = self.params.get(name)
        if raw is None:
            return default
        try:
            return float(raw)
        except ValueError:
            raise SourceSpecError(f"source {self.text!r}: {name} must be a number, got {raw!r}") from None

    def get_bool(self, name: str, default: bool = False) -> bool:
        raw = self.params.get(name)
        if raw is None:
            return default
        value = raw.strip().lower()
        if value in ("1", "true", "yes", "on", ""):
            return True
        if value in ("0", "false", "no", "off"):
            return False
        raise SourceSpecError(f"source {self.text!r}: {name} must be 1 or 0, got {raw!r}")


class SourceFactory(Protocol):
    """Builds an unopened source from a spec; ``opts`` (keyword options from code, such as a fake hidapi
    module) override the spec's parameters."""

    def __call__(self, spec: SourceSpec, /, **opts: object) -> SensorSource: ...


_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*):(.*)$", re.DOTALL)
_PAIRS = re.compile(r"^[A-Za-z_]\w*=")  # a target that starts "key=" holds parameters, not a path


def _is_factory(obj: object) -> TypeGuard[SourceFactory]:
    return is_callable(obj)


#: scheme -> factory. One line per built-in scheme; more with :func:`register_scheme`.
SCHEMES: Registry[SourceFactory] = Registry(
    "source scheme",
    _is_factory,
    "a source factory: factory(spec, **opts) -> SensorSource",
    [
        ("dk2", "riftd.drivers.dk2.link:from_spec"),  # the live DK2 over hidapi
        ("replay", "riftd.drivers.dk2.replay:from_spec"),  # a usbmon capture on its own clock
    ],
)


def register_scheme(name: str, factory: SourceFactory | str) -> None:
    """Make ``NAME:...`` specs build sources with ``factory`` (a later registration replaces an earlier);
    ``factory`` may be a ``"module:attr"`` reference, imported when a spec of the scheme is opened."""
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9+.-]*", name):
        raise ValueError(f"a scheme is a letter then letters, digits, '+', '.' or '-'; got {name!r}")
    SCHEMES.register(name.lower(), factory)


def unregister_scheme(name: str) -> None:
    """Forget a scheme (tests register toy schemes and remove them again)."""
    SCHEMES.unregister(name.lower())


def known_schemes() -> list[str]:
    return sorted(SCHEMES)


def _unknown(text: str, scheme: str | None) -> SourceSpecError:
    schemes = ", ".join(f"{s}:" for s in known_schemes())
    what = f"unknown source scheme {scheme!r} in {text!r}" if scheme else f"cannot read source spec {text!r}"
    return SourceSpecError(f"{what}; known schemes: {schemes} (a bare path means replay:PATH)")


def parse_spec(text: str) -> SourceSpec:
    """Split a spec into scheme, target and parameters; unknown schemes raise with the known ones listed."""
    if not isinstance(text, str) or not text.strip():
        raise _unknown(str(text), None)
    m = _SCHEME.match(text)
    if m is None or (m.group(1).lower() not in SCHEMES and Path(text).exists()):
        return SourceSpec("replay", text, {}, text)  # a bare path, taken literally
    scheme, rest = m.group(1).lower(), m.group(2)
    if scheme not in SCHEMES:
        raise _unknown(text, m.group(1))
    target, _, query = rest.partition("?")
    params: dict[str, str] = {}
    pairs = urllib.parse.parse_qsl(query, keep_blank_values=True) if query else []
    if _PAIRS.match(target):  # dk2:serial=XYZ style: the target is key=value pairs too
        pairs = urllib.parse.parse_qsl(target.replace(",", "&"), keep_blank_values=True) + pairs
        target = ""
    for key, value in pairs:
        if key in params:
            raise SourceSpecError(f"source {text!r}: parameter {key} given twice")
        params[key] = value
    return SourceSpec(scheme, urllib.parse.unquote(target), params, text)


def open_source(spec: str, **opts: object) -> SensorSource:
    """The source a spec names, built but not opened (``open()`` connects; the pipeline calls it)."""
    parsed = parse_spec(spec)
    return SCHEMES.get(parsed.scheme)(parsed, **opts)
