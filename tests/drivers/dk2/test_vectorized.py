"""The numpy decoder equals the scalar decoder on every report, valid or not."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from riftd.drivers.dk2.codec import MalformedReport, TrackerReport, decode_report
from riftd.drivers.dk2.vectorized import ERROR_KINDS, as_report_array, decode_tracker_array


def _assert_row_matches_scalar(row: np.void, data: bytes) -> None:
    try:
        if len(data) and data[0] != 11:
            raise MalformedReport("wrong_id", "")
        ref = decode_report(data)
    except MalformedReport as e:
        assert ERROR_KINDS[row["error"]] == e.kind
        return
    assert isinstance(ref, TrackerReport)
    assert row["error"] == 0
    for name in (
        "command_id",
        "num_samples",
        "sample_count",
        "timestamp_us",
        "frame_count",
        "frame_timestamp_us",
        "frame_id",
        "tracking_pattern",
        "tracking_count",
        "tracking_timestamp_us",
    ):
        assert int(row[name]) == getattr(ref, name), name
    # Exact float equality: both paths compute raw / scale in float64.
    assert float(row["temperature_c"]) == ref.temperature_c
    assert tuple(map(tuple, row["accel"].tolist())) == ref.accel
    assert tuple(map(tuple, row["gyro"].tolist())) == ref.gyro
    assert tuple(row["mag"].tolist()) == ref.mag
    assert np.array_equal(row["accel_raw"] / 1e4, row["accel"])


report = st.one_of(
    st.binary(min_size=64, max_size=64).map(lambda b: b"\x0b" + b[1:]),  # mostly valid id-11 reports
    st.binary(min_size=0, max_size=70),  # anything: wrong ids, short, long
    st.tuples(st.binary(min_size=64, max_size=64), st.sampled_from([0, 1, 254, 255])).map(
        lambda t: b"\x0b" + t[0][1:3] + bytes([t[1]]) + t[0][4:]
    ),
)


@settings(max_examples=200, deadline=None)
@given(st.lists(report, min_size=1, max_size=40))
def test_vectorized_equals_scalar_on_lists(reports: list[bytes]) -> None:
    decoded = decode_tracker_array(reports)
    assert len(decoded) == len(reports)
    for row, data in zip(decoded, reports, strict=True):
        _assert_row_matches_scalar(row, data)


def test_vectorized_equals_scalar_on_a_large_random_array() -> None:
    rng = np.random.default_rng(1)
    buf = rng.integers(0, 256, (3000, 64), dtype=np.uint8)
    buf[:2900, 0] = 11  # the rest keep random ids
    buf[::7, 3] = rng.choice([0, 255], len(buf[::7]))
    decoded = decode_tracker_array(buf)
    for row, data in zip(decoded, buf, strict=True):
        _assert_row_matches_scalar(row, data.tobytes())
    assert (decoded["error"] != 0).sum() > 100


def test_wider_arrays_and_lengths() -> None:
    buf = np.zeros((3, 65), np.uint8)
    buf[:, 0], buf[:, 3] = 11, 1
    arr, lengths = as_report_array(buf)
    assert arr.shape == (3, 64) and (lengths == 64).all()
    assert (decode_tracker_array(buf)["error"] == 0).all()
    arr, lengths = as_report_array([bytes(buf[0]), b"\x0b\x00", b""])
    assert list(lengths) == [65, 2, 0]
    assert [ERROR_KINDS[e] for e in decode_tracker_array(arr, lengths)["error"]] == ["", "short", "empty"]
