"""The one wall-clock wait the tests have, for tests marked ``realtime`` only.

A test that runs against the wall clock (a daemon replaying in real time, a render process) sometimes
has no event to wait on, only a condition it can poll (a frame count, a connection reaped). The
``wait_until`` fixture polls one, as a hang guard with a bound; it refuses to serve a test that is not
marked ``realtime``, so the rest of the suite stays on injected clocks and events.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Protocol

import pytest

#: How long a realtime test may wait for a condition before it fails as hung.
HANG_GUARD_S = 30.0
_POLL_S = 0.01


class WaitUntil(Protocol):
    def __call__(self, pred: Callable[[], object], what: str, timeout: float = HANG_GUARD_S) -> None: ...


def _wait_until(pred: Callable[[], object], what: str, timeout: float = HANG_GUARD_S) -> None:
    deadline = time.monotonic() + timeout
    tick = threading.Event()  # never set: the poll interval
    while not pred():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:g} s waiting for {what}")
        tick.wait(_POLL_S)


@pytest.fixture
def wait_until(request: pytest.FixtureRequest) -> WaitUntil:
    """``wait_until(pred, what, timeout)``: poll ``pred`` until it holds; fail after ``timeout``."""
    if request.node.get_closest_marker("realtime") is None:
        pytest.fail(f"{request.node.nodeid}: wait_until polls the wall clock; mark the test realtime")
    return _wait_until
