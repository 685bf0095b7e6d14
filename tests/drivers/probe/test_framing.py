"""The light probe's framing (docs/probe-protocol.md): CRC, resync after garbage, gaps, wraps."""

from __future__ import annotations

import numpy as np
import pytest
from riftd.drivers.probe.framing import FrameDecoder, crc16_ccitt, encode_frame


def test_crc_matches_the_ccitt_false_check_value() -> None:
    assert crc16_ccitt(b"123456789") == 0x29B1


def test_round_trip_and_resync_after_garbage_and_a_corrupt_frame() -> None:
    a = encode_frame(1, 1000, 500, [10, 20, 30])
    b = bytearray(encode_frame(2, 2500, 500, [40, 50]))
    b[-3] ^= 0xFF  # corrupt one level: CRC fails
    c = encode_frame(3, 3500, 500, [60])
    dec = FrameDecoder()
    stream = b"\x00\xa5junk" + a + bytes(b) + c
    frames = [f for i in range(0, len(stream), 5) for f in dec.feed(stream[i : i + 5])]  # split anywhere
    assert [f.seq for f in frames] == [1, 3]
    assert frames[0].levels.tolist() == [10, 20, 30] and frames[0].t0_s == pytest.approx(1000e-6)
    assert dec.bad_crc == 1 and dec.seq_gaps == 1 and dec.skipped_bytes > 0


def test_sequence_and_clock_wraps_are_unwrapped() -> None:
    dec = FrameDecoder()
    frames = dec.feed(encode_frame(0xFFFF, 0xFFFFFF00, 100, [1]) + encode_frame(0, 0x100, 100, [2]))
    assert [f.seq for f in frames] == [0xFFFF, 0x10000]
    assert frames[1].t0_s - frames[0].t0_s == pytest.approx(0x200 * 1e-6)
    assert dec.seq_gaps == 0


def test_encoder_refuses_bad_sizes() -> None:
    with pytest.raises(ValueError):
        encode_frame(0, 0, 500, np.zeros(0, np.uint16))
    with pytest.raises(ValueError):
        encode_frame(0, 0, 500, np.zeros(256, np.uint16))
