"""`riftd record` through the link on a fake hidapi: nothing lost, clear errors for bad paths,
a full disk and a missing headset."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from riftd.drivers.dk2.link import Dk2Link
from riftd.drivers.usbmon import read_capture

from riftd.cli.commands import record
from riftd.cli.main import main
from riftd.sim.dk2 import FakeClock, FakeHidDevice, FakeHidModule
from riftd.sim.dk2_capture import SynthResult, synth_capture

FakeLink = tuple[SynthResult, FakeHidDevice]


@pytest.fixture
def fake_link(monkeypatch: pytest.MonkeyPatch) -> FakeLink:
    res = synth_capture(None, "demo", 4.0, seed=9)
    assert res.report_bytes is not None  # no file: the reports come back in memory
    clk = FakeClock()
    dev = FakeHidDevice([r.tobytes() for r in res.report_bytes], res.features, clock=clk)
    monkeypatch.setattr(
        record, "make_link", lambda spec: Dk2Link(hid_module=FakeHidModule(dev), clock=clk, sleep=clk.sleep)
    )
    return res, dev


def test_record_writes_every_report_read(
    fake_link: FakeLink, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    res, _ = fake_link
    out = tmp_path / "rec.pcapng"
    assert main(["record", str(out), "--seconds", "2.5"]) == 0
    msg = capsys.readouterr().out
    cap = read_capture(out)
    assert f"reports read {cap.n_in}, IN packets written {cap.n_in}" in msg
    assert 2400 < cap.n_in <= 2600
    assert cap.feature_reports()[19] == res.features[19]
    # The recording replays to the very samples that were synthesised.
    from riftd.drivers.dk2.replay import ReplaySource

    src = ReplaySource(out, speed=0)
    src.open()
    batches = [src.read() for _ in range(3)]
    got = np.concatenate([b.samples for b in batches if b is not None])
    assert len(got) > 0
    np.testing.assert_allclose(got["gyro"], res.encoded["gyro"][: len(got)] * 1e-4)
    assert main(["record", str(out), "--seconds", "1"]) == 2  # exists: needs --force
    assert "--force" in capsys.readouterr().err


def test_full_disk_is_a_clear_error(fake_link: FakeLink, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["record", "/dev/full", "--force", "--seconds", "2"])
    err = capsys.readouterr().err
    assert rc == 1 and "disk full" in err and "No space left" in err and "Traceback" not in err


def test_unwritable_folder(fake_link: FakeLink, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["record", str(tmp_path / "nope" / "x.pcapng")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_no_headset(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(record, "make_link", lambda spec: Dk2Link(hid_module=FakeHidModule()))
    assert main(["record", str(tmp_path / "x.pcapng"), "--seconds", "1"]) == 2
    assert "no Oculus Rift DK2 found" in capsys.readouterr().err
    assert not (tmp_path / "x.pcapng").exists()


class _WithOpenHmd(FakeHidDevice):
    """The fake headset with another program that SETs report 8 (OpenHMD's keep-alive) once, mid-run."""

    def read(self, max_length: int = 64, timeout_ms: int = 0) -> list[int]:
        if self.reads == 500:
            self.send_feature_report(bytes([8, 0, 0, 0x10, 0x27]))
        return super().read(max_length, timeout_ms)


def test_another_program_on_the_headset_is_reported(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    res = synth_capture(None, "demo", 2.0, seed=9)
    assert res.report_bytes is not None
    clk = FakeClock()
    dev = _WithOpenHmd([r.tobytes() for r in res.report_bytes], res.features, clock=clk)
    monkeypatch.setattr(
        record, "make_link", lambda spec: Dk2Link(hid_module=FakeHidModule(dev), clock=clk, sleep=clk.sleep)
    )
    assert main(["record", str(tmp_path / "rec.pcapng"), "--seconds", "1.5"]) == 0
    err = capsys.readouterr().err
    assert "riftd record: another program is driving the headset" in err
    assert "riftd record: link:" not in err  # no keep-alive trouble to report
