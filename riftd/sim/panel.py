"""A simulated DK2 panel: which frame starts its scan-out at each vsync, and what the firmware's latency
tester reads back from it. One model serves the HIL bench and the FrameID loop.

Behaviours (docs/presentation.md, "Measuring latency with the DK2's latency tester"; docs/dk2-protocol.md
3.13, the Display report's ReadPixel and the tracker report's FrameCount/FrameTimestamp/FrameID):

* vsyncs come at ``refresh_hz`` (75 Hz on the DK2), on one of two timings:
  ``SimPanel.free_running(t_origin)``: the panel refreshes on its own grid from ``t_origin``, and a
  frame presented before a vsync is scanned out from that vsync on (the HIL bench's presenter is paced by
  its own clock, not by the panel); ``SimPanel.after_present(delay_s)``: a frame starts its scan-out
  ``delay_s`` after it was presented (the FrameID loop: a known delay for riftd to measure);
* when nothing new came by a vsync the panel shows the last frame again (a repeated FrameID);
* a frame replaced before its vsync (the next one was scheduled within half a period of it) is never
  scanned out;
* the FrameID a report carries is the one read from the top-left pixel during the scan: for
  ``id_settle_s`` after a vsync it is still the previous frame's;
* the probe patch of a frame whose patch is white lights for ``persistence_s`` (low persistence: each
  row is lit about 2 ms per frame), which the simulated photodiode (``riftd.sim.probe``) watches.

Times are on one clock, named by ``clock``: ``"device"`` (the headset's own: FrameTimestamp is read
off directly) or ``"host"`` (the presenter's; the simulated headset stamps vsyncs through its clock
mapping). FrameTimestamps are whole microseconds on the ``after_present`` timing.
"""

from __future__ import annotations

import bisect
import math
import threading
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

PanelClock = Literal["device", "host"]


@dataclass(frozen=True)
class Scanned:
    """The frame a vsync started: the vsync's time, the frame's FrameID and whether its patch is white."""

    t_vsync: float
    frame_id: int
    white: bool


