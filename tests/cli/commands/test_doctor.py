"""`riftd doctor` on fake hardware (no headset, ready, permission problem, look-alike, no GL) and for real."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from riftd.drivers import discovery
from riftd.drivers.dk2 import discovery as dk2_discovery

from riftd.cli.commands import doctor
from riftd.core.contracts import JsonObject
from riftd.sim.dk2 import FakeHidDevice, FakeHidModule

GL_OK: JsonObject = {"ok": True, "GL_RENDERER": "fake", "GL_VERSION": "4.5"}
HUB = discovery.UsbDevice(
    1, 4, 0x2833, 0x2021, dk2_discovery.KNOWN_PIDS[0x2021], "/dev/bus/usb/001/004", None
)
HMD = discovery.UsbDevice(
    1, 5, 0x2833, 0x0021, dk2_discovery.KNOWN_PIDS[0x0021], "/dev/bus/usb/001/005", None
)
CAM = discovery.UsbDevice(
    1, 6, 0x2833, 0x0201, dk2_discovery.KNOWN_PIDS[0x0201], "/dev/bus/usb/001/006", None
)


@pytest.fixture
def nodes_ok(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(discovery, "node_problem", lambda node: None)
    monkeypatch.setattr(doctor, "udev_rule_files", lambda: ["/etc/udev/rules.d/70-riftd.rules"])


def test_no_headset_says_so_plainly(capsys: pytest.CaptureFixture[str]) -> None:
    r = doctor.collect(FakeHidModule(), usb_lister=list, gl_check=lambda: GL_OK)
    assert r.status == doctor.NO_HEADSET and not r.fixes
    doctor.print_report(r)
    out = capsys.readouterr().out
    assert "No Oculus headset is connected" in out and "make demo" in out


def test_no_headset_and_no_udev_rule_is_not_nothing_to_fix(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(doctor, "udev_rule_files", list)
    monkeypatch.setattr(sys, "platform", "linux")
    r = doctor.collect(FakeHidModule(), usb_lister=list, gl_check=lambda: GL_OK)
    assert r.status == doctor.NO_HEADSET and not r.fixes and len(r.notes) == 1
    doctor.print_report(r)
    out = capsys.readouterr().out
    assert "no rule for 2833 installed" in out and "Nothing to fix" not in out
    assert "before a headset is used live:\n  1. no udev rule for the Oculus vendor id 2833" in out
    assert "sudo cp" in out and "70-riftd.rules" in out
    assert (
        doctor.collect(FakeHidModule(), usb_lister=list, gl_check=lambda: GL_OK).to_json()["notes"] == r.notes
    )


def test_no_headset_with_the_rule_has_nothing_to_fix(
    nodes_ok: None, capsys: pytest.CaptureFixture[str]
) -> None:
    r = doctor.collect(FakeHidModule(), usb_lister=list, gl_check=lambda: GL_OK)
    assert not r.notes
    doctor.print_report(r)
    assert "Nothing to fix on this machine" in capsys.readouterr().out


def test_ready_headset(nodes_ok: None, capsys: pytest.CaptureFixture[str]) -> None:
    r = doctor.collect(
        FakeHidModule(FakeHidDevice()), usb_lister=lambda: [HUB, HMD, CAM], gl_check=lambda: GL_OK
    )
    assert r.status == doctor.READY and r.headset
    doctor.print_report(r)
    out = capsys.readouterr().out
    assert "Rift DK2 internal USB hub" in out and "positional tracker" in out and "Ready" in out


def test_permission_problem_names_node_and_fix(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(
        discovery, "node_problem", lambda n: f"no read/write permission on {n} (mode 600)" if n else None
    )
    monkeypatch.setattr(doctor, "udev_rule_files", list)
    usb = [
        discovery.UsbDevice(
            **{**HMD.__dict__, "problem": "no read/write permission on /dev/bus/usb/001/005 (mode 664)"}
        )
    ]
    r = doctor.collect(FakeHidModule(FakeHidDevice()), usb_lister=lambda: usb, gl_check=lambda: GL_OK)
    assert r.status == doctor.FIX
    text = "\n".join(r.fixes)
    assert "/dev/hidraw7" in text and "/dev/bus/usb/001/005" in text
    assert "70-riftd.rules" in text and "udevadm trigger" in text and "no udev rule" in text


def test_lookalike_is_listed_but_not_accepted(nodes_ok: None, capsys: pytest.CaptureFixture[str]) -> None:
    fake = FakeHidDevice(manufacturer="VR-Tek", path=b"/dev/hidraw3")
    r = doctor.collect(FakeHidModule(fake), usb_lister=list, gl_check=lambda: GL_OK)
    assert not r.headset and r.hid[0].candidate.accepted is False and "VR-Tek" in r.hid[0].candidate.reason


def test_missing_gl_is_a_fix(nodes_ok: None) -> None:
    r = doctor.collect(
        FakeHidModule(), usb_lister=list, gl_check=lambda: {"ok": False, "problem": "install libegl1"}
    )
    assert r.status == doctor.FIX and r.fixes == ["install libegl1"]


HEADLESS: JsonObject = {
    "display_server": False,
    "monitors": [],
    "oculus_edids": [],
    "dk2_monitor": None,
    "why": "no display server ($DISPLAY / $WAYLAND_DISPLAY unset): riftd runs headless",
}


def test_display_section_without_a_display_server(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from riftd.render import displays

    calls: list[int] = []

    def probe() -> JsonObject:
        calls.append(1)
        return HEADLESS

    monkeypatch.setattr(displays, "probe_displays", probe)
    r = doctor.collect(FakeHidModule(), usb_lister=list, gl_check=lambda: GL_OK)
    assert calls and r.displays == HEADLESS
    assert r.status == doctor.NO_HEADSET and not r.fixes  # headless is not a fault
    doctor.print_report(r)
    out = capsys.readouterr().out
    assert "Display  none: no display server ($DISPLAY / $WAYLAND_DISPLAY unset)" in out


def test_display_section_lists_monitors_and_the_dk2(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from riftd.render import displays

    found: JsonObject = {
        "display_server": True,
        "dk2_monitor": "HDMI-1",
        "why": "EDID OVR 'Rift DK2' on HDMI-A-1",
        "monitors": [
            {"name": "eDP-1", "width": 2560, "height": 1440, "refresh_hz": 60.0},
            {"name": "HDMI-1", "width": 1080, "height": 1920, "refresh_hz": 75.0},
        ],
        "oculus_edids": [{"connector": "HDMI-A-1", "vendor": "OVR", "name": "Rift DK2"}],
    }
    monkeypatch.setattr(displays, "probe_displays", lambda: found)
    doctor.print_report(doctor.collect(FakeHidModule(), usb_lister=list, gl_check=lambda: GL_OK))
    lines = capsys.readouterr().out.splitlines()
    assert "  Display      eDP-1  2560x1440, 60 Hz" in lines
    assert "  Display  DK2 HDMI-1  1080x1920, 75 Hz" in lines
    assert "  EDID     HDMI-A-1: OVR Rift DK2" in lines
    assert "  Display  DK2 monitor HDMI-1: EDID OVR 'Rift DK2' on HDMI-A-1" in lines


def test_a_failing_display_probe_is_reported_not_raised(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from riftd.render import displays

    def broken() -> JsonObject:
        raise displays.DisplayError("the presenter needs the glfw package (No module named 'glfw')")

    monkeypatch.setattr(displays, "probe_displays", broken)
    r = doctor.collect(FakeHidModule(), usb_lister=list, gl_check=lambda: GL_OK)
    assert r.status == doctor.NO_HEADSET
    doctor.print_report(r)
    assert (
        "Display  unknown: display probe failed: the presenter needs the glfw package"
        in capsys.readouterr().out
    )


def test_real_machine_json() -> None:
    res = subprocess.run(
        [sys.executable, "-m", "riftd", "doctor", "--json"], capture_output=True, text=True, timeout=120
    )
    r = json.loads(res.stdout)
    assert res.returncode == r["status"] in (doctor.READY, doctor.FIX, doctor.NO_HEADSET)
    assert "gl" in r and "usb" in r and "display_server" in r["displays"]
    # what the daemon would get here: the renderer SCHED_BATCH (render.sched "auto"), the tracking
    # threads whatever this machine grants, in words
    assert r["priority"]["render_sched"] == "SCHED_BATCH"
    assert isinstance(r["priority"]["reader_thread"], str) and r["priority"]["reader_thread"]
