"""ReplaySource: pacing on a virtual clock, loop and offsets, feature answers, damage, stats."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from riftd.drivers.dk2 import codec
from riftd.drivers.dk2.features import dk2_reports
from riftd.drivers.dk2.replay import ReplaySource

from riftd.core.sensor import EndOfStream, LinkState, Records, SensorError
from riftd.sim.dk2_capture import SynthResult, synth_capture
from riftd.tracking.trace import batches_from

Capture2s = tuple[Path, SynthResult]


@pytest.fixture(scope="module")
def cap2s(tmp_path_factory: pytest.TempPathFactory) -> Capture2s:
    path = tmp_path_factory.mktemp("replay") / "two.pcapng"
    return path, synth_capture(path, "demo", 2.0, seed=2)


def _drain(src: ReplaySource) -> Records:
    return np.concatenate([b.samples for b in batches_from(src)])


def _samples(src: ReplaySource) -> Records:
    """The next batch's samples: a replay at speed 0 always has one until it ends."""
    batch = src.read()
    assert batch is not None
    return batch.samples


def _state(src: ReplaySource) -> LinkState:
    return src.state


class FakeWall:
    """A wall clock that only moves when the replay sleeps."""

    def __init__(self) -> None:
        self.now = 100.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.now += s


def test_fast_replay_delivers_everything_and_ends(cap2s: Capture2s) -> None:
    path, res = cap2s
    src = ReplaySource(path, speed=0, max_batch=300)
    src.open()
    assert _state(src) == LinkState.CONNECTED and src.kind == "replay"
    s = _drain(src)
    assert len(s) == res.samples and src.stats.samples == res.samples and src.stats.reports == res.reports
    np.testing.assert_allclose(s["gyro"], res.encoded["gyro"] * 1e-4)
    assert _state(src) == LinkState.ENDED
    assert src.clock() == pytest.approx(res.encoded["t_host_ns"][-1] * 1e-9)
    with pytest.raises(EndOfStream):
        src.read()


def test_fast_replay_is_deterministic(cap2s: Capture2s) -> None:
    runs = []
    for _ in range(2):
        src = ReplaySource(cap2s[0], speed=0, max_batch=777)
        src.open()
        clocks: list[float] = []
        samples: list[Records] = []
        while True:
            try:
                samples.append(_samples(src))
            except EndOfStream:
                break
            clocks.append(src.clock())
        runs.append((clocks, np.concatenate(samples)))
    assert runs[0][0] == runs[1][0] and np.array_equal(runs[0][1], runs[1][1])


@pytest.mark.parametrize("speed", [1.0, 2.5])
def test_paced_replay_follows_the_virtual_clock(cap2s: Capture2s, speed: float) -> None:
    path, res = cap2s
    wall = FakeWall()
    src = ReplaySource(path, speed=speed, wall_clock=wall, sleep=wall.sleep)
    src.open()
    t0 = src.clock()
    assert t0 == pytest.approx(res.encoded["t_host_ns"][0] * 1e-9)
    first = src.read(timeout_s=0.1)
    assert first is not None and len(first) == 1  # only the first report is due when the clock starts
    b = src.read(timeout_s=0.1)  # waits (fake) for the next report, then delivers what is due
    assert b is not None and len(b) >= 1 and all(s <= 0.1 for s in wall.sleeps)
    # After 0.5 s of wall time the virtual clock has advanced speed * 0.5 s, and what was delivered is
    # exactly the reports up to it.
    wall.now += 0.5
    got = 0
    while True:
        b = src.read(timeout_s=0.0)
        if b is None or not len(b):
            break
        got += len(b)
        if src.clock() - t0 >= speed * 0.5 + 0.01:
            break
    assert src.clock() - t0 == pytest.approx(speed * (wall.now - 100.0), abs=2e-3)
    delivered_until = src.clock()
    assert src.stats.samples == int(np.sum(res.encoded["t_host_ns"] * 1e-9 <= delivered_until + 1e-9))


def test_paced_read_times_out_with_none(tmp_path: Path) -> None:
    path = tmp_path / "gap.pcapng"
    synth_capture(path, "still", 1.0, stalls=((0.3, 0.4),))  # 400 ms without reports
    wall = FakeWall()
    src = ReplaySource(path, speed=1.0, wall_clock=wall, sleep=wall.sleep)
    src.open()
    nones = 0
    while src.clock() - 1_767_225_600 < 0.6:
        if src.read(timeout_s=0.05) is None:
            nones += 1
    assert nones >= 5 and max(wall.sleeps) <= 0.05


def test_loop_continues_the_timeline(cap2s: Capture2s) -> None:
    path, res = cap2s
    src = ReplaySource(path, speed=0, loop=True, max_batch=500)
    src.open()
    samples = []
    while src.loops < 2:
        samples.append(_samples(src))
    s = np.concatenate(samples)
    assert len(s) >= 2 * res.samples
    assert np.all(np.diff(s["t_device_s"]) > 0) and np.all(np.diff(s["t_host_s"]) > 0)
    assert _state(src) == LinkState.CONNECTED
    assert not src.add_connect_hook(lambda source: None)  # a replay opens once: no connect events


