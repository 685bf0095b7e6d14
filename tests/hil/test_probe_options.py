"""`riftd hil --probe URL` with a real headset: the options that place the probe patch, and the refusals
that come before anything is connected (no display server, a patch outside the frame)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from .conftest import HERE, HilRun

FLASH = str(HERE / "flash.toml")


def _refused(hil: HilRun, tmp_path: Path, *args: str) -> str:
    rc, _out, err, rep = hil(tmp_path / "run", FLASH, "--rig", "grbl:/dev/null", *args)
    assert rc == 2 and rep is None, err
    return err


def test_no_display_server_is_refused_naming_the_variables(
    hil: HilRun, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    err = _refused(hil, tmp_path, "--probe", "/dev/ttyACM0")
    assert "$DISPLAY" in err and "$WAYLAND_DISPLAY" in err and "DK2's monitor" in err


@pytest.mark.parametrize(
    "args, words",
    [
        (["--probe", "/dev/ttyACM0", "--probe-patch", "px:1900,540"], ["does not fit"]),
        (["--probe", "/dev/ttyACM0", "--probe-patch", "centre"], ["left, right, px:X,Y or frac:X,Y"]),
        (["--probe", "/dev/ttyACM0", "--probe-patch-px", "0"], ["size"]),
        (["--probe", "/dev/ttyACM0", "--display", "none"], ["--display none"]),
        (["--probe", "sim"], ["needs --headset sim"]),
        (["--display", "window"], ["need --probe URL"]),
        (["--headset", "sim", "--probe", "sim", "--probe-patch", "right"], ["need --probe URL"]),
        (["--headset", "sim", "--sim-mount-rpy-deg", "1,2"], ["three numbers R,P,Y"]),
        (["--sim-delay-ms", "5"], ["--sim-* options need --headset sim"]),
    ],
)
def test_patch_options_are_checked_before_the_run(
    hil: HilRun, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, args: list[str], words: list[str]
) -> None:
    monkeypatch.setenv("DISPLAY", ":99")  # a display server is named (none is needed to refuse these)
    err = _refused(hil, tmp_path, *args)
    assert all(w in err for w in words), err


class ClosedWindow:
    """A HilPanel whose window was closed before the first frame."""

    period_s = 0.005

    def __init__(self) -> None:
        self.closed = False

    def present(self, t: float, frame_id: int, white: bool) -> float:
        from riftd.hil.panel import PanelClosed

        raise PanelClosed("the presenter window was closed")

    def close(self) -> None:
        self.closed = True


def test_a_closed_window_stops_the_run_with_the_reason(tmp_path: Path) -> None:
    """The presenter thread turns a closed window into the run's failure and still closes the panel."""
    from riftd.hil.presenter import PresenterThread
    from riftd.hil.profile import LatencyTrigger
    from riftd.hil.recorder import RunRecorder
    from riftd.hil.run_state import RunState

    state = RunState()
    state.latest = (0.0, 0.0, 0.0)  # a sample exists: the thread presents at once
    panel = ClosedWindow()
    rec = RunRecorder(tmp_path)
    latency = LatencyTrigger("timer", threshold_dps=40, period_s=0.1, white_frames=2)
    thread = PresenterThread(lambda: panel, time.monotonic, latency, rec, state)
    thread.wait_open(5.0)
    thread.thread.join(5.0)
    rec.close()
    assert not thread.thread.is_alive() and panel.closed
    assert state.stop.is_set() and state.failure == "the presenter window was closed: no more latency frames"
