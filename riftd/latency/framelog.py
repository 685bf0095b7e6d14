"""The frame log: riftd's presented frames beside a recording, one JSON object per line.

It is what lets ``riftd replay CAPTURE --latency-report`` match a live run's frames to the FrameIDs the
capture holds, offline, with the same code as live.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TypedDict

from riftd.core.contracts import JsonObject


@dataclass
class PresentedFrame:
    """What riftd knows about one presented frame (host times on the link's clock, NaN when unknown)."""

    index: int
    t_imu_device_s: float  # device time of the newest IMU sample that fed the frame's pose
    t_pose_host_s: float = math.nan  # the pose was read (late latch)
    t_dispatch_host_s: float = math.nan  # the raycast was dispatched
    t_present_host_s: float = math.nan  # the swap returned
    presented: bool = True

    @property
    def frame_id(self) -> int:
        return self.index % 256

    def as_dict(self) -> JsonObject:
        """The record as a frame log line (non-finite times as null)."""

        def num(v: float) -> float | None:
            return v if math.isfinite(v) else None

        return {
            "index": self.index,
            "frame_id": self.frame_id,
            "t_imu_device_s": num(self.t_imu_device_s),
            "t_pose_host_s": num(self.t_pose_host_s),
            "t_dispatch_host_s": num(self.t_dispatch_host_s),
            "t_present_host_s": num(self.t_present_host_s),
            "presented": self.presented,
        }


FRAME_LOG_VERSION = 1


def frame_log_path(capture_path: str | Path) -> Path:
    """``run.pcapng`` (or ``run.pcapng.gz``, ``run.pcap``) -> ``run.frames.jsonl`` beside it."""
    p = Path(capture_path)
    name = p.name
    for suffix in (".pcapng.gz", ".pcap.gz", ".pcapng", ".pcap", ".gz"):
        if name.endswith(suffix):
            name = name[: -len(suffix)]
            break
    return p.with_name(name + ".frames.jsonl")


class FrameLogWriter:
    """Writes riftd's frame records beside a recording, one JSON object per line.

    Line 1 is a header ``{"riftd_frame_log": 1, ...}``; every further line is ``PresentedFrame.as_dict()``.
    The header's ``capture_clock_offset_s`` (default 0) is what the recording adds to the link clock
    (``CaptureWriter(clock_offset_s=...)``), so that the offline analysis can line the two up.
    Host times are on the link's clock (the same clock as the reports' ``t_host_s``), device times on the
    stream's device timeline, which starts at the recording's first sample because ``record_to`` starts
    with the link (so replaying the capture reproduces the same device times).
    """

    def __init__(self, path: str | Path, meta: Mapping[str, object] | None = None) -> None:
        self.path = Path(path)
        try:
            self._f = self.path.open("w", encoding="utf-8")
        except OSError as exc:
            raise OSError(f"cannot write the frame log {self.path}: {exc.strerror or exc}") from exc
        header: JsonObject = {
            "riftd_frame_log": FRAME_LOG_VERSION,
            "fields": list(PresentedFrame(0, 0.0).as_dict()),
        }
        header.update(meta or {})
        self._f.write(json.dumps(header) + "\n")
        self.written = 0

    def write(self, frame: PresentedFrame) -> None:
        self._f.write(json.dumps(frame.as_dict()) + "\n")
        self.written += 1

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> FrameLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FrameLogError(ValueError):
    """A frame log that cannot be read at all (a bad line is counted, not raised)."""


class FrameLogProblems(TypedDict):
    """What ``read_frame_log`` found besides the frames."""

    bad_lines: int
    bad_line_examples: list[str]  # the first few, each "PATH:LINE: why"
    header: JsonObject


def _host_time(d: Mapping[str, object], key: str) -> float:
    """A host time field: NaN when null or absent."""
    v = d.get(key)
    if v is None:
        return math.nan
    if not isinstance(v, int | float | str):
        raise TypeError(f"{key} is not a number")
    return float(v)


def read_frame_log(path: str | Path) -> tuple[list[PresentedFrame], FrameLogProblems]:
    """Frame records from a frame log, plus what was wrong with it (bad lines are counted with line
    numbers)."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise FrameLogError(f"cannot read the frame log {path}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise FrameLogError(f"{path}: not a text frame log ({exc})") from exc
    if not lines:
        raise FrameLogError(f"{path}: empty frame log (no header)")
    try:
        header = json.loads(lines[0])
    except json.JSONDecodeError as exc:
        raise FrameLogError(f"{path}:1: header is not JSON ({exc.msg})") from exc
    if not isinstance(header, dict) or header.get("riftd_frame_log") != FRAME_LOG_VERSION:
        raise FrameLogError(f"{path}:1: not a riftd frame log (version {FRAME_LOG_VERSION} header expected)")
    frames: list[PresentedFrame] = []
    bad: list[str] = []
    last = -1
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            if not isinstance(d, dict):
                raise TypeError("not a JSON object")
            idx = int(d["index"])
            t_imu = d["t_imu_device_s"]
            if t_imu is None or not math.isfinite(float(t_imu)):
                raise ValueError("t_imu_device_s missing")
            if idx <= last:
                raise ValueError(f"index {idx} not after {last}")
            frames.append(
                PresentedFrame(
                    idx,
                    float(t_imu),
                    _host_time(d, "t_pose_host_s"),
                    _host_time(d, "t_dispatch_host_s"),
                    _host_time(d, "t_present_host_s"),
                    bool(d.get("presented", True)),
                )
            )
            last = idx
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            bad.append(f"{path}:{n}: {exc}")
    return frames, {"bad_lines": len(bad), "bad_line_examples": bad[:5], "header": header}