def test_loop_wrap_is_not_an_anomaly(cap2s: Capture2s, caplog: pytest.LogCaptureFixture) -> None:
    """The wrap is announced, not guessed: no out-of-order run, resync or gap; the counter goes on by one,
    device time by at least the report's length; no warning, one info line per wrap."""
    path, res = cap2s
    caplog.set_level(logging.INFO)
    src = ReplaySource(path, speed=0, loop=True, max_batch=500)
    src.open()
    samples = []
    while src.loops < 3:
        samples.append(_samples(src))
    s = np.concatenate(samples)
    st = src.stats
    assert st.out_of_order_reports == 0 and st.gaps == 0 and st.dropped_samples == 0
    assert st.samples == len(s) and st.reports > 3 * (res.reports - 1)
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    wraps = [r for r in caplog.records if "loop" in r.getMessage() and r.levelno == logging.INFO]
    assert len(wraps) == 3
    first_pass = res.samples
    k = s["sample_count"]
    assert k[first_pass] == k[first_pass - 1] + 1  # the counter continues across the wrap
    assert np.all(np.diff(k) > 0) and np.all(np.diff(s["t_device_s"]) > 0)


def test_start_and_end_offsets(cap2s: Capture2s) -> None:
    path, res = cap2s
    src = ReplaySource(path, speed=0, start_s=0.5, end_s=1.25)
    src.open()
    s = _drain(src)
    t = res.encoded["t_host_ns"] * 1e-9
    sel = (t >= t[0] + 0.5 - 1e-9) & (t <= t[0] + 1.25 + 1e-9)
    assert len(s) == int(sel.sum())
    np.testing.assert_allclose(s["accel"], res.encoded["accel"][sel] * 1e-4)
    with pytest.raises(SensorError, match="no IN reports between"):
        ReplaySource(path, speed=0, start_s=50).open()
    with pytest.raises(ValueError):
        ReplaySource(path, speed=-1)


def test_features_from_capture_and_defaults(cap2s: Capture2s, tmp_path: Path) -> None:
    path, res = cap2s
    src = ReplaySource(path, speed=0)
    src.open()
    assert src.get_feature(19) == res.features[19] and src.get_feature(2) == res.features[2]
    dev = src.device
    r = dk2_reports(dev)
    assert r is not None and r.config is not None and r.display_info is not None and r.range is not None
    assert dev.serial == res.uuid and r.config.sample_rate == 1000 and r.display_info.resolution_x == 1920
    assert r.lens_distortion is not None and r.range.gyro_range_dps == 2000
    assert dev.imu.sample_rate_hz == 1000.0 and dev.imu.gyro_range_dps == 2000.0 and dev.path == str(path)
    src.set_feature(codec.encode_report(codec.KeepAliveMux()))
    assert len(src.sets) == 1
    for rid in (6, 8):
        with pytest.raises(SensorError, match="refusing"):
            src.set_feature(bytes([rid]) + bytes(4))
    bare = tmp_path / "bare.pcapng"
    synth_capture(bare, "still", 0.2, features=False)
    src = ReplaySource(bare, speed=0)
    src.open()
    assert src.get_feature(2) == codec.default_feature_reports()[2] and src.device.serial is None


def test_damaged_capture_plays_readable_part_then_errors(cap2s: Capture2s, tmp_path: Path) -> None:
    path, res = cap2s
    raw = path.read_bytes()
    cut = tmp_path / "cut.pcapng"
    cut.write_bytes(raw[: int(len(raw) * 0.7)])
    src = ReplaySource(cut, speed=0)
    src.open()
    got = []
    with pytest.raises(SensorError, match="byte offset"):
        while True:
            got.append(_samples(src))
    n = sum(len(g) for g in got)
    assert 0.6 * res.samples < n < 0.75 * res.samples and src.stats.samples == n
    with pytest.raises(EndOfStream):
        src.read()


def test_stats_are_a_snapshot(cap2s: Capture2s) -> None:
    src = ReplaySource(cap2s[0], speed=0)
    src.open()
    st = src.stats
    src.read()
    assert st.samples == 0 and src.stats.samples > 0


def test_out_of_order_host_times_still_pace_and_deliver(tmp_path: Path) -> None:
    """A merged capture can step back in host time; pacing uses the running maximum, the stream the truth."""
    from riftd.drivers.usbmon import CaptureWriter, read_capture

    res = synth_capture(tmp_path / "src.pcapng", "still", 0.5)
    cap = read_capture(tmp_path / "src.pcapng")
    t = cap.in_t_ns.copy()
    t[200:210] -= 5_000_000  # ten reports logged 5 ms early
    with CaptureWriter(tmp_path / "ooo.pcapng") as w:
        for i in range(cap.n_in):
            w.write_in(t_ns=int(t[i]), data=cap.in_payload(i))
    wall = FakeWall()
    src = ReplaySource(tmp_path / "ooo.pcapng", speed=1.0, wall_clock=wall, sleep=wall.sleep)
    src.open()
    s = _drain(src)
    assert len(s) == res.samples and np.all(np.diff(src._t_pace) >= 0)
    np.testing.assert_allclose(s["t_host_s"][200:210], t[200:210] * 1e-9)
