"""What a photodiode over the probe patch of a real presenter window would see, for ``SimProbe``.

``WindowPatchWatch`` listens to a ``riftd.hil.panel.WindowPanel`` (``panel.listeners``), which reads each
frame back from the framebuffer before its swap, and answers ``SimProbe`` the question a ``SimPanel``
answers (``riftd.sim.probe.ScannedPanel``). Each completed swap counts as a vsync (a window on Xvfb has
none of its own): a frame whose patch was read back lit starts the light ``SimProbe.delay_s`` after its
swap completed, for ``persistence_s``. The light therefore comes from the pixels that were drawn, not
from the runner's ``white`` flag.
"""

from __future__ import annotations

import bisect
import threading

from riftd.hil.panel import PresentedPatch
from riftd.sim.panel import Scanned


class WindowPatchWatch:
    def __init__(self, persistence_s: float = 0.002):
        self.persistence_s = persistence_s
        self._lock = threading.Lock()
        self._t: list[float] = []  # swap completed, run clock
        self._frames: list[tuple[int, bool]] = []  # (FrameID read back, patch lit as read back)

    def on_present(self, shown: PresentedPatch) -> None:
        with self._lock:
            t = max(shown.t_present, self._t[-1]) if self._t else shown.t_present
            self._t.append(t)
            self._frames.append((shown.green, shown.lit))

    @property
    def lit_frames(self) -> int:
        with self._lock:
            return sum(1 for _, lit in self._frames if lit)

    def frame_scanned_before(self, t: float) -> Scanned | None:
        with self._lock:
            n = bisect.bisect_right(self._t, t) - 1
            if n < 0:
                return None
            frame_id, lit = self._frames[n]
            return Scanned(self._t[n], frame_id, lit)
