"""The light probe's framing (docs/probe-protocol.md) under attack: bad framing, the largest declared
length, timestamps going backwards, a probe that floods. Each has a bound, a clear one-line reason, and
the run stops (the probe reader's ProbeError fails the run: tests/hil/test_probe_options.py shows the
runner's side). The decoder is fed bytes directly; the serial reader runs on pyserial's ``loop://``
port with an injected host clock, so nothing here waits on the wall clock."""

from __future__ import annotations

import pytest
from riftd.drivers.probe.framing import (
    MAX_BACKWARDS,
    MAX_FRAME,
    MAX_RESYNC_BYTES,
    SYNC,
    FrameDecoder,
    FramingError,
    crc16_ccitt,
    encode_frame,
)
from riftd.drivers.probe.serial_probe import MAX_RATE_HZ, ProbeError, SerialProbe


def test_garbage_without_a_valid_frame_is_bounded_and_named() -> None:
    dec = FrameDecoder()
    with pytest.raises(FramingError, match="without a valid frame") as err:
        for _ in range(MAX_RESYNC_BYTES // 4096 + 2):
            dec.feed(b"\x00\x11" * 2048)
    assert "\n" not in str(err.value)
    assert len(dec.buf) <= 1  # nothing kept but a possible half sync


def test_sync_bytes_with_bad_headers_and_crcs_count_and_are_bounded() -> None:
    """A stream of syncs followed by nonsense: every one is a bad frame, the buffer never holds more
    than one frame's worth, and the run of them is refused."""
    dec = FrameDecoder()
    bad = SYNC + bytes([2, 10]) + b"\x00" * 10  # version 2
    with pytest.raises(FramingError):
        for _ in range(MAX_RESYNC_BYTES):
            dec.feed(bad)
            assert len(dec.buf) <= MAX_FRAME
    assert dec.bad_header > 1000 and dec.frames == 0


def test_the_largest_declared_length_waits_for_its_bytes_only() -> None:
    """n is one byte: the largest frame a header can declare is 524 bytes, so a header claiming it
    makes the decoder wait for at most that much; a bad CRC then costs two bytes and a resync."""
    dec = FrameDecoder()
    header = SYNC + bytes([1, 255]) + b"\x01\x00" + b"\x00" * 4 + b"\xf4\x01"
    assert dec.feed(header + b"\x00" * 100) == []
    assert len(dec.buf) < MAX_FRAME
    good = encode_frame(2, 1000, 500, [7])
    frames = dec.feed(b"\x00" * (MAX_FRAME - len(dec.buf)) + good)  # the bogus frame's CRC fails
    assert [f.seq for f in frames] == [2] and dec.bad_crc >= 1


def test_a_clock_going_backwards_is_dropped_and_counted_not_unwrapped_forward() -> None:
    dec = FrameDecoder()
    frames = dec.feed(encode_frame(1, 5_000_000, 500, [1, 2]) + encode_frame(2, 4_000_000, 500, [3]))
    frames += dec.feed(encode_frame(3, 5_010_000, 500, [4]))
    assert [f.seq for f in frames] == [1, 3] and dec.backwards == 1
    assert frames[1].t0_s - frames[0].t0_s == pytest.approx(0.010)  # not a 71-minute jump


def test_a_clock_that_keeps_going_backwards_is_refused() -> None:
    dec = FrameDecoder()
    dec.feed(encode_frame(0, 10_000_000, 500, [1]))
    with pytest.raises(FramingError, match="backwards"):
        for k in range(1, MAX_BACKWARDS + 1):
            dec.feed(encode_frame(k, 10_000_000 - 1000 * k, 500, [1]))


def test_a_forged_crc_over_a_zero_period_is_refused_as_a_bad_header() -> None:
    body = bytes([1, 1]) + b"\x00\x00" + b"\x00" * 4 + b"\x00\x00" + b"\x01\x00"
    frame = SYNC + body + crc16_ccitt(body).to_bytes(2, "little")
    dec = FrameDecoder()
    assert dec.feed(frame) == [] and dec.bad_header == 1


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _probe() -> tuple[SerialProbe, _Clock]:
    clock = _Clock()
    probe = SerialProbe("loop://", clock=clock)
    probe.open()
    return probe, clock


def _write(probe: SerialProbe, data: bytes) -> None:
    port = probe._port  # loop:// echoes what is written: the probe's bytes as they would arrive
    assert port is not None
    port.write(data)


def test_a_probe_that_floods_stops_the_run_with_its_rate() -> None:
    probe, clock = _probe()
    try:
        seq, t_us = 0, 0
        with pytest.raises(ProbeError, match="floods") as err:
            for _ in range(200):  # 255 samples per frame, 50 frames per host "second"
                for _ in range(50):
                    _write(probe, encode_frame(seq, t_us, 2, [100] * 255))  # a 500 kHz claim
                    seq, t_us = seq + 1, t_us + 510
                    probe.read(0.0)
                clock.t += 0.5
        assert f"{MAX_RATE_HZ / 1000:g} kHz" in str(err.value) and "\n" not in str(err.value)
    finally:
        probe.close()


def test_a_probe_clock_running_ahead_of_the_host_is_refused() -> None:
    probe, clock = _probe()
    try:
        with pytest.raises(ProbeError, match="cannot be mapped"):
            for k in range(300):  # 20 samples per 10 ms of host time, but 100 ms of probe time each
                _write(probe, encode_frame(k, k * 100_000, 5000, [100] * 20))
                probe.read(0.0)
                clock.t += 0.01
    finally:
        probe.close()


def test_a_garbage_stream_through_the_reader_is_a_probe_error() -> None:
    probe, _clock = _probe()
    try:
        with pytest.raises(ProbeError, match="without a valid frame"):
            for _ in range(MAX_RESYNC_BYTES // 1024 + 2):
                _write(probe, b"\x5a" * 1024)
                probe.read(0.0)
    finally:
        probe.close()
