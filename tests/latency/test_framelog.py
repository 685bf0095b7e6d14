"""The frame log: written and read back, bad lines counted with their line numbers, unreadable logs refused."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from riftd.latency import FrameLogError, FrameLogWriter, PresentedFrame, frame_log_path, read_frame_log


def test_frame_log_round_trip_and_bad_lines(tmp_path: Path) -> None:
    assert frame_log_path("/x/run.pcapng").name == "run.frames.jsonl"
    assert frame_log_path("/x/run.pcapng.gz").name == "run.frames.jsonl"
    path = tmp_path / "run.frames.jsonl"
    with FrameLogWriter(path, {"display": "test"}) as w:
        w.write(PresentedFrame(0, 0.5, 1.0, 1.1, 1.2))
        w.write(PresentedFrame(1, 0.6, math.nan, math.nan, math.nan, presented=False))
    with path.open("a") as f:
        f.write("{not json\n")
        f.write(json.dumps({"index": 1, "t_imu_device_s": 0.7}) + "\n")  # index not increasing
        f.write(json.dumps({"index": 2, "t_imu_device_s": 0.8}) + "\n")
    frames, problems = read_frame_log(path)
    assert [f.index for f in frames] == [0, 1, 2]
    assert (
        frames[0].t_present_host_s == 1.2 and math.isnan(frames[1].t_pose_host_s) and not frames[1].presented
    )
    assert problems["bad_lines"] == 2
    assert ":4:" in problems["bad_line_examples"][0] and ":5:" in problems["bad_line_examples"][1]
    (tmp_path / "bad.jsonl").write_text('{"something": 1}\n')
    with pytest.raises(FrameLogError, match=r"bad\.jsonl:1"):
        read_frame_log(tmp_path / "bad.jsonl")
    (tmp_path / "empty.jsonl").write_text("")
    with pytest.raises(FrameLogError, match="empty"):
        read_frame_log(tmp_path / "empty.jsonl")
