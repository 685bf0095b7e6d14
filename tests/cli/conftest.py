"""What the command-line tests share: waiting for a line a child process prints."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import IO

import pytest

#: Reads ``stream`` until a line containing ``needle``; returns the lines read, that one included.
LineWait = Callable[[IO[str], str], list[str]]

LINE_GUARD_S = 60.0  # a child that has not printed the awaited line this long after starting has hung


@pytest.fixture
def wait_for_line() -> LineWait:
    """Wait for an event, not for time: the line a child prints once it is ready. The reading stops at
    that line (a thread reads it, so a child that goes silent fails the test after LINE_GUARD_S instead
    of hanging it); whatever follows stays in the stream for ``communicate``."""

    def wait(stream: IO[str], needle: str) -> list[str]:
        lines: list[str] = []
        found = threading.Event()

        def read() -> None:
            for line in stream:
                lines.append(line)
                if needle in line:
                    found.set()
                    return

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        reader.join(LINE_GUARD_S)
        assert found.is_set(), f"no line with {needle!r} in:\n{''.join(lines)[-2000:]}"
        return lines

    return wait
