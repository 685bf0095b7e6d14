"""A simulated photodiode light probe on a pty: it watches a ``riftd.sim.panel.SimPanel`` (or anything
answering the same question, ``ScannedPanel``: ``riftd.sim.window_patch`` for a real window) and streams
the framing of docs/probe-protocol.md at 2 kHz.

The patch under the probe lights ``delay_s`` after each vsync that starts a frame whose patch is white
(scan-out reaching the patch's rows plus the panel's response) and stays lit ``persistence_s``; the
photodiode's level rises and falls with a ``rise_s`` time constant, with noise. Like the simulated headset
it runs ``hold_s`` behind real time (it can only know a sample once the frames before it were presented)
and stamps with the shifted clock it is given. Its own clock runs ``drift_ppm`` fast from an arbitrary
origin, so the host side has to map it.

For the tests of the reader's bounds, ``hostile`` makes a probe no board should be: ``"garbage"``
streams bytes that never frame (a wrong baud rate looks like this), ``"backwards"`` sends frames whose
clock steps back each time (a board resetting in a loop).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Protocol

import numpy as np

from riftd.drivers.probe.framing import encode_frame
from riftd.sim.panel import Scanned
from riftd.sim.pty_device import PtyDevice

BLACK, WHITE = 180.0, 3200.0  # 12-bit ADC counts


class ScannedPanel(Protocol):
    """The frames on a panel by vsync: what the probe asks to know when the patch is lit."""

    @property
    def persistence_s(self) -> float:
        """How long a lit row stays lit after its scan."""
        ...

    def frame_scanned_before(self, t: float) -> Scanned | None:
        """The frame the last vsync at or before ``t`` started (None: none yet)."""
        ...


class SimProbe(PtyDevice):
    tick_s = 0.0005

    def __init__(
        self,
        panel: ScannedPanel,
        clock: Callable[[], float],
        delay_s: float = 0.013,
        rate_hz: float = 2000.0,
        block: int = 20,
        rise_s: float = 0.0001,
        noise: float = 15.0,
        drift_ppm: float = -40.0,
        seed: int = 1,
        hostile: str | None = None,
    ):
        super().__init__()
        if hostile not in (None, "garbage", "backwards"):
            raise ValueError(f"unknown hostile probe {hostile!r}; known: garbage, backwards")
        self.hostile = hostile
        self.panel, self.clock = panel, clock
        self.delay_s = float(delay_s)
        self.period_us = round(1e6 / rate_hz)
        self.block = block
        self.rise_s, self.noise = rise_s, noise
        self.drift = drift_ppm * 1e-6
        self.rng = np.random.default_rng(seed)
        self._next_t: float | None = None
        self._seq = 0
        self._level = BLACK
        self.origin_us = 987_654_321

    def _lit(self, t: float) -> bool:
        scanned = self.panel.frame_scanned_before(t - self.delay_s)
        if scanned is None or t - (scanned.t_vsync + self.delay_s) >= self.panel.persistence_s:
            return False
        return scanned.white

    def tick(self, now: float) -> None:
        t_now = self.clock()
        if self._next_t is None:
            self._next_t = t_now
        dt = self.period_us * 1e-6
        while self._next_t + self.block * dt <= t_now:
            t = self._next_t + dt * np.arange(self.block)
            levels = np.empty(self.block)
            k = math.exp(-dt / self.rise_s) if self.rise_s > 0 else 0.0
            for i, ti in enumerate(t):
                target = WHITE if self._lit(float(ti)) else BLACK
                self._level = target + (self._level - target) * k
                levels[i] = self._level + self.rng.normal(0.0, self.noise)
            t0_us = round(float(t[0]) * (1.0 + self.drift) * 1e6) + self.origin_us
            if self.hostile == "backwards":
                t0_us = self.origin_us - 10_000 * self._seq
            if self.hostile == "garbage":
                self.send_some(b"\x00\x11" * 512)  # 100 kB/s: what a wrong baud rate can look like
                self._next_t += self.block * dt
                continue
            self.send(encode_frame(self._seq, t0_us, self.period_us, np.clip(levels, 0, 4095).astype(int)))
            self._seq += 1
            self._next_t += self.block * dt
