"""BROAD accuracy smoke test (a trial subset), BROAD's metric, and the benchmark's own measuring code,
which rests on it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from riftd.drivers.dk2.replay import ReplaySource

from riftd.cli.bench import fusion_accuracy, fusion_prediction, fusion_replay
from riftd.sim import motion as sy
from riftd.tracking import Tracker, frames
from riftd.tracking import evaluation as ev
from riftd.tracking.trace import batches_from, read_trace, write_trace


def _score(broad_dir: Path, trial: str, mode: str, stop: int = 12000) -> dict[str, float]:
    tr = ev.load_broad(broad_dir / f"{trial}.hdf5")
    trk = Tracker(mode, rate_hz=tr.rate_hz)
    q = trk.process(ev.to_head_samples(tr, stop))
    return ev.broad_errors(
        ev.enu_sensor_from_world_head(q), tr.q_ref[:stop], tr.movement[:stop], mode == "6d"
    )


def test_broad_subset_accuracy(broad_dir: Path) -> None:
    e6 = _score(broad_dir, "02_undisturbed_slow_rotation_B", "6d")
    assert e6["n"] > 100 and e6["total"] < 1.0 and e6["inclination"] < 1.0
    e9 = _score(broad_dir, "07_undisturbed_fast_rotation_B", "9d")
    assert e9["total"] < 3.5 and e9["inclination"] < 2.0


def test_broad_frame_mistake_would_show(broad_dir: Path) -> None:
    """The metric and mounting are sharp: skipping the head-mounting rotation gives ~90° errors."""
    tr = ev.load_broad(broad_dir / "02_undisturbed_slow_rotation_B.hdf5")
    stop = 14000  # movement starts at sample 11449
    q = Tracker("6d", rate_hz=tr.rate_hz).process(ev.to_head_samples(tr, stop))
    wrong = frames.enu_from_world(q)  # forgot ⊗ Q_HEAD_FROM_SENSOR
    e = ev.broad_errors(wrong, tr.q_ref[:stop], tr.movement[:stop], True)
    assert e["total"] > 45.0


def test_broad_metric_on_known_errors() -> None:
    q_ref = np.tile(np.array([1.0, 0, 0, 0]), (100, 1))
    yaw = np.tile(
        np.array([math.cos(0.05), 0, 0, math.sin(0.05)]), (100, 1)
    )  # 0.1 rad about ENU z: heading only
    e = ev.broad_errors(yaw, q_ref, np.ones(100, bool), remove_heading=False)
    assert math.isclose(e["total"], math.degrees(0.1)) and math.isclose(e["heading"], math.degrees(0.1))
    assert e["inclination"] < 1e-6
    assert ev.broad_errors(yaw, q_ref, np.ones(100, bool), remove_heading=True)["total"] < 1e-6
    tilt = np.tile(np.array([math.cos(0.05), math.sin(0.05), 0, 0]), (100, 1))
    assert math.isclose(
        ev.broad_errors(tilt, q_ref, np.ones(100, bool), False)["inclination"], math.degrees(0.1)
    )


def test_prediction_error_harness_exact_for_constant_rate() -> None:
    w = np.tile(np.array([0.0, 3.0, 0.0]), (400, 1))
    res = fusion_prediction.prediction_errors(w, 1000.0, np.ones(400, bool), [0, 10, 50])
    assert res["horizon_ms"] == [0.0, 10.0, 50.0]
    assert max(res["constant_velocity"]) < 1e-9 and max(res["constant_acceleration"]) < 1e-9
    assert math.isclose(res["none"][2], math.degrees(3.0 * 0.05), rel_tol=1e-9)


def test_extreme_case_metrics_flag_failures() -> None:
    stream = sy.extreme_case("nan_gyro")
    n = len(stream.samples)
    good = fusion_accuracy.case_metrics(stream.q_true[stream.samples["sample_count"]], stream)
    assert good["survived"] and good["recovery_s"] == 0.0
    bad_q = stream.q_true.copy()
    bad_q[n // 2 :] = np.nan
    bad = fusion_accuracy.case_metrics(bad_q, stream)
    assert not bad["survived"] and bad["recovery_s"] is None


def test_broad_motion_through_dk2_capture_and_replay(broad_dir: Path, tmp_path: Path) -> None:
    """The acceptance path on a BROAD subset: real motion as a 1 kHz DK2 capture -> ReplaySource
    -> Tracker -> trace; inclination < 1.5° and heading (after offset) < 5° against the optical truth."""
    tr = ev.load_broad(broad_dir / "07_undisturbed_fast_rotation_B.hdf5")
    stop = 14000
    tr = ev.Trial(
        tr.name, tr.rate_hz, tr.gyr[:stop], tr.acc[:stop], tr.mag[:stop], tr.q_ref[:stop], tr.movement[:stop]
    )
    cap = tmp_path / "broad07.pcapng"
    truth = fusion_replay.broad_to_capture(tr, cap)
    src = ReplaySource(cap, speed=0)
    src.open()
    trk = Tracker("6d", device=src.device)
    rows = write_trace(batches_from(src), trk, tmp_path / "t.csv")
    src.close()
    data = read_trace(tmp_path / "t.csv")
    assert rows == len(truth["t"]) and trk.counters["fused"] == rows
    idx = np.rint(data[:, 0] * 1000).astype(int)
    e = ev.broad_errors(
        ev.enu_sensor_from_world_head(data[:, 1:]), truth["q_ref"][idx], truth["movement"][idx], True
    )
    assert e["n"] > 10000
    assert e["inclination"] < 1.5 and e["heading"] < 5.0
