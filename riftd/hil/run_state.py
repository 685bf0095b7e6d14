"""What the threads of a HIL run share: the first failure (which stops them all), the step being run,
and the headset's newest sample (which the presenter triggers its flashes on)."""

from __future__ import annotations

import threading
from collections.abc import Callable


class Stopped(Exception):
    """A background thread failed (its reason is in the shared state)."""


class Terminated(KeyboardInterrupt):
    """SIGTERM (``timeout``, a service manager): stops the run as Ctrl-C does, report included. Raised
    in the main thread by the handler ``riftd hil`` installs for the run."""


class RunState:
    def __init__(self) -> None:
        self.failure: str | None = None
        self.stop = threading.Event()
        self.step = "connecting"
        self.samples = 0
        self.latest: tuple[float, float, float] | None = None  # (t_device_s, t_host_s, |gyro| deg/s)
        self.lock = threading.Lock()

    def fail(self, why: str) -> None:
        """Record the run's failure (the first one wins) and stop every thread."""
        with self.lock:
            if self.failure is None:
                self.failure = why
        self.stop.set()


def start_thread(name: str, fn: Callable[[], None]) -> threading.Thread:
    t = threading.Thread(target=fn, name=name, daemon=True)
    t.start()
    return t
