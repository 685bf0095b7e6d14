"""`riftd view --replay --save F.rrd`: a replay served on a private socket, followed by the viewer as a
client, written as a Rerun recording; read back with Rerun's own reader (its catalog server and
dataframe query), the recording holds the pose, IMU, fusion, frame and status entities at exactly the
counts the viewer reports (the IMU samples: every one the imu topic delivered, and with what it counted
as missed every one it had), the poses at no more than the pose rate allows, and unit quaternions."""

from __future__ import annotations

import itertools
import math
import re
from pathlib import Path

import numpy as np
import pytest

from riftd.cli.main import main

rr = pytest.importorskip("rerun", reason="the view extra (rerun-sdk) is not installed")
rr_server = pytest.importorskip("rerun.server")
pytest.importorskip("datafusion", reason="rerun's dataframe reader needs rerun-sdk[catalog]")


def _columns(path: Path) -> dict[str, list[object]]:
    """Every component column of the recording on the ``device`` timeline: its non-null rows."""
    with rr_server.Server(datasets={"view": [str(path)]}) as srv:
        client = srv.client()  # held: the query runs through it
        dataset = client.get_dataset("view")
        df = dataset.reader(index="device").to_pandas()
    return {str(c): [v for v in df[c] if v is not None] for c in df.columns if str(c).startswith("/")}


def _floats(cell: object) -> np.ndarray:
    """One dataframe cell (a list array of components) as a flat float vector."""
    return np.hstack([np.asarray(x, dtype=float).ravel() for x in np.asarray(cell, dtype=object).ravel()])


