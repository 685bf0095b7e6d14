"""The live link against hidapi's failure conventions, on a FakeClock: a SET that returns -1 (hid.pyx
raises nothing), silence while connected, another program switching the headset to the DK1 format, and
the Config flags written whole and read back."""

from __future__ import annotations

import math

import numpy as np
import pytest
from riftd.drivers.dk2 import codec
from riftd.drivers.dk2.link import Dk2Link

from riftd.core.sensor import SAMPLE_DTYPE, LinkState, Records, SensorError
from riftd.daemon.config import Config
from riftd.sim.dk2 import FakeClock, FakeHidDevice, FakeHidModule
from riftd.sim.dk2_capture import SynthResult, synth_capture

T0 = 1000.0
KEEPALIVE_SET = codec.encode_report(codec.KeepAliveMux(in_report=11, interval_ms=10_000))
#: OpenHMD's DK1-style keep-alive (report 8, 5 bytes, interval 10 000 ms), as another program sends it
OPENHMD_KEEPALIVE = bytes([8, 0, 0, 0x10, 0x27])


@pytest.fixture(scope="module")
def synth20() -> SynthResult:
    return synth_capture(None, "demo", 20.0, seed=8)


def _rig(res: SynthResult, **kw: object) -> tuple[FakeClock, FakeHidDevice, Dk2Link]:
    assert res.report_bytes is not None
    clk = FakeClock(T0)
    dev = FakeHidDevice([r.tobytes() for r in res.report_bytes], res.features, clock=clk)
    stale = kw.pop("stale_after_s", 1.0)
    assert isinstance(stale, float) and not kw
    link = Dk2Link(hid_module=FakeHidModule(dev), clock=clk, sleep=clk.sleep, stale_after_s=stale)
    return clk, dev, link


def _read_until(link: Dk2Link, clk: FakeClock, t_end: float) -> Records:
    got = []
    while clk() < t_end:
        b = link.read(0.05)
        if b is not None:
            got.append(b.samples)
    return np.concatenate(got) if got else np.zeros(0, SAMPLE_DTYPE)


def _state(link: Dk2Link) -> LinkState:
    """The link's state now (read through a call: it changes between reads)."""
    return link.state


def _keepalive_times(dev: FakeHidDevice) -> list[float]:
    return [t - T0 for t, b in dev.writes if t is not None and b == KEEPALIVE_SET]


def test_without_a_keepalive_the_firmware_stops_and_the_silence_rule_restarts_it(
    synth20: SynthResult,
) -> None:
    clk, dev, link = _rig(synth20, stale_after_s=math.inf)
    link.keepalive_every_s = 1e9
    link.open()
    s = _read_until(link, clk, T0 + 11.5)
    assert 9_500 < len(s) <= 10_001  # the fake FW withholds reports 10 s after the last SET
    # With the rule (1 s): silence at ~10 s, one keep-alive re-sent at ~11 s, reports flow again.
    clk, dev, link = _rig(synth20)
    link.keepalive_every_s = 1e9
    link.open()
    s = _read_until(link, clk, T0 + 14.0)
    times = _keepalive_times(dev)
    assert len(times) == 2 and 10.9 < times[1] < 11.2
    assert len(s) > 12_500 and link.state == LinkState.CONNECTED
    assert link.stats.link["silent_keepalives"] == 1 and link.stats.link["silent_reconnects"] == 0


def test_a_failed_keepalive_is_not_counted_as_sent_and_is_retried(synth20: SynthResult) -> None:
    clk, dev, link = _rig(synth20)
    link.open()
    dev.fail_set_ids = {17}  # hidapi returns -1: hid.pyx raises nothing
    _read_until(link, clk, T0 + 4.0)
    assert link.keepalives_sent == 1  # only the one at open: the failed one at 3 s is not "sent"
    st = link.stats.link
    assert st["keepalive_failures"] == 3 and st["set_failures"] == 3  # at 3.0, 3.5 and 4.0 s
    dev.fail_set_ids = set()
    s = _read_until(link, clk, T0 + 12.0)
    assert link.keepalives_sent >= 3 and _keepalive_times(dev)[1] < 4.6  # the retry got through
    assert link.stats.dropped_samples == 0 and len(s) > 7_500  # and the stream never stopped


def test_a_keepalive_failing_for_good_ends_in_a_reconnect_not_a_silent_connected(
    synth20: SynthResult,
) -> None:
    clk, dev, link = _rig(synth20)
    link.open()
    dev.fail_set_ids = {17}
    _read_until(link, clk, T0 + 13.0)
    # FW stopped at 10 s (last good SET at open); 1 s silent -> re-send (fails), 1 s more -> reconnect,
    # whose own keep-alive fails: the link is not "connected" and says why.
    assert link.state != LinkState.CONNECTED
    assert link.stats.link["silent_keepalives"] == 1 and link.stats.link["silent_reconnects"] == 1
    assert link.last_error is not None and "SET feature report 17" in link.last_error
    assert "hidapi returned -1" in link.last_error
    dev.fail_set_ids = set()
    s = _read_until(link, clk, clk() + 8.0)
    assert _state(link) == LinkState.CONNECTED and link.reconnects == 1 and len(s) > 1_000


