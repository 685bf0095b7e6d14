"""SampleStream: device time, counter unwrapping, anomalies, and feed_array == feed one by one."""

from __future__ import annotations

import itertools
import logging
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import ArrayLike, NDArray
from riftd.drivers.dk2.codec import Config, Dk1Report, TrackerReport, encode_report
from riftd.drivers.dk2.fields import Vec3
from riftd.drivers.dk2.stream import SampleStream

from riftd.core.sensor import Records, SampleBatch


def value(k: int) -> tuple[float, float, float]:
    """A distinct, exactly representable vector for sample number k (mod 2^16, as the device counts)."""
    k &= 0xFFFF
    return ((k % 50000) / 1e4, -(k % 7) / 1e4, 1.0)


def tracker(
    sc: int,
    n: int,
    ts: int,
    *,
    frame: tuple[int, int] = (0, 0),
    tracking: tuple[int, int] = (0, 0),
    first_value: Vec3 | None = None,
) -> bytes:
    """One report as the firmware builds it: sample numbers sc..sc+n-1, the newest at ts (us)."""
    newest = sc + n - 1
    slots: tuple[Vec3, Vec3]
    if n == 1:
        slots = (value(sc), (0.0, 0.0, 0.0))
    elif n == 2:
        slots = (value(sc), value(newest))
    else:
        slots = (first_value or (9.0, 9.0, 9.0), value(newest))
    return encode_report(
        TrackerReport(
            num_samples=n,
            sample_count=sc & 0xFFFF,
            timestamp_us=ts & 0xFFFFFFFF,
            temperature_c=30.5,
            accel=slots,
            gyro=slots,
            mag=(0.25, -0.5, 0.125),
            frame_count=frame[0] & 0xFFFF,
            frame_timestamp_us=frame[1] & 0xFFFFFFFF,
            tracking_count=tracking[0] & 0xFFFF,
            tracking_timestamp_us=tracking[1] & 0xFFFFFFFF,
        )
    )


def stream_of(counts: Iterable[int], sc0: int = 0, ts0: int = 1_000_000) -> list[bytes]:
    """Reports for consecutive batches of ``counts`` samples (1 kHz, no loss)."""
    out, sc = [], sc0
    for n in counts:
        out.append(tracker(sc, n, ts0 + 1000 * (sc - sc0 + n - 1)))
        sc += n
    return out


class Recorder:
    def __init__(self) -> None:
        self.calls: list[tuple[str, str]] = []

    def __call__(self, kind: str, message: str) -> None:
        self.calls.append((kind, message))

    def kinds(self) -> list[str]:
        return [k for k, _ in self.calls]


def feed_all(
    reports: Sequence[bytes], log: Recorder | None = None, t_host: ArrayLike | None = None
) -> tuple[SampleStream, Records, Records]:
    s = SampleStream(log=log or Recorder())
    times: list[float] = (
        (np.arange(len(reports)) * 1e-3).tolist()
        if t_host is None
        else np.asarray(t_host, np.float64).tolist()
    )
    batches = [SampleBatch.empty()] + [s.feed(r, t) for r, t in zip(reports, times, strict=True)]
    samples = np.concatenate([b.samples for b in batches])
    reps = np.concatenate([b.reports for b in batches])
    return s, samples, reps


def test_single_and_paired_samples_are_one_ms_apart() -> None:
    s, smp, rep = feed_all(stream_of([1, 2, 1, 2, 2, 1]))
    assert smp["t_device_s"][0] == 0.0
    assert np.allclose(np.diff(smp["t_device_s"]), 1e-3)
    assert list(smp["sample_count"]) == list(range(9))
    assert [tuple(a) for a in smp["accel"]] == [value(k) for k in range(9)]
    assert not smp["averaged"].any()
    assert s.stats.reports == 6 and s.stats.samples == 9 and s.stats.dropped_samples == 0
    assert list(rep["num_samples"]) == [1, 2, 1, 2, 2, 1]
    assert rep["t_device_s"][1] == smp["t_device_s"][2]  # a report's time is its newest sample's
    assert smp["mag"][0].tolist() == [0.25, -0.5, 0.125] and smp["temperature_c"][0] == 30.5


def test_timestamp_and_counter_wraparound() -> None:
    reports = stream_of([1] * 10 + [2] * 10, sc0=65530, ts0=(1 << 32) - 5000)
    s, smp, _ = feed_all(reports)
    assert list(smp["sample_count"]) == list(range(65530, 65530 + 30))
    assert np.allclose(np.diff(smp["t_device_s"]), 1e-3)
    assert s.stats.gaps == 0 and s.stats.out_of_order_reports == 0


