"""`riftd view --replay --save F.rrd`: a replay served on a private socket, followed by the viewer as a
client, written as a Rerun recording; read back with Rerun's own reader (its catalog server and
dataframe query), the recording holds the pose, gyro, frame and status entities at exactly the counts
the viewer reports, the poses at no more than the pose rate allows, and unit quaternions."""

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
        r"(\d+) poses, (\d+) frames \((\d+) superseded\), (\d+) images, (\d+) latency matches, (\d+) status",
        line,
    )
    assert m, line
    poses, frames, superseded, images, _latency, statuses = (int(g) for g in m.groups())
    cols = _columns(out)
    quats = cols["/world/head:Transform3D:quaternion"]
    assert len(quats) == poses > 0
    assert len(cols["/imu/gyro/x:Scalars:scalars"]) == len(cols["/pose/yaw:Scalars:scalars"]) == poses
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
