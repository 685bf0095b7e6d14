"""Errors shared across riftd's layers, declared once at the bottom so that any layer may raise or catch
them without importing the layer that defines the behaviour behind them."""

from __future__ import annotations

from riftd.core.tomlschema import TomlError


class UserError(Exception):
    """An error caused by the user's input (bad file, bad flag): printed without a traceback."""


class ConfigError(TomlError):
    """A refused configuration value. ``str()`` names where (file:line), the key and the reason
    (:class:`riftd.core.tomlschema.TomlError`; ``line`` is None when unknown)."""

    def __init__(self, key: str, reason: str, source: str | None = None, line: int | None = None):
        super().__init__(source, line or 0, key, reason)
        self.line = line or None