def test_gap_is_counted_as_dropped_samples() -> None:
    reports = stream_of([1] * 20)
    del reports[5:9]
    s, smp, _ = feed_all(reports)
    assert s.stats.dropped_samples == 4 and s.stats.gaps == 1
    assert smp["sample_count"][5] == 9 and smp["t_device_s"][5] == pytest.approx(9e-3)


def test_stall_longer_than_a_counter_wrap_counts_every_lost_sample() -> None:
    lost = 70_000 + 123  # more than 65 536 samples
    reports = [tracker(0, 1, 5_000_000), tracker(1 + lost, 1, 5_000_000 + 1000 * (1 + lost))]
    s, smp, _ = feed_all(reports)
    assert s.stats.dropped_samples == lost
    assert list(smp["sample_count"]) == [0, 1 + lost]
    assert smp["t_device_s"][1] == pytest.approx((1 + lost) * 1e-3)


def test_duplicates_are_skipped_and_counted() -> None:
    reports = stream_of([1, 2, 1])
    log = Recorder()
    s, smp, _ = feed_all([reports[0], reports[1], reports[1], reports[2], reports[2]], log=log)
    assert s.stats.duplicate_reports == 2 and len(smp) == 4 and s.stats.reports == 3
    assert log.kinds() == ["duplicate", "duplicate"]


def test_out_of_order_report_is_skipped() -> None:
    r = stream_of([1] * 6)
    s, smp, _ = feed_all([r[0], r[1], r[3], r[2], r[4], r[5]])
    assert s.stats.out_of_order_reports == 1
    assert list(smp["sample_count"]) == [0, 1, 3, 4, 5]
    assert s.stats.dropped_samples == 1  # sample 2 never arrived in order
    assert np.all(np.diff(smp["t_device_s"]) > 0)


def test_averaged_slot_sits_at_the_midpoint_of_what_it_averages() -> None:
    reports = stream_of([1, 5, 1])  # the 5-sample report: samples 1..4 averaged, sample 5 newest
    s, smp, rep = feed_all(reports)
    assert list(smp["averaged"]) == [False, True, False, False]
    assert list(smp["sample_count"]) == [0, 1, 5, 6]
    # samples 1..4 lie at 1..4 ms: their midpoint is 2.5 ms
    assert smp["t_device_s"].tolist() == pytest.approx([0.0, 2.5e-3, 5e-3, 6e-3])
    assert tuple(smp["accel"][1]) == (9.0, 9.0, 9.0)
    # folded into the average is delivered, not dropped: 2 individual + 4 averaged + 0 dropped = the span 7
    assert s.stats.averaged_samples == 4 and s.stats.dropped_samples == 0
    assert s.stats.samples - 1 + s.stats.averaged_samples + s.stats.dropped_samples == 7
    assert rep["num_samples"][1] == 5


def test_first_report_may_be_averaged() -> None:
    s, smp, _ = feed_all(stream_of([254, 1]))
    assert smp["t_device_s"][0] == 0.0 and smp["averaged"][0]
    assert smp["t_device_s"][1] == pytest.approx(127e-3)  # averaged: midpoint of 0..252 ms = 126; newest 253
    assert s.stats.samples - 1 + s.stats.averaged_samples == 255 and s.stats.dropped_samples == 0


def test_254_cap_loss_is_revealed_by_the_counter() -> None:
    # 300 samples pile up; at 254 the FW discards the average, restarts with the newest, and goes on
    # accumulating: the report carries n = 300 - 253 = 47 and a SampleCount advanced past the loss.
    reports = [tracker(0, 1, 1_000_000), tracker(1 + 253, 47, 1_000_000 + 300_000)]
    s, smp, _ = feed_all(reports)
    assert s.stats.dropped_samples == 253  # the discarded average: never reached the host in any form
    assert s.stats.averaged_samples == 46  # the 46 oldest of the 47 the report carries
    assert s.stats.samples == 3 and s.stats.gaps == 1
    assert smp["t_device_s"][-1] == pytest.approx(0.3)


@pytest.mark.parametrize(
    ("data", "kind"),
    [
        (b"", "empty"),
        (b"\x0b" + bytes(10), "short"),
        (encode_report(Config()), "wrong_id"),
        (b"\x0b\x00\x00\x00" + bytes(60), "bad_num_samples"),
        (b"\x0b\x00\x00\xff" + bytes(60), "bad_num_samples"),
        (b"\x01" + bytes(20), "short"),
    ],
)
def test_malformed_reports_are_counted_logged_and_skipped(data: bytes, kind: str) -> None:
    log = Recorder()
    good = stream_of([1, 1])
    s, smp, _ = feed_all([good[0], data, data, good[1]], log=log)
    assert s.stats.malformed_reports == 2 and s.stats.malformed_by_kind == {kind: 2}
    assert len(smp) == 2 and s.stats.gaps == 0
    assert log.kinds() == [f"malformed:{kind}"] * 2


