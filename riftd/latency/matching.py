"""Matching vsync FrameIDs back to the frames riftd presented."""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from riftd.latency.clock import ClockEstimator
from riftd.latency.framelog import PresentedFrame
from riftd.latency.panel import ScanTiming

MATCH_DTYPE = np.dtype(
    [
        ("index", "i8"),  # riftd frame index
        ("frame_count", "i8"),  # the vsync that first scanned it out
        ("t_vsync_device_s", "f8"),
        ("imu_to_vsync_s", "f8"),  # device clock only: exact
        ("imu_to_midscan_s", "f8"),  # + vsync to the middle of the scan-out
        ("imu_to_pose_s", "f8"),  # host times mapped to the device clock (NaN until the clock is known)
        ("pose_to_dispatch_s", "f8"),  # host clock only
        ("dispatch_to_present_s", "f8"),  # host clock only
        ("present_to_vsync_s", "f8"),  # mapped: the display's own queue + scan-out delay
        ("pose_to_midscan_s", "f8"),  # mapped: what the pose prediction must look ahead past the pose read
        ("vsyncs_shown", "i4"),  # how many vsyncs the frame stayed on the panel (> 1: riftd missed one)
        # Host times behind the mapped stages, kept so that a later, better clock fit can map them again.
        ("t_pose_host_s", "f8"),
        ("t_present_host_s", "f8"),
        ("clock_epoch", "i4"),  # which clock fit measured it (a reconnect starts a new one)
    ]
)


#: MATCH_DTYPE records: [N], or one 0-d row (``row["index"]``).
MatchRows = NDArray[np.void]
#: VSYNC_DTYPE records (``riftd.latency.vsync``), [N].
VsyncRows = NDArray[np.void]


def map_stages(rows: MatchRows, clock: ClockEstimator, mid_scan_s: float) -> None:
    """Fill the stages that need the host clock mapped to the device clock, in place (0-d or 1-d rows)."""
    to_dev = clock.to_device
    t_pose = np.asarray(to_dev(rows["t_pose_host_s"]), dtype=float)  # NaN in, NaN out
    t_present = np.asarray(to_dev(rows["t_present_host_s"]), dtype=float)
    rows["imu_to_pose_s"] = t_pose - (rows["t_vsync_device_s"] - rows["imu_to_vsync_s"])
    rows["present_to_vsync_s"] = rows["t_vsync_device_s"] - t_present
    rows["pose_to_midscan_s"] = rows["t_vsync_device_s"] + mid_scan_s - t_pose


