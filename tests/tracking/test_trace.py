"""Trace CSV and the end-to-end path: synthetic DK2 capture of known motion -> ReplaySource -> Tracker
-> trace, compared with the capture's ground truth."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest
from riftd.drivers.dk2.replay import ReplaySource

from riftd.core import quat
from riftd.sim import dk2_capture as synth
from riftd.sim import motion as sy
from riftd.tracking import Tracker
from riftd.tracking.trace import HEADER, batches_from, read_trace, write_trace

from .helpers import still


def test_trace_one_line_per_sample_with_header(tmp_path: Path) -> None:
    s = still(250, gyro=(0.0, 1.0, 0.0))
    s["accel"][100] = np.nan  # a rejected channel still gives a line
    s["t_device_s"][200] = s["t_device_s"][199]  # a duplicate sample too
    path = tmp_path / "t.csv"
    trk = Tracker("6d")
    rows = write_trace([s[:120], s[120:120], s[120:]], trk, path)
    assert rows == 250
    lines = path.read_text().splitlines()
    assert lines[0] == HEADER and len(lines) == 251
    data = read_trace(path)
    assert np.array_equal(data[:, 0], np.round(s["t_device_s"], 6))
    assert np.all(np.abs(np.linalg.norm(data[:, 1:], axis=1) - 1) < 1e-8)
    assert np.allclose(data[-1, 1:], trk.orientation, atol=1e-8)
    assert np.allclose(data[200, 1:], data[199, 1:])  # the skipped duplicate repeats the estimate


def test_trace_to_file_object_and_bad_header(tmp_path: Path) -> None:
    buf = io.StringIO()
    assert write_trace([still(3)], Tracker(), buf) == 3
    assert buf.getvalue().startswith(HEADER + "\n")
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="not a riftd trace"):
        read_trace(bad)


@pytest.mark.parametrize("mode", ["6d", "9d"])
def test_end_to_end_synth_capture_replay_trace(tmp_path: Path, mode: str) -> None:
    cap = tmp_path / "demo.pcapng"
    res = synth.synth_capture(cap, "demo", 12.0, seed=5, double_every=7, stalls=((6.0, 0.08),))
    src = ReplaySource(cap, speed=0)
    src.open()
    trk = Tracker(mode, device=src.device)
    out = tmp_path / "trace.csv"
    rows = write_trace(batches_from(src), trk, out)
    src.close()
    data = read_trace(out)
    assert rows == len(data) == res.samples
    assert np.all(np.diff(data[:, 0]) > 0)
    k = np.rint(data[:, 0] * 1000).astype(int)
    q_true = res.truth.q[k]
    moving = data[:, 0] > 3.0  # after VQF's start-up
    incl = np.degrees(sy.inclination_error(data[:, 1:], q_true))[moving]
    total = np.degrees(quat.angle_between(data[:, 1:], q_true))[moving]
    assert math.sqrt(np.mean(incl**2)) < 1.5
    # 6D heading drifts with the capture's gyro bias until VQF has learnt it; 9D holds north
    assert math.sqrt(np.mean(total**2)) < (3.0 if mode == "6d" else 1.5)
    assert trk.counters["gaps"] >= 1  # the stall's dropped samples were bridged, not integrated as one step