class SimPanel:
    """The panel's scan-out schedule. Build it with ``free_running`` or ``after_present``.

    ``shown`` maps each frame's key (its index, for ``present_frame``; a negative number otherwise) to
    the time of its first vsync; a frame replaced before its vsync is not in it.
    """

    def __init__(
        self,
        refresh_hz: float = 75.0,
        *,
        t_origin: float | None = None,
        delay_s: float | None = None,
        clock: PanelClock = "device",
        persistence_s: float = 0.002,
        id_settle_s: float = 0.0,
    ):
        if (t_origin is None) == (delay_s is None):
            raise ValueError("a SimPanel's vsyncs run on a grid (t_origin) or after each present (delay_s)")
        if not (math.isfinite(refresh_hz) and refresh_hz > 0):
            raise ValueError(f"refresh_hz must be a positive number, got {refresh_hz!r}")
        self.period_s = 1.0 / refresh_hz
        self.t_origin = t_origin
        self.delay_s = delay_s
        self.clock: PanelClock = clock
        self.persistence_s = persistence_s
        self.id_settle_s = id_settle_s
        self._lock = threading.Lock()
        self._t_last_present: float | None = None
        self._vsync_t: list[
            float
        ] = []  # time of each vsync that started a frame (and, after_present, repeats)
        self._vsync_id: list[int] = []
        self._vsync_white: list[bool] = []
        self._vsync_frame: list[int] = []  # key of the frame first shown at this vsync, -1: a repeat
        self.shown: dict[int, float] = {}
        self._anonymous = 0

    @classmethod
    def free_running(
        cls,
        t_origin: float,
        refresh_hz: float = 75.0,
        *,
        clock: PanelClock = "host",
        persistence_s: float = 0.002,
        id_settle_s: float = 0.0,
    ) -> SimPanel:
        """Vsyncs at ``t_origin + n / refresh_hz``, whatever is presented."""
        return cls(
            refresh_hz, t_origin=t_origin, clock=clock, persistence_s=persistence_s, id_settle_s=id_settle_s
        )

    @classmethod
    def after_present(
        cls,
        delay_s: float,
        refresh_hz: float = 75.0,
        *,
        clock: PanelClock = "device",
        persistence_s: float = 0.002,
        id_settle_s: float = 1.5e-3,
    ) -> SimPanel:
        """Each frame's scan-out starts ``delay_s`` after its present; repeats a period apart after it."""
        return cls(
            refresh_hz, delay_s=delay_s, clock=clock, persistence_s=persistence_s, id_settle_s=id_settle_s
        )

    @property
    def longest_present_to_vsync_s(self) -> float:
        """The longest a presented frame waits for its first vsync."""
        return self.period_s if self.delay_s is None else self.delay_s

    # -- presenting ---------------------------------------------------------------------------------
    def present(self, t: float, frame_id: int, white: bool = False) -> float:
        """Frame ``frame_id`` (0..255; wrapped) with its patch white or black is presented at ``t``; returns
        the time it counts as presented (frames go out in order: never before the previous one). The
        ``riftd.hil.panel.HilPanel`` call."""
        with self._lock:
            t = self._clamped(t)
            self._schedule(frame_id & 0xFF, bool(white), self._new_key(), t)
        return t

    def present_frame(self, index: int, t: float) -> None:
        """Frame ``index`` (FrameID ``index % 256``) was presented at ``t``; ``shown[index]`` is its vsync."""
        with self._lock:
            self._schedule(index % 256, False, index, self._clamped(t))

    def present_id(self, frame_id: int, t: float) -> float:
        """Like ``present_frame`` when only the frame's FrameID (its top-left green) is known; returns the
        time of the vsync it was scheduled for."""
        with self._lock:
            return self._schedule(frame_id & 0xFF, False, self._new_key(), self._clamped(t))

    def _new_key(self) -> int:
        self._anonymous += 1
        return -1 - self._anonymous  # -2, -3, ...: never a frame index, never reused

    def _clamped(self, t: float) -> float:
        if self._t_last_present is not None and t < self._t_last_present:
            t = self._t_last_present
        self._t_last_present = t
        return t

    def _first_vsync(self, t_present: float) -> float:
        if self.delay_s is not None:
            return round((t_present + self.delay_s) * 1e6) / 1e6  # FrameTimestamp is whole microseconds
        assert self.t_origin is not None
        n = math.floor((t_present - self.t_origin) / self.period_s) + 1
        # The first grid vsync strictly after the present, by the same sum the queries use.
        while self._grid_time(n - 1) > t_present:
            n -= 1
        while self._grid_time(n) <= t_present:
            n += 1
        return self._grid_time(n)

    def _grid_time(self, n: int) -> float:
        assert self.t_origin is not None
        return self.t_origin + n * self.period_s

    def _schedule(self, frame_id: int, white: bool, key: int, t_present: float) -> float:
        t_v = self._first_vsync(t_present)
        period = self.period_s
        # A frame whose vsync would come within half a period of a still pending one replaces it (that
        # frame is never scanned out). A vsync already past is history: reports have carried it.
        while self._vsync_t and self._vsync_t[-1] > max(t_v - 0.5 * period, t_present):
            self._vsync_t.pop()
            self._vsync_id.pop()
            self._vsync_white.pop()
            self.shown.pop(self._vsync_frame.pop(), None)
        # Nothing new for more than a frame period: the panel repeated the last frame at each period
        # (on the grid timing the grid itself counts the vsyncs between).
        if self.delay_s is not None and self._vsync_t:
            t = self._vsync_t[-1] + period
            while t < t_v - 0.5 * period:
                self._vsync_t.append(round(t * 1e6) / 1e6)
                self._vsync_id.append(self._vsync_id[-1])
                self._vsync_white.append(self._vsync_white[-1])
                self._vsync_frame.append(-1)
                t += period
        self._vsync_t.append(t_v)
        self._vsync_id.append(frame_id)
        self._vsync_white.append(white)
        self._vsync_frame.append(key)
        self.shown[key] = t_v
        return t_v

    # -- what the panel shows -------------------------------------------------------------------------
    def _last_vsync(self, t: float) -> tuple[int, float] | None:
        """(count, time) of the last vsync at or before ``t``: on the grid the count runs from
        ``t_origin``, after presents from the first frame (the first vsync counts 1)."""
        if self.t_origin is not None:
            n = math.floor((t - self.t_origin) / self.period_s)
            return n, self._grid_time(n)
        i = bisect.bisect_right(self._vsync_t, t) - 1
        return (i + 1, self._vsync_t[i]) if i >= 0 else None

    def _entry_at(self, t_vsync: float) -> int:
        """Index of the frame on the panel from the vsync at ``t_vsync`` (-1: nothing presented yet)."""
        return bisect.bisect_right(self._vsync_t, t_vsync) - 1

    def state_at(self, t: float) -> tuple[int, float, int]:
        """(FrameCount, FrameTimestamp, FrameID) an IN report sampled at ``t`` carries: (0, 0.0, 0)
        before the first vsync of the after-present timing; FrameID 0 before any frame."""
        with self._lock:
            last = self._last_vsync(t)
            if last is None:
                return 0, 0.0, 0
            count, t_v = last
            i = self._entry_at(t_v)
            if t - t_v < self.id_settle_s:  # the pixel is read during the scan: the old value for a moment
                prev = self._previous_vsync(count, t_v)
                if prev is not None:
                    i = self._entry_at(prev)
            return count, t_v, self._vsync_id[i] if i >= 0 else 0

    def _previous_vsync(self, count: int, t_vsync: float) -> float | None:
        if self.t_origin is not None:
            return self._grid_time(count - 1)
        i = self._entry_at(t_vsync)
        return self._vsync_t[i - 1] if i > 0 else None

    def states_at(
        self, t: NDArray[np.float64]
    ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.int64]]:
        """``state_at`` for many times [N] at once: (FrameCount, FrameTimestamp, FrameID), each [N]."""
        with self._lock:
            vt = np.asarray(self._vsync_t, dtype=np.float64)
            vid = np.asarray(self._vsync_id, dtype=np.int64)
        t = np.asarray(t, dtype=np.float64)
        if self.t_origin is not None:
            n = np.floor((t - self.t_origin) / self.period_s).astype(np.int64)
            count, ts = n, self.t_origin + n * self.period_s
            ok = np.ones(t.shape, bool)
            prev_t = self.t_origin + (n - 1) * self.period_s
            has_prev = ok
        else:
            i = np.searchsorted(vt, t, side="right") - 1
            ok = i >= 0
            count = np.where(ok, i + 1, 0)
            ts = np.where(ok, vt[np.clip(i, 0, None)] if vt.size else 0.0, 0.0)
            has_prev = ok & (i > 0)
            prev_t = vt[np.clip(i - 1, 0, None)] if vt.size else ts
        j = np.searchsorted(vt, ts, side="right") - 1
        jp = np.searchsorted(vt, prev_t, side="right") - 1
        settling = has_prev & (t - ts < self.id_settle_s)
        j = np.where(settling, jp, j)
        fid = np.where(ok & (j >= 0), vid[np.clip(j, 0, None)] if vid.size else 0, 0)
        return count.astype(np.int64), np.where(ok, ts, 0.0), fid.astype(np.int64)

    def frame_scanned_before(self, t: float) -> Scanned | None:
        """The frame the last vsync at or before ``t`` started (None: no frame yet): what the probe asks."""
        with self._lock:
            last = self._last_vsync(t)
            if last is None:
                return None
            i = self._entry_at(last[1])
            return Scanned(last[1], self._vsync_id[i], self._vsync_white[i]) if i >= 0 else None

    def close(self) -> None:
        """Nothing to free (a ``riftd.hil.panel.HilPanel``)."""
