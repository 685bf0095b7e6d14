"""Frame slots: when each frame is due on the source clock, and the latched slots waiting to render.

Slot k has time T_k on the source's clock. ``SlotClock`` computes T_k from a base (never by adding
periods up, so float error cannot drift) and moves the base when the frame rate changes. A
``Latch`` is the pose chosen for one slot together with the configuration it was latched under, so
that every setting of a frame (prediction, render mode, frame rate) changes at one slot boundary.
``LatchQueue`` carries latches from the thread that latches them (the reader, in replay) to the frame
thread, under one condition variable that also wakes the frame thread for snapshots and stops.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from riftd.core.contracts import Tracker
from riftd.daemon.config import Config

#: A gap in host time larger than this between a slot and the next sample is a clock discontinuity
#: (a DK2 report arrives every 1-2 ms; a USB hiccup or a stall of the capturing host is well under this; a longer real gap, e.g. an unplug during a recording, is also better skipped than filled with frozen frames).
HOST_JUMP_S = 5.0

#: Latched-but-unrendered slots kept at most (speed 0 with --loop could otherwise grow forever).
MAX_PENDING_LATCHES = 100_000


class Settings(NamedTuple):
    """The config snapshot frames are made with, and its version (counts ``config.set`` calls)."""

    config: Config
    version: int


@dataclass
class Latch:
    """The pose chosen for one frame slot, and where it came from."""

    index: int
    t: float  # slot time on the source clock (capture clock in replay)
    q: NDArray[np.float64]  # shape (4,): predicted head orientation (w, x, y, z)
    t_sample: float  # device time of the newest sample the tracker had
    t_display: float  # device time the pose was predicted to
    samples: int  # samples fed to the tracker when latched
    latched_wall: float  # time.perf_counter() at latch, for latch-to-dispatch timing
    t_latch_host: float  # source clock at latch
    config: Config  # the settings this frame is made with (a snapshot)
    config_version: int  # counts `config.set` calls; tells the renderer when to re-apply


def latch_pose(
    tracker: Tracker,
    index: int,
    t_slot: float,
    settings: Settings,
    *,
    t_arrival: float | None,
    samples: int,
    t_latch_host: float,
) -> Latch:
    """Latch the pose for the slot at source time ``t_slot`` under ``settings``. The display time on
    the device clock is the newest sample's device time plus the time since it arrived (``t_arrival``,
    on the source clock) plus the display delay. (Live, a sample fused between reading ``t`` and
    predicting moves the tracker on; the pose is still predicted to ``t_display``.) ``samples``: fed
    to the tracker so far; ``t_latch_host``: the source clock now."""
    cfg, version = settings
    t_sample = float(tracker.t)
    since = 0.0 if t_arrival is None else max(0.0, t_slot - t_arrival)
    t_display = t_sample + since + cfg["tracking.display_delay_s"]
    method = cfg["tracking.prediction"]
    if method == "off":
        q = np.asarray(tracker.orientation, dtype=np.float64).copy()
    else:
        p = tracker.predict(t_display, method=method, speed_scaled=cfg["tracking.speed_scaled"])
        q = np.asarray(p.q, dtype=np.float64).copy()
    return Latch(
        index, t_slot, q, t_sample, t_display, samples, time.perf_counter(), t_latch_host, cfg, version
    )


class SlotClock:
    """T_k = t_base + (k - k_base) / fps; ``start`` sets the base, ``reset`` forgets it (slots then
    restart from wherever the next ``start`` puts them, e.g. after free-running at fps "max")."""

    def __init__(self) -> None:
        self._base: tuple[float, int, float] | None = None

    @property
    def started(self) -> bool:
        return self._base is not None

    def start(self, t0: float, k: int, fps: float) -> None:
        self._base = (t0, k, float(fps))

    def reset(self) -> None:
        self._base = None

    def rebase_on_jump(self, t_next: float, k: int, fps: float) -> bool:
        """A host-time discontinuity (a capture's clock stepped, by NTP or a suspend) would make slot
        k wait for, or latch, one slot per 1/fps of the jump: millions for a jump of a day. If the
        next sample's time ``t_next`` is more than HOST_JUMP_S away from slot k's time, slot k moves to
        ``t_next`` instead (bounded work) and True says a jump was seen, for the caller to count."""
        slot_t = self.time(k, fps)
        if abs(t_next - slot_t) <= HOST_JUMP_S:
            return False
        self._base = (float(t_next), k, float(fps))
        return True

    def time(self, k: int, fps: float) -> float:
        """Slot k's time at frame rate ``fps``; a new rate takes over from slot k (which keeps the
        old spacing from slot k - 1: that interval was scheduled at the old rate)."""
        if self._base is None:
            raise RuntimeError("SlotClock.time before start")
        t_base, k_base, base_fps = self._base
        if fps != base_fps:
            t_base, k_base, base_fps = t_base + (k - k_base) / base_fps, k, float(fps)
            self._base = (t_base, k_base, base_fps)
        return t_base + (k - k_base) / base_fps


class LatchQueue:
    """Latches in slot order, from the latching thread to the frame thread.

    One condition variable guards the queue and wakes the frame thread for everything it waits on:
    a new latch, the end of the input, a stop, a snapshot request or a config change (``wake``).
    """

    def __init__(self, on_overflow: Callable[[], None], max_pending: int = MAX_PENDING_LATCHES):
        self.cond = threading.Condition()
        self._latches: collections.deque[Latch] = collections.deque()
        self._on_overflow = on_overflow
        self._max = max_pending
        self.closed = False  # no more latches will come (the reader is done)
        self.dropped = 0  # oldest latches dropped because the frame thread fell this far behind
        self.skipped = 0  # latches passed over by a frame thread catching up with real time

    def put(self, latch: Latch) -> None:
        with self.cond:
            if len(self._latches) >= self._max:
                self._latches.popleft()
                self.dropped += 1
                self._on_overflow()
            self._latches.append(latch)
            self.cond.notify_all()

    def close(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.notify_all()

    def count_skipped(self) -> None:
        """A latch the frame thread took but passed over (counted with the catch-up skips)."""
        with self.cond:
            self.skipped += 1

    def wake(self) -> None:
        with self.cond:
            self.cond.notify_all()

    def empty(self) -> bool:
        with self.cond:
            return not self._latches

    def drained(self) -> bool:
        """True once the input is over and every latch was taken."""
        with self.cond:
            return self.closed and not self._latches

    def wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Wait (bounded) until ``predicate()`` holds; it is re-checked on every ``wake``/``put``."""
        with self.cond:
            return self.cond.wait_for(predicate, timeout)

    def take(self, catch_up: bool, interrupt: Callable[[], bool], timeout: float = 0.25) -> Latch | None:
        """The next latch (blocking), or None when the queue is closed and empty or ``interrupt()``
        holds (a stop, a snapshot to serve, a switch to free-running). ``catch_up``: a frame thread
        behind real time jumps to the newest latch; the ones it passes over are counted."""
        with self.cond:
            while not self._latches:
                if self.closed or interrupt():
                    return None
                self.cond.wait(timeout)  # bounded: a missed wake costs at most this long
            if catch_up and len(self._latches) > 1:
                self.skipped += len(self._latches) - 1
                while len(self._latches) > 1:
                    self._latches.popleft()
            return self._latches.popleft()


def frames_expected(duration_s: float, fps: float) -> int:
    """Slots latched over a replay of ``duration_s`` (first to last sample arrival) at ``fps``: slot k
    at k/fps is latched when a sample arrives after it, so there are ceil(duration * fps) of them."""
    return max(0, math.ceil(duration_s * fps - 1e-9))
