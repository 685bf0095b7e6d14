"""A simulated DK2 panel: vsyncs at 75 Hz, the frame on screen at each, and whether its probe patch is lit.

It sits between the HIL presenter (``present``), the simulated headset (which reports the last vsync and
the FrameID of the frame it scanned out, like the DK2's latency tester, docs/presentation.md) and the
simulated photodiode (``light_at``). Times are on the headset side's clock (``SimHeadset.host_clock``).
"""

from __future__ import annotations

import bisect
import math
import threading


class SimPanel:
    def __init__(self, refresh_hz: float = 75.0, t_origin: float = 0.0, persistence_s: float = 0.002):
        self.period_s = 1.0 / refresh_hz
        self.t_origin = t_origin
        self.persistence_s = persistence_s  # low persistence: each row is lit ~2 ms per frame
        self._lock = threading.Lock()
        self._t: list[float] = []  # present times
        self._frames: list[tuple[int, bool]] = []  # (frame id, patch white)

    def present(self, t: float, frame_id: int, white: bool) -> float:
        """The frame is on the panel from ``t`` (a ``riftd.hil.panel.HilPanel``); returns ``t``."""
        with self._lock:
            if self._t and t < self._t[-1]:
                t = self._t[-1]
            self._t.append(t)
            self._frames.append((frame_id & 0xFF, white))
        return t

    def close(self) -> None:
        """Nothing to free (a ``HilPanel``)."""

    def vsync_index(self, t: float) -> int:
        return math.floor((t - self.t_origin) / self.period_s)

    def vsync_time(self, n: int) -> float:
        return self.t_origin + n * self.period_s

    def frame_at_vsync(self, n: int) -> tuple[int, bool] | None:
        """The newest frame presented before vsync n (it is the one scanned out from n on)."""
        t_v = self.vsync_time(n)
        with self._lock:
            i = bisect.bisect_left(self._t, t_v)
            return self._frames[i - 1] if i > 0 else None

    def scanned_at(self, t: float) -> tuple[int, float | None, int]:
        """(vsync count, time of the last vsync, FrameID of the frame it started) at time t."""
        n = self.vsync_index(t)
        f = self.frame_at_vsync(n)
        return n, self.vsync_time(n), (f[0] if f else 0)