def test_default_log_is_rate_limited(caplog: pytest.LogCaptureFixture) -> None:
    s = SampleStream()
    with caplog.at_level(logging.WARNING, logger="riftd.drivers"):
        for _ in range(50):
            s.feed(b"\x0b\x01", 0.0)
    assert s.stats.malformed_by_kind == {"short": 50}
    assert len(caplog.records) == 1 and "64" in caplog.records[0].getMessage()


def test_stats_snapshot_is_detached_from_the_live_counters() -> None:
    s = SampleStream(log=Recorder())
    s.feed(b"\x0b\x01", 0.0)
    snap = s.stats_snapshot()
    s.feed(b"\x0b\x01", 0.0)
    assert snap.malformed_reports == 1 and snap.malformed_by_kind == {"short": 1}
    assert s.stats.malformed_reports == 2 and s.stats.malformed_by_kind == {"short": 2}


def test_device_restart_resyncs_the_timeline() -> None:
    before = stream_of([1] * 5, sc0=1000, ts0=900_000_000)
    after = stream_of([1] * 12, sc0=7, ts0=50_000)  # clock and counter restarted
    t_host = np.r_[np.arange(5) * 1e-3, 2.0 + np.arange(12) * 1e-3]
    log = Recorder()
    s, smp, _ = feed_all(before + after, log=log, t_host=t_host)
    assert log.kinds() == ["out_of_order"] * 7 + ["resync"] and s.stats.gaps == 1
    t = smp["t_device_s"]
    assert np.all(np.diff(t) > 0)
    assert t[5] == pytest.approx(t[4] + (2.007 - 0.004))  # continued by the host time elapsed
    assert len(smp) == 5 + 5 and s.stats.out_of_order_reports == 7
    assert smp["sample_count"][5] % 65536 == 14  # the unwrapped counter keeps the raw low bits


def test_reset_continues_a_consistent_clock() -> None:
    reports = stream_of([1] * 10)
    s = SampleStream(log=Recorder())
    for i, r in enumerate(reports[:4]):
        s.feed(r, i * 1e-3)
    s.reset()
    b = s.feed(reports[7], 7e-3)
    assert b.samples["sample_count"][0] == 7 and s.stats.dropped_samples == 3
    assert b.samples["t_device_s"][0] == pytest.approx(7e-3)


