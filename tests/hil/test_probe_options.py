"""`riftd hil --probe URL` with a real headset: the options that place the probe patch, and the refusals
that come before anything is connected (no display server, a patch outside the frame)."""

from __future__ import annotations

import pytest

from .conftest import HERE

FLASH = str(HERE / "flash.toml")


def _refused(hil, tmp_path, *args):
    rc, _out, err, rep = hil(tmp_path / "run", FLASH, "--rig", "grbl:/dev/null", *args)
    assert rc == 2 and rep is None, err
    return err


def test_no_display_server_is_refused_naming_the_variables(hil, tmp_path, monkeypatch):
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
    ],
)
def test_patch_options_are_checked_before_the_run(hil, tmp_path, monkeypatch, args, words):
    monkeypatch.setenv("DISPLAY", ":99")  # a display server is named (none is needed to refuse these)
    err = _refused(hil, tmp_path, *args)
    assert all(w in err for w in words), err


def test_a_closed_window_stops_the_run_with_the_reason(tmp_path):
    """The presenter thread turns a closed window into the run's failure and still closes the panel."""
    import time

    from riftd.hil.panel import PanelClosed
    from riftd.hil.recorder import RunRecorder
    from riftd.hil.runner import _PanelThread, _State

    class ClosedWindow:
        period_s = 0.005
        closed = False

        def present(self, t, frame_id, white):
            raise PanelClosed("the presenter window was closed")

        def close(self):
            self.closed = True

    state = _State()
    state.latest = (0.0, 0.0, 0.0)  # a sample exists: the thread presents at once
    panel = ClosedWindow()
    rec = RunRecorder(tmp_path)
    latency = {"trigger": "timer", "period_s": 0.1, "white_frames": 2, "threshold_dps": 40}
    thread = _PanelThread(lambda: panel, time.monotonic, latency, rec, state)
    thread.wait_open(5.0)
    thread.thread.join(5.0)
    rec.close()
    assert not thread.thread.is_alive() and panel.closed
    assert state.stop.is_set() and state.failure == "the presenter window was closed: no more latency frames"