@pytest.mark.parametrize("rid", [2, 4])
def test_a_failed_config_or_range_set_fails_the_open(synth20: SynthResult, rid: int) -> None:
    _clk, dev, link = _rig(synth20)
    dev.features[2] = codec.encode_report(codec.Config(flags=0x20, packet_interval=3))  # needs a SET
    link.accel_range_g = 8  # needs a SET of Range too
    dev.fail_set_ids = {rid}
    with pytest.raises(SensorError, match=f"SET feature report {rid} .* failed: hidapi returned -1"):
        link.open()
    assert not dev.opened and link.state == LinkState.DISCONNECTED


def test_config_flags_are_written_whole_and_read_back(synth20: SynthResult) -> None:
    """UseRaw (bit 0) and UseSensorCoordinates (bit 6) left on by another program are cleared,
    OverridePower (bit 7, EEPROM) is kept; the Config is read back after the SET."""
    _clk, dev, link = _rig(synth20)
    dev.features[2] = codec.encode_report(codec.Config(flags=0x2C | 0x01 | 0x40 | 0x80, packet_interval=0))
    link.open()
    sets = [codec.decode_as(codec.Config, b) for b in dev.sets if b[0] == 2]
    assert [c.flags for c in sets] == [0xAC] and sets[0].packet_interval == 0
    i_set = next(i for i, b in enumerate(dev.sets) if b[0] == 2)
    assert dev.gets.count(2) == 2  # read at open, read back after the SET
    assert i_set >= 0
    config = link.device.imu
    assert config.host_calibration is None


class _StuckInRaw(FakeHidDevice):
    """A headset whose Config SET does not clear UseRaw (a firmware or another program fighting riftd)."""

    def send_feature_report(self, data: bytes | list[int]) -> int:
        n = super().send_feature_report(data)
        if bytes(data)[:1] == b"\x02":
            cfg = codec.decode_as(codec.Config, self.features[2])
            self.features[2] = codec.encode_report(codec.Config(flags=cfg.flags | 0x01))
        return n


def test_a_headset_that_stays_in_raw_mode_is_refused(synth20: SynthResult) -> None:
    clk = FakeClock(T0)
    dev = _StuckInRaw([], synth20.features, clock=clk)
    dev.features[2] = codec.encode_report(codec.Config(flags=0x2D))
    link = Dk2Link(hid_module=FakeHidModule(dev), clock=clk, sleep=clk.sleep)
    with pytest.raises(SensorError, match=r"stays in raw mode \(Config flags 0x2d after writing 0x2c\)"):
        link.open()


def test_another_program_sending_report_8_is_switched_back_and_reported(synth20: SynthResult) -> None:
    clk, dev, link = _rig(synth20)
    link.open()
    a = _read_until(link, clk, T0 + 1.0)
    assert dev.send_feature_report(OPENHMD_KEEPALIVE) == 5  # on its own handle, as OpenHMD does
    b = _read_until(link, clk, T0 + 2.0)
    i8 = next(i for i, (_, d) in enumerate(dev.writes) if d[0] == 8)
    t8 = dev.writes[i8][0]
    after = dev.writes[i8 + 1]
    assert after[1] == KEEPALIVE_SET and after[0] is not None and t8 is not None
    assert after[0] - t8 < 0.01  # report 17 re-sent within a few reports, not at the next 3 s tick
    st = link.stats
    assert st.link["foreign_driver_switches"] == 1
    note = st.link["foreign_driver"]
    assert isinstance(note, str) and "another program is driving the headset" in note
    assert st.foreign_format_reports == 3  # the run it took to be sure, skipped and counted
    assert len(a) + len(b) > 1_950 and link.state == LinkState.CONNECTED


def test_status_serves_the_link_counters(synth20: SynthResult, config: Config) -> None:
    """The daemon's status carries the link's counters as ``link`` (through the source's stats)."""
    from riftd.daemon.pipeline import Pipeline

    clk, dev, link = _rig(synth20)
    link.open()
    dev.fail_set_ids = {17}
    _read_until(link, clk, T0 + 3.2)
    st = Pipeline(link, config).status()
    got = st["link"]
    assert isinstance(got, dict)
    assert got["keepalives_sent"] == 1 and got["keepalive_failures"] == 1 and got["foreign_driver"] is None
    assert set(got) == {
        "keepalives_sent",
        "keepalive_failures",
        "set_failures",
        "silent_keepalives",
        "silent_reconnects",
        "foreign_driver_switches",
        "foreign_driver",
    }


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan])
def test_a_silence_rule_that_would_always_fire_is_refused(bad: float) -> None:
    with pytest.raises(ValueError, match="stale_after_s must be > 0"):
        Dk2Link(hid_module=FakeHidModule(), stale_after_s=bad)


class _NoNonblocking(FakeHidDevice):
    """A hidapi backend whose hid_set_nonblocking fails (Linux's never does; the count is checked anyway)."""

    def set_nonblocking(self, v: int | bool) -> int:
        super().set_nonblocking(v)
        return -1


def test_every_hidapi_minus_one_fails_the_open(synth20: SynthResult) -> None:
    dev = _NoNonblocking([], synth20.features)
    link = Dk2Link(hid_module=FakeHidModule(dev))
    with pytest.raises(SensorError, match="could not set non-blocking reads"):
        link.open()
    assert not dev.opened