@dataclass
class MatchCounters:
    """What the matcher saw besides the matches (the socket API's ``latency.counters``)."""

    matched: int = 0
    repeated_vsyncs: int = 0  # a vsync showed the same FrameID as the one before: no new frame ready
    unmatched_vsyncs: int = 0  # FrameID of no known frame (ReadPixel off, another program drew, stale)
    frames_not_shown: int = 0  # frames replaced before any vsync scanned them out
    frames_dropped_unmatched: int = 0  # frames no vsync showed within max_age_s (no FrameID stream?)
    ambiguous_matches: int = 0  # frame first seen right after unreported vsyncs: its start is unknown

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class FrameMatcher:
    """Match vsync FrameIDs to frame records.

    For a vsync with FrameID g at device time t_v, the frame is the newest record with ``index % 256 == g``
    whose IMU sample is older than t_v (a frame cannot be on the panel before its pose existed) and, once
    the clock is known, that was presented no later than t_v (+ ``slack_s`` for clock error). Frame indices
    only grow and the 8-bit id recurs every 256 frames (3.4 s at 75 Hz), so the newest candidate is right
    while the latency stays under that; ``max_age_s`` bounds it. A vsync whose FrameID equals the previous
    vsync's is a repeat (the frame stays on; riftd was late) and adds to that frame's ``vsyncs_shown``.
    """

    def __init__(
        self,
        timing: ScanTiming | None = None,
        clock: ClockEstimator | None = None,
        max_age_s: float = 1.0,
        slack_s: float = 2e-3,
        max_pending_frames: int = 2048,
        max_pending_vsyncs: int = 1024,
        clock_epoch: int = 0,
    ) -> None:
        self.clock_epoch = int(clock_epoch)
        self.timing = timing or ScanTiming()
        self.clock = clock or ClockEstimator()
        self.max_age_s = float(max_age_s)
        self.slack_s = float(slack_s)
        self._frames: collections.deque[PresentedFrame] = collections.deque(maxlen=None)
        self._max_pending_frames = int(max_pending_frames)
        self._vsyncs: collections.deque[tuple[int, float, int, int]] = collections.deque()
        self._max_pending_vsyncs = int(max_pending_vsyncs)
        self._last_vsync_id: int | None = None
        self._last_match_row: MatchRows | None = None  # 0-d row, updated in place
        self._last_index = -1
        self.counters = MatchCounters()

    def add_frame(self, frame: PresentedFrame) -> list[MatchRows]:
        """A presented frame (indices strictly increasing); returns the rows it let match (0-d each)."""
        if frame.index <= self._last_index:
            raise ValueError(f"frame index {frame.index} is not after {self._last_index}")
        self._last_index = frame.index
        self._frames.append(frame)
        while len(self._frames) > self._max_pending_frames:
            self._frames.popleft()
            self.counters.frames_dropped_unmatched += 1
        return self._process()

    def add_vsyncs(self, vsyncs: VsyncRows) -> list[MatchRows]:
        """Vsyncs in order (VSYNC_DTYPE, or without ``unreported_before``); returns the rows they matched."""
        for v in vsyncs:
            gap = int(v["unreported_before"]) if "unreported_before" in (vsyncs.dtype.names or ()) else 0
            self._vsyncs.append(
                (int(v["frame_count"]), float(v["t_vsync_device_s"]), int(v["frame_id"]), gap)
            )
        while len(self._vsyncs) > self._max_pending_vsyncs:
            self._vsyncs.popleft()
            self.counters.unmatched_vsyncs += 1
        return self._process()

    def _process(self) -> list[MatchRows]:
        """Matched rows (0-d MATCH_DTYPE arrays), in vsync order."""
        out: list[MatchRows] = []
        while self._vsyncs:
            count, t_v, fid, gap = self._vsyncs[0]
            self._prune(t_v)
            if fid == self._last_vsync_id and self._last_match_row is not None:
                # The matched frame is still on. (After an unmatched vsync the same id is searched again:
                # the stale pre-vsync FrameID of a fresh stream must not hide the first real frame.)
                self._vsyncs.popleft()
                self.counters.repeated_vsyncs += 1
                self._last_match_row["vsyncs_shown"] += 1
                continue
            cand = self._candidate(fid, t_v)
            if cand is None:
                newest = self._frames[-1].t_imu_device_s if self._frames else -math.inf
                if newest > t_v or not self._frames_can_still_come(t_v):
                    # No later frame can have been on the panel at t_v: nobody's FrameID (or a stale one).
                    self._vsyncs.popleft()
                    self.counters.unmatched_vsyncs += 1
                    self._last_vsync_id = fid
                    self._last_match_row = None
                    continue
                break  # the frame record may not be in yet (render thread behind the reader): wait
            self._vsyncs.popleft()
            self._last_vsync_id = fid
            # Frames older than the match never reached the panel.
            while self._frames and self._frames[0].index < cand.index:
                self._frames.popleft()
                self.counters.frames_not_shown += 1
            self._frames.popleft()
            row = self._measure(cand, count, t_v)
            self._last_match_row = row
            if gap:
                # The reader lost every report of the vsync(s) before this one: the frame may have started
                # there, so its latency is unknown (it could be a period too long). Count, do not measure.
                self.counters.ambiguous_matches += 1
                continue
            out.append(row)
            self.counters.matched += 1
        return out

    def _frames_can_still_come(self, t_v: float) -> bool:
        # With no frames at all we cannot tell; give up once the vsync is older than max_age_s.
        return not self._frames or (self._frames[-1].t_imu_device_s > t_v - self.max_age_s)

    def _candidate(self, fid: int, t_v: float) -> PresentedFrame | None:
        # Frames are in time order: the scan stops at the first one older than max_age_s, so it covers
        # about a second of frames whatever the backlog (a FrameID that never matches costs little).
        for f in reversed(self._frames):
            if t_v - f.t_imu_device_s > self.max_age_s:
                return None
            if f.frame_id != fid or not f.presented or f.t_imu_device_s >= t_v:
                continue
            if self.clock.ready and math.isfinite(f.t_present_host_s):
                if self.clock.to_device(f.t_present_host_s) > t_v + self.slack_s:
                    continue
            return f
        return None

    def _prune(self, t_v: float) -> None:
        """Frames too old for this vsync are too old for every later one: they were never scanned out
        (or their FrameIDs never came back)."""
        while self._frames and t_v - self._frames[0].t_imu_device_s > self.max_age_s:
            self._frames.popleft()
            self.counters.frames_dropped_unmatched += 1

    def _measure(self, f: PresentedFrame, count: int, t_v: float) -> MatchRows:
        row = np.zeros((), MATCH_DTYPE)
        imu_to_vsync = t_v - f.t_imu_device_s
        row["index"] = f.index
        row["frame_count"] = count
        row["t_vsync_device_s"] = t_v
        row["imu_to_vsync_s"] = imu_to_vsync
        row["imu_to_midscan_s"] = imu_to_vsync + self.timing.mid_scan_s
        row["pose_to_dispatch_s"] = f.t_dispatch_host_s - f.t_pose_host_s
        row["dispatch_to_present_s"] = f.t_present_host_s - f.t_dispatch_host_s
        row["vsyncs_shown"] = 1
        row["t_pose_host_s"] = f.t_pose_host_s if math.isfinite(f.t_pose_host_s) else math.nan
        row["t_present_host_s"] = f.t_present_host_s if math.isfinite(f.t_present_host_s) else math.nan
        row["clock_epoch"] = self.clock_epoch
        map_stages(row, self.clock, self.timing.mid_scan_s)
        return row

    def remapped(self, rows: MatchRows) -> MatchRows:
        """``rows`` with their mapped stages measured again by the current clock fit, where it covers them.

        A frame matched in the first second was mapped by a fit from a few minima, late by the queueing
        of whatever reports arrived then (a loaded machine delays all of them); the fit now knows better.
        Rows outside the fit's window (the clock may have drifted since) or from before a reconnect keep
        the figures they were measured with.
        """
        span = self.clock.span()
        if span is None or rows.size == 0:
            return rows
        out = rows.copy()
        mine = (out["clock_epoch"] == self.clock_epoch) & (out["t_vsync_device_s"] >= span[0])
        if np.any(mine):
            sub = out[mine]
            map_stages(sub, self.clock, self.timing.mid_scan_s)
            out[mine] = sub
        return out
