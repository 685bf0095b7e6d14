"""open_source and its scheme registry: spec parsing, the built-in dk2:/replay: schemes, capabilities,
clear errors for unknown schemes and parameters, and a scheme registered from outside."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from riftd.drivers import open_source, register_scheme
from riftd.drivers.dk2.link import Dk2Link
from riftd.drivers.dk2.replay import ReplaySource
from riftd.drivers.registry import SourceSpec, SourceSpecError, known_schemes, parse_spec, unregister_scheme

from riftd.core.sensor import EndOfStream, Records, SensorError, SensorSource, SourceCapabilities
from riftd.sim.dk2 import FakeClock, FakeHidDevice, FakeHidModule
from riftd.sim.dk2_capture import synth_capture


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("reg") / "two.pcapng"
    synth_capture(path, "demo", 2.0, seed=3)
    return path


def _drain(src: SensorSource) -> Records:
    src.open()
    got = []
    while True:
        try:
            b = src.read()
        except EndOfStream:
            break
        if b is not None:
            got.append(b.samples)
    src.close()
    return np.concatenate(got)


def test_parse_specs() -> None:
    assert parse_spec("dk2:") == parse_spec("dk2:")  # frozen, comparable
    s = parse_spec("dk2:")
    assert (s.scheme, s.target, s.params) == ("dk2", "", {})
    s = parse_spec("dk2:serial=ABC123")
    assert (s.scheme, s.target, s.params) == ("dk2", "", {"serial": "ABC123"})
    s = parse_spec("replay:/tmp/a b.pcapng?speed=0&loop=1")
    assert (s.scheme, s.target, s.params) == ("replay", "/tmp/a b.pcapng", {"speed": "0", "loop": "1"})
    s = parse_spec("captures/run.pcapng")
    assert (s.scheme, s.target, s.params) == ("replay", "captures/run.pcapng", {})
    assert parse_spec("DK2:").scheme == "dk2"


def test_unknown_scheme_is_one_line_listing_the_known_ones() -> None:
    with pytest.raises(SourceSpecError) as e:
        open_source("serail:/dev/ttyUSB0")
    msg = str(e.value)
    assert "\n" not in msg and "'serail'" in msg
    for scheme in ("dk2:", "replay:"):
        assert scheme in msg
    assert isinstance(e.value, SensorError)  # commands turn it into a user error like any source problem
    with pytest.raises(SourceSpecError, match="known schemes"):
        open_source("   ")


def test_unknown_and_bad_parameters_are_named(capture: Path) -> None:
    with pytest.raises(SourceSpecError, match=r"unknown parameter sped .*speed"):
        open_source(f"replay:{capture}?sped=0")
    with pytest.raises(SourceSpecError, match="speed must be a number"):
        open_source(f"replay:{capture}?speed=fast")
    with pytest.raises(SourceSpecError, match="loop must be 1 or 0"):
        open_source(f"replay:{capture}?loop=maybe")
    with pytest.raises(SourceSpecError, match="speed must be >= 0"):
        open_source(f"replay:{capture}?speed=-1")
    with pytest.raises(SourceSpecError, match="given twice"):
        open_source(f"replay:{capture}?speed=0&speed=1")
    with pytest.raises(SourceSpecError, match="needs a capture path"):
        open_source("replay:")
    with pytest.raises(SourceSpecError, match="unknown parameter colour"):
        open_source("dk2:colour=red")


def test_replay_spec_matches_the_constructor(capture: Path) -> None:
    src = open_source(f"replay:{capture}?speed=0&start=0.5&seconds=1&device=1:7")
    assert isinstance(src, ReplaySource)
    assert (src.speed, src.start_s, src.end_s, src.address, src.loop) == (0.0, 0.5, 1.5, (1, 7), False)
    assert src.capabilities == SourceCapabilities(virtual_clock=True, feature_reports=True, finite=True)
    ref = ReplaySource(capture, speed=0, start_s=0.5, end_s=1.5)
    np.testing.assert_array_equal(
        _drain(open_source(f"replay:{capture}?speed=0&start=0.5&seconds=1")), _drain(ref)
    )
    bare = open_source(str(capture), speed=0)  # a bare path is a replay; opts override the spec
    assert isinstance(bare, ReplaySource) and bare.speed == 0.0
    fast = open_source(f"replay:{capture}?speed=2", speed=0)
    assert isinstance(fast, ReplaySource) and fast.speed == 0.0
    looping = open_source(f"replay:{capture}?loop=1")
    assert isinstance(looping, ReplaySource)
    assert looping.loop and not looping.capabilities.finite and looping.capabilities.virtual_clock


def test_dk2_spec_picks_the_headset_by_serial() -> None:
    clk = FakeClock(1000.0)
    a = FakeHidDevice(path=b"/dev/hidraw3", serial="AAAA", clock=clk)
    b = FakeHidDevice(path=b"/dev/hidraw5", serial="BBBB", clock=clk)
    hid = FakeHidModule(a, b)
    link = open_source("dk2:serial=BBBB", hid_module=hid, clock=clk, sleep=clk.sleep)
    assert isinstance(link, Dk2Link)
    assert link.capabilities == SourceCapabilities(feature_reports=True, latency_tester=True, reconnects=True)
    link.open()
    assert link.device.path == "/dev/hidraw5"
    link.close()
    first = open_source("dk2:", hid_module=hid, clock=clk, sleep=clk.sleep)
    first.open()
    assert first.device.path == "/dev/hidraw3"  # the first by path
    first.close()
    missing = open_source("dk2:serial=CCCC", hid_module=hid, clock=clk, sleep=clk.sleep)
    with pytest.raises(SensorError, match=r"serial 'CCCC'.*'AAAA', 'BBBB'"):
        missing.open()
    by_path = open_source("dk2:path=/dev/hidraw5", hid_module=hid, clock=clk, sleep=clk.sleep)
    by_path.open()
    assert by_path.device.path == "/dev/hidraw5"
    by_path.close()


def test_a_registered_scheme_is_opened_and_listed(capture: Path) -> None:
    made: list[tuple[str, dict[str, str], dict[str, object]]] = []

    def toy(spec: SourceSpec, /, **opts: object) -> SensorSource:
        made.append((spec.target, spec.params, opts))
        return ReplaySource(capture, speed=0)

    register_scheme("toy", toy)
    try:
        assert "toy" in known_schemes()
        src = open_source("toy:abc?x=1", max_batch=7)
        assert isinstance(src, ReplaySource) and made == [("abc", {"x": "1"}, {"max_batch": 7})]
        with pytest.raises(SourceSpecError, match="toy:"):
            open_source("nope:")
    finally:
        unregister_scheme("toy")
    assert "toy" not in known_schemes()
    with pytest.raises(ValueError, match="scheme"):
        register_scheme("1bad", toy)