@pytest.mark.realtime
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_view_saves_a_replay_with_every_entity(
    isolated_env: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = isolated_env / "view.rrd"
    seconds, rate = 3.0, 30.0
    rc = main(
        [
            "view",
            "--replay",
            "--seconds",
            str(seconds),
            "--no-render",
            "--pose-rate",
            str(rate),
            "--save",
            str(out),
        ]
    )
    assert rc == 0
    line = capsys.readouterr().out
    m = re.search(
        r"(\d+) poses, (\d+) frames \((\d+) superseded\), (\d+) images, (\d+) latency matches, (\d+) status, "
        r"(\d+) imu samples \((\d+) missed of (\d+)\), (\d+) fusion states",
        line,
    )
    assert m, line
    poses, frames, superseded, images, _latency, statuses, imu, missed, offered, fusion = (
        int(g) for g in m.groups()
    )
    cols = _columns(out)
    quats = cols["/world/head:Transform3D:quaternion"]
    assert len(quats) == poses > 0
    omega = cols["/pose/angular_velocity/x:Scalars:scalars"]
    assert len(omega) == len(cols["/pose/yaw:Scalars:scalars"]) == poses
    q = np.array([_floats(v) for v in quats])
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    # the pose topic's token bucket: at most rate x T + 2 poses in T seconds, plus the one read at start
    assert poses <= rate * (seconds + 1.0) + 3
    idx = [float(_floats(v)[0]) for v in cols["/frames/index:Scalars:scalars"]]
    assert len(idx) == len(cols["/frames/rays:Scalars:scalars"]) == frames > 0
    assert all(b > a for a, b in itertools.pairwise(idx))
    assert superseded == sum(int(b - a) - 1 for a, b in itertools.pairwise(idx))
    assert frames + superseded <= math.ceil(seconds * 75) + 1  # never more frames than the replay made
    assert len(cols["/status/samples:Scalars:scalars"]) == statuses >= 1
    # every IMU sample the imu topic delivered, each channel on its own entity; with what it counted
    # as missed, every sample the replay fed since the viewer subscribed
    assert imu > 0 and imu + missed == offered
    for name in ("accel", "gyro", "mag"):
        for axis in "xyz":
            assert len(cols[f"/imu/{name}/{axis}:Scalars:scalars"]) == imu, (name, axis)
    temps = np.array([_floats(v)[0] for v in cols["/imu/temperature:Scalars:scalars"]])
    assert len(temps) == imu and np.all((temps > -40) & (temps < 100))
    accel = np.array([_floats(v)[0] for v in cols["/imu/accel/y:Scalars:scalars"]])
    assert np.all(np.isfinite(accel)) and 0 < np.median(np.abs(accel)) < 4 * 9.81
    samples = [float(_floats(v)[0]) for v in cols["/status/samples:Scalars:scalars"]]
    assert offered <= max(samples)  # the topic served no more than the replay fed
    assert (
        len(cols["/fusion/bias/x:Scalars:scalars"]) == len(cols["/fusion/rest:Scalars:scalars"]) == fusion > 0
    )
    bias = np.array([_floats(v)[0] for v in cols["/fusion/bias/z:Scalars:scalars"]])
    assert np.all(np.abs(bias) < 0.2)  # rad/s: a bias estimate, not a rate
    flags = {
        float(_floats(v)[0]) for f in ("rest", "mag_disturbed") for v in cols[f"/fusion/{f}:Scalars:scalars"]
    }
    assert flags <= {0.0, 1.0}
    assert images == 0  # rendering off: no snapshot to show
    assert "/world/head/model:Boxes3D:half_sizes" in _static_columns(out)


def _static_columns(path: Path) -> set[str]:
    with rr_server.Server(datasets={"view": [str(path)]}) as srv:
        client = srv.client()
        dataset = client.get_dataset("view")
        df = dataset.reader(index=None).to_pandas()
    return {str(c) for c in df.columns}


def test_headless_without_save_is_refused(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view"]) == 2
    assert "riftd view: error: no display for the Rerun viewer: use --save F.rrd" in capsys.readouterr().err
    assert main(["view", "--save", "x.rrd", "--pose-rate", "0"]) == 2
    assert "--pose-rate must be in (0, 1000] Hz" in capsys.readouterr().err


class FakeApi:
    """The one call the viewer makes besides subscribing: ``snapshot``, answered as the daemon does
    (a PNG path; error -32000 while rendering is off)."""

    def __init__(self, png: Path | None) -> None:
        self.png, self.calls = png, 0

    def call(self, method: str, /, **params: object) -> object:
        from riftd.api.client import RpcError

        assert method == "snapshot" and params == {"name": "riftd-view.png"}
        self.calls += 1
        if self.png is None:
            raise RpcError(-32000, "rendering is off")
        return {"path": str(self.png), "frame": 3}


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _frame(index: int, t: float, **extra: object) -> dict[str, object]:
    f: dict[str, object] = {"index": index, "t_display": t, "t_sample": t - 0.01, "prediction_s": 0.012}
    f.update({"rays": {"primary": 1000 + index}, "wall_ms": 5.0, "frame_ms": 6.0, "gpu_ms": 0.0})
    f.update(extra)
    return f


def test_viewer_logs_frames_latency_snapshots_and_socket_poses(tmp_path: Path) -> None:
    from PIL import Image

    from riftd.cli.viewer import Viewer, log_headset_model

    png = tmp_path / "snap.png"
    Image.new("RGB", (8, 4), (10, 200, 30)).save(png)
    out = tmp_path / "unit.rrd"
    rec = rr.RecordingStream("riftd-test")
    rec.save(str(out))
    log_headset_model(rec)
    clock = Clock()
    api = FakeApi(png)
    v = Viewer(rec, api, None, image_every_s=1.0, clock=clock)
    v.step({"method": "pose", "params": {"t": 1.0, "q": [1, 0, 0, 0], "angular_velocity": [0.1, 0, 0]}})
    v.step({"method": "pose", "params": {"t": 1.0, "q": [1, 0, 0, 0], "angular_velocity": [0.1, 0, 0]}})
    v.step({"method": "pose", "params": {"t": 1.1, "q": [0, 1, 0, 0], "angular_velocity": "bad"}})
    v.step({"method": "frame", "params": _frame(5, 1.02)})
    v.step({"method": "frame", "params": _frame(8, 1.06, gpu_ms=2.5, latency={"motion_to_photon_ms": 21.0})})
    v.step({"method": "frame", "params": _frame(7, 1.05)})  # older than one logged: ignored
    clock.t = 1.5
    v.step({"method": "status", "params": {"t_device": 1.1, "samples": 1100, "state": "ended"}})
    rec.flush()
    c = v.counts
    assert (c.poses, c.frames, c.dropped_frames, c.latency, c.images, c.statuses) == (1, 2, 2, 1, 1, 1)
    assert v.ended and api.calls == 1
    cols = _columns(out)
    assert len(cols["/frames/rays:Scalars:scalars"]) == 2
    assert len(cols["/frames/gpu_ms:Scalars:scalars"]) == 1  # 0 ms: the driver cannot time it
    assert [float(_floats(v)[0]) for v in cols["/latency/motion_to_photon_ms:Scalars:scalars"]] == [21.0]
    assert len(cols["/frames/image:EncodedImage:blob"]) == 1
    assert len(cols["/world/head:Transform3D:quaternion"]) == 1
    assert len(cols["/status/state:TextLog:text"]) == 1


def _imu_msg(seq: int, t0: float, n: int, fusion_t: float | None, missed: int = 0) -> dict[str, object]:
    k = range(n)
    p: dict[str, object] = {"seq": seq, "n": n, "missed": missed, "t_device_s": [t0 + i * 1e-3 for i in k]}
    p.update({"accel": [[0.0, 9.8, float(i)] for i in k], "gyro": [[0.01, 0.0, 0.0]] * n})
    p.update({"mag": [[0.2, 0.1, 0.4]] * n, "temperature_c": [31.0] * n, "sample_count": list(k)})
    if fusion_t is not None:
        p["fusion"] = {"t": fusion_t, "bias": [0.001, 0.0, -0.002], "rest": True, "mag_disturbed": False}
    return {"method": "imu", "params": p}


def test_viewer_logs_every_imu_sample_and_each_new_fusion_state(tmp_path: Path) -> None:
    from riftd.cli.viewer import Viewer

    out = tmp_path / "imu.rrd"
    rec = rr.RecordingStream("riftd-test")
    rec.save(str(out))
    v = Viewer(rec, FakeApi(None), None, image_every_s=0.0)
    v.step(_imu_msg(0, 1.0, 5, 1.004))
    v.step(
        _imu_msg(7, 1.007, 3, 1.004, missed=2)
    )  # the same fusion state again: logged once; 2 samples missed
    bad = _imu_msg(10, 1.01, 4, 1.02)
    params = bad["params"]
    assert isinstance(params, dict)
    params["accel"] = [[0.0, 9.8]] * 4  # wrong shape: not logged, counted
    v.step(bad)
    rec.flush()
    c = v.counts
    assert (c.imu_samples, c.imu_missed, c.imu_offered, c.imu_bad, c.fusion) == (8, 2, 10, 1, 1)
    cols = _columns(out)
    for name in ("accel", "gyro", "mag"):
        for axis in "xyz":
            assert len(cols[f"/imu/{name}/{axis}:Scalars:scalars"]) == 8
    assert [float(_floats(x)[0]) for x in cols["/imu/accel/z:Scalars:scalars"]] == [0, 1, 2, 3, 4, 0, 1, 2]
    assert len(cols["/imu/temperature:Scalars:scalars"]) == 8
    assert [float(_floats(x)[0]) for x in cols["/fusion/bias/z:Scalars:scalars"]] == [-0.002]
    assert [float(_floats(x)[0]) for x in cols["/fusion/rest:Scalars:scalars"]] == [1.0]
    assert [float(_floats(x)[0]) for x in cols["/fusion/gyro_saturated:Scalars:scalars"]] == [0.0]
