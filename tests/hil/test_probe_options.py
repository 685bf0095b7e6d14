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
