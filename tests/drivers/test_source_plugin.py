"""A source registered from outside (the toy ``sine:``) runs through `riftd replay` and `riftd run`
unchanged: same pipeline, same trace, and the traced yaw follows the known rotation."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from riftd.cli.main import main

#: ``sine_truth(t, amp_dps, freq_hz)``: the yaw (deg) the toy source has turned by at times ``t``.
SineTruth = Callable[[NDArray[np.float64], float, float], NDArray[np.float64]]


def _yaw_deg(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Yaw about world +Y of (w, x, y, z) orientations (positive turns the head left)."""
    w, x, y, z = q.T
    yaw: NDArray[np.float64] = np.degrees(np.arctan2(2 * (w * y + x * z), 1 - 2 * (x * x + y * y)))
    return yaw


def test_replay_traces_a_registered_source(
    sine_scheme: object, sine_truth: SineTruth, isolated_env: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from riftd.tracking.trace import read_trace

    trace = isolated_env / "sine.csv"
    rc = main(["replay", "sine:?seconds=2&amp=90&freq=0.5", "--speed", "0", "--trace", str(trace)])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "riftd replay sine:?seconds=2&amp=90&freq=0.5: samples 2000" in out
    tr = read_trace(trace)
    assert len(tr) == 2000
    np.testing.assert_allclose(np.linalg.norm(tr[:, 1:], axis=1), 1.0, atol=1e-9)
    truth = sine_truth(tr[:, 0] + 1e-3, 90.0, 0.5)  # the estimate after sample k covers its step
    err = np.abs(_yaw_deg(tr[:, 1:]) - truth)
    assert truth.max() > 55  # the head really turned (57.3 deg at the top)
    assert err.max() < 1.0, f"yaw off by up to {err.max():.3f} deg"


def test_unknown_scheme_is_a_user_error(isolated_env: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", "sine:?seconds=1", "--speed", "0", "--no-render"]) == 2
    err = capsys.readouterr().err
    assert "unknown source scheme 'sine'" in err and "dk2:" in err and "replay:" in err


@pytest.mark.timeout(60)
def test_run_takes_the_source_spec(
    sine_scheme: object, isolated_env: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sock = isolated_env / "run" / "riftd.sock"
    argv = ["run", "--source", "sine:?seconds=10", "--no-render", "--display", "none", "--socket", str(sock)]
    rc = main([*argv, "--frames", "3"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    m = re.search(r"riftd run: samples (\d+) \(dropped by the device link 0", cap.out)
    assert m and 0 < int(m.group(1)) < 10000, cap.out
    assert not sock.exists()  # served, then cleaned up


def test_run_refuses_a_bad_source(isolated_env: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--source", "serail:/dev/ttyUSB0", "--no-render"]) == 2
    assert "known schemes: dk2:, replay:" in capsys.readouterr().err
    assert main(["run", "--source", "dk2:", "--device", "/dev/hidraw0", "--no-render"]) == 2
    assert "not both" in capsys.readouterr().err