def test_frame_and_tracking_fields_unwrap_onto_the_device_timeline() -> None:
    ts0 = (1 << 32) - 3000
    reports = [
        tracker(
            k, 1, ts0 + 1000 * k, frame=(65535 + k // 2, ts0 - 500 + 1000 * k), tracking=(k, ts0 + 1000 * k)
        )
        for k in range(8)
    ]
    _, _, rep = feed_all(reports)
    assert list(rep["frame_count"]) == [65535 + k // 2 for k in range(8)]
    assert rep["frame_t_device_s"] == pytest.approx(rep["t_device_s"] - 0.5e-3)
    assert rep["tracking_t_device_s"] == pytest.approx(rep["t_device_s"])
    assert list(rep["tracking_count"]) == list(range(8))


def dk1(ts_ms: int, n: int) -> bytes:
    k = min(n, 3)
    vs = [value(ts_ms + i) for i in range(k)] + [(0.0, 0.0, 0.0)] * (3 - k)
    slots = (vs[0], vs[1], vs[2])
    return encode_report(Dk1Report(num_samples=n, timestamp_ms=ts_ms & 0xFFFF, accel=slots, gyro=slots))


def test_dk1_reports() -> None:
    # 8 DK1-format reports in a row: the stream switches format and delivers all of them
    lead = [dk1(65530 + k, 1) for k in range(4)]
    s, smp, rep = feed_all([*lead, dk1(65534, 2), dk1(0, 3), dk1(3, 6), dk1(9, 1)])
    assert s.stats.foreign_format_reports == 0 and s.stats.reports == 8
    assert list(smp["sample_count"][4:]) == [65534, 65535, 65536, 65537, 65538, 65539, 65543, 65544, 65545]
    assert list(smp["averaged"][4:]) == [False] * 5 + [True, False, False, False]
    # averaged slot: samples 65539..65542 (at 9..12 ms), midpoint 10.5 ms
    assert (smp["t_device_s"] * 1e3).tolist() == pytest.approx([0, 1, 2, 3, 4, 5, 6, 7, 8, 10.5, 13, 14, 15])
    assert s.stats.averaged_samples == 4 and s.stats.dropped_samples == 0
    assert np.isnan(rep["frame_t_device_s"]).all()


# ------------------------------------------------------------------------------------------------------
# feed_array must equal feed one by one, on adversarial streams.

SAMPLE_COUNTS = st.sampled_from([1, 1, 1, 2, 2, 3, 7, 254])
ops = st.lists(
    st.one_of(
        st.tuples(st.just("ok"), SAMPLE_COUNTS),
        st.tuples(st.just("run"), st.lists(SAMPLE_COUNTS, min_size=2, max_size=12)),
        st.tuples(st.just("run"), st.lists(SAMPLE_COUNTS, min_size=2, max_size=12)),
        st.tuples(st.just("gap"), st.integers(1, 300)),
        st.tuples(st.just("dup"), st.just(0)),
        st.tuples(st.just("swap"), st.just(0)),
        st.tuples(st.just("garbage"), st.integers(0, 4)),
        st.tuples(st.just("restart"), st.integers(0, 1 << 32)),
        st.tuples(st.just("stall"), st.integers(60_000, 200_000)),
        st.tuples(st.just("dk1"), st.integers(1, 6)),
        st.tuples(st.just("shuffle"), st.permutations(range(4))),
        st.tuples(st.just("flip"), st.tuples(st.integers(0, 63), st.integers(1, 255))),
    ),
    min_size=1,
    max_size=60,
)
GARBAGE = [b"", b"\x0b\x00\x00", encode_report(Config()), b"\x0b\x00\x00\x00" + bytes(60), bytes(64)]


Op = tuple[str, Any]  # (what, its argument): see ``ops``


def build(ops_list: list[Op], sc0: int, ts0: int) -> list[bytes]:
    reports: list[bytes] = []
    sc, ts = sc0, ts0
    for op, arg in ops_list:
        for n in arg if op == "run" else [arg] if op == "ok" else []:
            ts += 1000 * n
            reports.append(tracker(sc, n, ts, frame=(sc // 16, ts - 300), tracking=(sc // 17, ts - 200)))
            sc += n
        if op in ("gap", "stall"):
            sc += arg
            ts += 1000 * arg
        elif op == "dup" and reports:
            reports.append(reports[-1])
        elif op == "swap" and len(reports) >= 2:
            reports[-1], reports[-2] = reports[-2], reports[-1]
        elif op == "garbage":
            reports.append(GARBAGE[arg])
        elif op == "restart":
            ts, sc = arg, arg & 0xFFFF
        elif op == "dk1":
            reports.append(dk1(sc, arg))
            sc += arg
        elif op == "shuffle" and len(reports) >= 4:  # reordering deeper than a swap
            reports[-4:] = [reports[-4 + k] for k in arg]
        elif op == "flip" and reports:  # corrupt one byte of the last report
            pos, mask = arg
            last = bytearray(reports[-1])
            if pos < len(last):
                last[pos] ^= mask
            reports[-1] = bytes(last)
    return reports


def _same(a: NDArray[Any], b: NDArray[Any]) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@settings(max_examples=400, deadline=None)
@given(
    ops,
    st.integers(0, 0xFFFF),
    st.integers(0, 0xFFFFFFFF),
    st.integers(1, 4),
    st.booleans(),
    st.sampled_from([3, 16, 4096]),
    st.sampled_from([0, 8]),
)
def test_feed_array_equals_feed(
    ops_list: list[Op], sc0: int, ts0: int, pieces: int, as_list: bool, block: int, scalar_max: int
) -> None:
    """``scalar_max`` 0: every chunk through the vectorised decoder, however small; 8: the default, small
    chunks one by one."""
    from riftd.drivers.dk2 import stream as stream_mod

    reports = build(ops_list, sc0, ts0)
    if not reports:
        return
    saved = stream_mod._BLOCK, stream_mod.SCALAR_MAX
    stream_mod._BLOCK, stream_mod.SCALAR_MAX = block, scalar_max
    try:
        _check_feed_array_equals_feed(reports, pieces, as_list)
    finally:
        stream_mod._BLOCK, stream_mod.SCALAR_MAX = saved


def _check_feed_array_equals_feed(reports: list[bytes], pieces: int, as_list: bool) -> None:
    t_host = np.cumsum(np.full(len(reports), 1e-3))
    log1, log2 = Recorder(), Recorder()
    s1, smp1, rep1 = feed_all(reports, log=log1, t_host=t_host)
    s2 = SampleStream(log=log2)
    cuts = np.linspace(0, len(reports), pieces + 1).astype(int)
    batches = []
    for a, b in itertools.pairwise(cuts):
        chunk = reports[a:b]
        rows: NDArray[np.uint8] | list[bytes] = chunk
        # the [N, 64] array form (DK1 reports padded); other short reports need a list
        if not as_list and not any(len(r) < 64 and not (r[:1] == b"\x01" and len(r) >= 62) for r in chunk):
            rows = np.frombuffer(b"".join(r.ljust(64, b"\0")[:64] for r in chunk), np.uint8).reshape(-1, 64)
        batches.append(s2.feed_array(rows, t_host[a:b]))
    smp2 = np.concatenate([x.samples for x in batches])
    rep2 = np.concatenate([x.reports for x in batches])
    assert s1.stats == s2.stats
    assert _same(smp1, smp2)
    assert _same(rep1, rep2)
    assert log1.calls == log2.calls


def test_feed_array_large_clean_stream_matches_and_counts() -> None:
    reports = stream_of(([1] * 9 + [2]) * 300, sc0=65000, ts0=(1 << 32) - 1_000_000)
    arr = np.frombuffer(b"".join(reports), np.uint8).reshape(-1, 64)
    s1, smp1, rep1 = feed_all(reports)
    s2 = SampleStream(log=Recorder())
    b = s2.feed_array(arr, np.arange(len(arr)) * 1e-3)
    assert _same(smp1, b.samples) and _same(rep1, b.reports) and s1.stats == s2.stats
    assert len(b.samples) == 3300 and s2.stats.gaps == 0
    assert np.allclose(np.diff(b.samples["t_device_s"]), 1e-3)


def test_feed_array_rejects_mismatched_host_times() -> None:
    with pytest.raises(ValueError, match="host times"):
        SampleStream().feed_array(np.zeros((3, 64), np.uint8), np.zeros(2))
    assert len(SampleStream().feed_array(np.zeros((0, 64), np.uint8), np.zeros(0))) == 0


def _accounted(s: SampleStream) -> int:
    st_ = s.stats
    return (
        st_.reports
        + st_.duplicate_reports
        + st_.out_of_order_reports
        + st_.malformed_reports
        + st_.foreign_format_reports
    )


@settings(max_examples=100, deadline=None)
@given(ops, st.integers(0, 0xFFFF), st.integers(0, 0xFFFFFFFF))
def test_every_report_is_accounted_for_exactly_once(ops_list: list[Op], sc0: int, ts0: int) -> None:
    reports = build(ops_list, sc0, ts0)
    s, smp, rep = feed_all(reports)
    assert _accounted(s) == len(reports)
    assert len(rep) == s.stats.reports and len(smp) == s.stats.samples
    assert smp["t_device_s"][:1].tolist() in ([], [0.0])


clean_ops = st.lists(
    st.one_of(
        st.tuples(st.just("ok"), st.sampled_from([1, 1, 2, 3, 17, 254])),
        st.tuples(st.just("run"), st.lists(st.sampled_from([1, 1, 2, 3, 17, 254]), min_size=2, max_size=12)),
        st.tuples(st.just("gap"), st.integers(1, 300)),
        st.tuples(st.just("stall"), st.integers(60_000, 200_000)),
        st.tuples(st.just("dup"), st.just(0)),
        st.tuples(st.just("swap"), st.just(0)),
        st.tuples(st.just("garbage"), st.integers(0, 4)),
    ),
    min_size=1,
    max_size=60,
)


@settings(max_examples=100, deadline=None)
@given(clean_ops, st.integers(0, 0xFFFF), st.integers(0, 0xFFFFFFFF))
def test_without_restarts_time_and_counter_only_advance_and_the_counter_span_is_explained(
    ops_list: list[Op], sc0: int, ts0: int
) -> None:
    reports = build(ops_list, sc0, ts0)
    s, smp, rep = feed_all(reports)
    if not len(rep):
        return
    assert np.all(np.diff(smp["t_device_s"]) > 0)
    assert np.all(np.diff(smp["sample_count"]) > 0)
    span = rep["sample_count"][-1] + rep["num_samples"][-1] - rep["sample_count"][0]
    individual = s.stats.samples - int(np.count_nonzero(smp["averaged"]))
    assert individual + s.stats.averaged_samples + s.stats.dropped_samples == span
    # Every emitted sample sits where the generator put it: 1 ms per sample number (averaged: midpoint).
    k = smp["sample_count"] - smp["sample_count"][0]
    expect_ms = k.astype(float)
    avg = smp["averaged"]
    if avg.any():  # an averaged slot's counter is its first sample's; it sits n/2 - 1/2 ms later
        n_of = np.repeat(rep["num_samples"], np.where(rep["num_samples"] >= 2, 2, 1))
        expect_ms[avg] += (n_of[avg] - 2) / 2.0
    if avg[0]:
        expect_ms -= expect_ms[0]
    assert np.allclose(smp["t_device_s"] * 1e3, expect_ms, atol=1e-6)
    # ... and carries the values the generator encoded for its sample number (exactly).
    single = ~avg
    assert [tuple(a) for a in smp["accel"][single]] == [value(int(k)) for k in smp["sample_count"][single]]
    assert np.array_equal(smp["accel"][avg], np.full((int(avg.sum()), 3), 9.0))
    assert s.stats.gaps == 0 or s.stats.dropped_samples > 0


fuzz_report = st.one_of(
    st.binary(max_size=80),
    st.builds(
        lambda sc, n, ts: tracker(sc, n, ts),
        st.integers(0, 0xFFFF),
        st.integers(1, 254),
        st.integers(0, 0xFFFFFFFF),
    ),
    st.builds(
        lambda b, i, v: bytes(b[:i]) + bytes([v]) + bytes(b[i + 1 :]),
        st.just(tracker(100, 2, 5_000_000)),
        st.integers(0, 63),
        st.integers(0, 255),
    ),
    st.builds(lambda ts, n: dk1(ts, n), st.integers(0, 0xFFFF), st.integers(0, 255)),
)


@settings(max_examples=400, deadline=None)
@given(st.lists(fuzz_report, max_size=40), st.lists(st.floats(allow_nan=True), min_size=40, max_size=40))
def test_arbitrary_bytes_never_crash_and_both_paths_agree(reports: list[bytes], hosts: list[float]) -> None:
    t_host = np.array(hosts[: len(reports)], dtype=np.float64)
    s1, smp1, rep1 = feed_all(reports, t_host=t_host)
    s2 = SampleStream(log=Recorder())
    b = s2.feed_array(list(reports), t_host)
    assert s1.stats == s2.stats and _accounted(s1) == len(reports)
    assert _same(smp1, b.samples) and _same(rep1, b.reports)


@pytest.mark.parametrize("back_us", [500_000, 100_000_000])
def test_a_clock_that_goes_back_for_eight_reports_resyncs(back_us: int) -> None:
    r = stream_of([1] * 4, ts0=200_000_000)
    stale = tracker(0, 1, 1_000)  # one stale report: skipped, the timeline does not move
    after = [tracker(4 + k, 1, 200_000_000 - back_us + 1000 * k) for k in range(10)]  # restarted clock
    log = Recorder()
    s, smp, _ = feed_all([*r, stale, r[3], *after], log=log)
    assert s.stats.duplicate_reports == 1  # r[3] again: the stale report did not become the reference
    assert s.stats.out_of_order_reports == 1 + 7 and s.stats.gaps == 1
    assert log.kinds().count("resync") == 1
    assert len(smp) == 4 + 3  # the 8th restarted report resyncs, the next two follow it
    assert np.all(np.diff(smp["t_device_s"]) > 0)


def test_reset_with_a_restarted_clock_resyncs() -> None:
    r = stream_of([1] * 4, ts0=100_000_000)
    s = SampleStream(log=Recorder())
    for i, x in enumerate(r):
        s.feed(x, i * 1e-3)
    s.reset()
    b = s.feed(tracker(0, 1, 2_000_000), 0.5)  # device restarted: clock 98 s behind, host says 0.5 s later
    assert s.stats.gaps == 1 and s.stats.dropped_samples == 0
    assert b.samples["t_device_s"][0] == pytest.approx(3e-3 + 0.5 - 3e-3)


def test_feed_accepts_bytearray_and_memoryview() -> None:
    r = stream_of([2, 1])
    s = SampleStream(log=Recorder())
    assert len(s.feed(bytearray(r[0]), 0.0)) == 2
    assert len(s.feed(memoryview(r[1]), 0.001)) == 1


def test_stray_dk1_report_changes_nothing_and_is_counted_and_logged() -> None:
    # A DK1-format report carrying no new sample between DK2 reports: not a format change (a DK2 switches
    # only when told, and then every report changes), so counters and the device timeline go on untouched.
    r = stream_of([1, 2, 1, 1, 2])
    reports = [r[0], r[1], dk1(500, 2), r[2], r[3], r[4]]
    t_host = np.arange(6) * 1e-3
    log = Recorder()
    s1, smp1, rep1 = feed_all(reports, log=log, t_host=t_host)
    _s0, smp0, rep0 = feed_all(r, t_host=np.delete(t_host, 2))
    assert _same(smp1, smp0) and _same(rep1, rep0)
    assert s1.stats.foreign_format_reports == 1 and s1.stats.gaps == 0 and s1.stats.malformed_reports == 0
    assert log.kinds() == ["foreign_format"]
    s2 = SampleStream(log=Recorder())
    b = s2.feed_array(reports, t_host)
    assert s1.stats == s2.stats and _same(smp1, b.samples) and _same(rep1, b.reports)


@pytest.mark.parametrize("path", ["feed", "feed_array"])
def test_a_real_format_switch_delivers_every_report_after_it(path: str) -> None:
    from riftd.drivers.dk2.stream import FORMAT_SWITCH_AFTER

    r = stream_of([1, 1])
    d1 = [dk1(3 + k, 1) for k in range(FORMAT_SWITCH_AFTER + 2)]
    reports = [*r, *d1]
    t_host = np.arange(len(reports)) * 1e-3
    if path == "feed":
        s, smp, _rep = feed_all(reports, t_host=t_host)
    else:
        s = SampleStream(log=Recorder())
        b = s.feed_array(reports, t_host)
        smp, _rep = b.samples, b.reports
    assert s.stats.reports == len(reports) and s.stats.foreign_format_reports == 0
    assert s.stats.gaps == 1  # the switch resyncs once
    assert list(smp["sample_count"][2:]) == list(range(3, 3 + len(d1)))
    assert np.all(np.diff(smp["t_device_s"]) > 0)


def test_feed_array_in_blocks_matches_feed(monkeypatch: pytest.MonkeyPatch) -> None:
    from riftd.drivers.dk2 import stream as stream_mod

    monkeypatch.setattr(stream_mod, "_BLOCK", 5)
    plan = [
        ("run", [1, 2, 1, 1, 3, 1]),
        ("dup", 0),
        ("garbage", 1),
        ("gap", 9),
        ("run", [2, 2, 254, 1]),
        ("swap", 0),
        ("run", [1] * 13),
        ("dk1", 2),
        ("run", [1, 1]),
    ]
    reports = build(plan, 65000, (1 << 32) - 20_000)
    t_host = np.arange(len(reports)) * 1e-3
    s1, smp1, rep1 = feed_all(reports, t_host=t_host)
    s2 = SampleStream(log=Recorder())
    b = s2.feed_array(reports, t_host)
    assert len(reports) > 5 * 5 and s1.stats == s2.stats
    assert _same(smp1, b.samples) and _same(rep1, b.reports)


@pytest.mark.parametrize("host_gap_s", [0.001, 10.0])
def test_reset_between_arrays_matches_feed(host_gap_s: float) -> None:
    # After a reconnect the next report looks like an ordinary successor by its counter and clock; it
    # continues the timeline only if the host time agrees (0.001 s), else it resyncs (10 s).
    reports = stream_of([1] * 8)
    t_host = np.arange(8) * 1e-3
    t_host[4:] += host_gap_s
    s1, s2 = SampleStream(log=Recorder()), SampleStream(log=Recorder())
    out1 = [s1.feed(r, t) for r, t in zip(reports[:4], t_host[:4], strict=True)]
    out2 = [s2.feed_array(reports[:4], t_host[:4])]
    s1.reset()
    s2.reset()
    out1 += [s1.feed(r, t) for r, t in zip(reports[4:], t_host[4:], strict=True)]
    out2.append(s2.feed_array(reports[4:], t_host[4:]))
    smp1 = np.concatenate([b.samples for b in out1])
    smp2 = np.concatenate([b.samples for b in out2])
    assert s1.stats == s2.stats and _same(smp1, smp2)
    assert s1.stats.gaps == (0 if host_gap_s < 1 else 1)


def test_dk1_duplicates_out_of_order_and_gaps() -> None:
    reports = [dk1(65528, 1), dk1(65529, 1), dk1(65530, 3), dk1(65530, 3), dk1(65533, 3), dk1(65531, 1)]
    s, smp, _ = feed_all([*reports, dk1(2, 1), dk1(3, 2)])
    assert s.stats.duplicate_reports == 1 and s.stats.out_of_order_reports == 1
    assert s.stats.dropped_samples == 2 and s.stats.gaps == 1  # 65536 and 65537 (0 and 1) never came
    assert list(smp["sample_count"]) == [*range(65528, 65536), 65538, 65539, 65540]
    assert np.allclose(smp["t_device_s"] * 1e3, smp["sample_count"] - 65528)


def test_windows_n_plus_one_reports_are_accepted() -> None:
    r = stream_of([1, 2])
    s, smp, _ = feed_all([r[0] + b"\0", dk1(1, 1).ljust(64, b"\0"), r[1] + b"\0"])
    assert s.stats.malformed_reports == 0 and s.stats.reports == 2 and len(smp) == 3
    assert s.stats.foreign_format_reports == 1  # well-formed, read, and held as the other format


# ------------------------------------------------------------------------------------------------------
# One stray report (foreign format or malformed) anywhere leaves every other output row as it was.

dk2_only_ops = st.lists(
    st.one_of(
        st.tuples(st.just("ok"), SAMPLE_COUNTS),
        st.tuples(st.just("run"), st.lists(SAMPLE_COUNTS, min_size=2, max_size=12)),
        st.tuples(st.just("gap"), st.integers(1, 300)),
        st.tuples(st.just("dup"), st.just(0)),
        st.tuples(st.just("swap"), st.just(0)),
        st.tuples(st.just("restart"), st.integers(0, 1 << 32)),
        st.tuples(st.just("stall"), st.integers(60_000, 200_000)),
        st.tuples(st.just("shuffle"), st.permutations(range(4))),
    ),
    min_size=1,
    max_size=40,
)
stray_report = st.one_of(
    st.builds(dk1, st.integers(0, 0xFFFF), st.integers(1, 6)),  # DK1 format, any counter
    st.sampled_from(GARBAGE),
    st.binary(min_size=0, max_size=70).map(lambda b: b"\x0b" + b[:40]),  # a truncated DK2 report
)


@settings(max_examples=150, deadline=None)
@given(dk2_only_ops, st.integers(0, 0xFFFF), st.integers(0, 0xFFFFFFFF), stray_report, st.floats(0, 1))
def test_one_stray_report_anywhere_changes_no_other_output_row(
    ops_list: list[Op], sc0: int, ts0: int, stray: bytes, where: float
) -> None:
    reports = build(ops_list, sc0, ts0)
    t_host: list[float] = np.cumsum(np.full(len(reports), 1e-3)).tolist()
    pos = round(where * len(reports))
    with_stray = [*reports[:pos], stray, *reports[pos:]]
    t_stray = [*t_host[:pos], t_host[pos - 1] + 0.0005 if pos else 0.0, *t_host[pos:]]
    log0, log1 = Recorder(), Recorder()
    s0, smp0, rep0 = feed_all(reports, log=log0, t_host=np.array(t_host))
    s1, smp1, rep1 = feed_all(with_stray, log=log1, t_host=np.array(t_stray))
    assert _same(smp0, smp1) and _same(rep0, rep1)
    a, b = s0.stats.as_dict(), s1.stats.as_dict()
    extra = {k for k in a if a[k] != b[k]}
    assert extra in ({"foreign_format_reports"}, {"malformed_reports", "malformed_by_kind"})
    sa, sb = s0.stats, s1.stats
    assert (sb.foreign_format_reports + sb.malformed_reports) - (
        sa.foreign_format_reports + sa.malformed_reports
    ) == 1
    # counted and logged once: the stray adds exactly one log call, every other call is unchanged
    assert len(log1.calls) == len(log0.calls) + 1
    s2 = SampleStream(log=Recorder())
    b2 = s2.feed_array(with_stray, np.array(t_stray))
    assert s2.stats == s1.stats and _same(b2.samples, smp1) and _same(b2.reports, rep1)


def test_splice_continues_counter_and_timeline_without_anomalies() -> None:
    r = stream_of([1, 2, 1, 3, 1], sc0=65530, ts0=(1 << 32) - 3000)
    log = Recorder()
    s1, s2 = SampleStream(log=log), SampleStream(log=Recorder())
    t = np.arange(len(r)) * 1e-3
    out1 = [s1.feed(x, h) for x, h in zip(r, t, strict=True)]
    s1.splice()
    out1 += [s1.feed(x, h + 0.01) for x, h in zip(r, t, strict=True)]
    smp1 = np.concatenate([b.samples for b in out1])
    s2.feed_array(r, t)
    s2.splice()
    b2 = s2.feed_array(r, t + 0.01)
    assert _same(b2.samples, smp1[len(smp1) // 2 :]) and s1.stats == s2.stats
    assert log.calls == [] and s1.stats.gaps == 0 and s1.stats.out_of_order_reports == 0
    k = smp1["sample_count"]
    assert k[len(k) // 2] == k[len(k) // 2 - 1] + 1 and np.all(np.diff(smp1["t_device_s"]) > 0)
