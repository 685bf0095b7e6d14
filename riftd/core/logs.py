"""Structured logging: one line per event, levels, and rate limiting for repeated faults."""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from collections.abc import Callable


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        obj = {
            "t": round(record.created, 6),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        extra = getattr(record, "fields", None)
        if extra:
            obj.update(extra)
        return json.dumps(obj, default=str)


class _TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        base = f"{self.formatTime(record, '%H:%M:%S')} {record.levelname.lower():7s} {record.name}: {record.getMessage()}"
        extra = getattr(record, "fields", None)
        if extra:
            base += " " + " ".join(f"{k}={v}" for k, v in extra.items())
        if record.exc_info:
            base += "\n" + self.formatException(record.exc_info)
        return base


def setup_logging(verbosity: int = 0, json_lines: bool = False) -> None:
    level = logging.WARNING if verbosity <= 0 else logging.INFO if verbosity == 1 else logging.DEBUG
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_JsonFormatter() if json_lines else _TextFormatter())
    root = logging.getLogger("riftd")
    root.handlers[:] = [handler]
    root.setLevel(level)
    root.propagate = False


class RateLimitedLog:
    """Logs the first occurrence of each fault kind at once, then at most one summary per interval.

    Counting stays exact: ``counts[kind]`` holds every occurrence, logged or not.
    """

    def __init__(
        self, logger: logging.Logger, interval_s: float = 5.0, clock: Callable[[], float] = time.monotonic
    ):
        self._logger = logger
        self._interval = interval_s
        self._clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def __call__(
        self, kind: str, message: str, level: int = logging.WARNING, exc_info: BaseException | None = None
    ) -> None:
        """``exc_info``: an exception whose traceback goes with the message, when it is logged (a
        flood of failing requests writes one traceback per interval, not one each)."""
        with self._lock:
            self.counts[kind] = self.counts.get(kind, 0) + 1
            now = self._clock()
            last = self._last.get(kind)
            if last is not None and now - last < self._interval:
                self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
                return
            suppressed = self._suppressed.pop(kind, 0)
            self._last[kind] = now
        suffix = f" ({suppressed} more since last report)" if suppressed else ""
        self._logger.log(
            level,
            f"{message}{suffix}",
            exc_info=exc_info,
            extra={"fields": {"kind": kind, "count": self.counts[kind]}},
        )
