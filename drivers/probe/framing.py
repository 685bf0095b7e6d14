"""The probe's binary framing (docs/probe-protocol.md), little-endian:

    A5 5A | ver u8 (=1) | n u8 | seq u16 | t0_us u32 | period_us u16 | n x level u16 | crc u16

``t0_us`` is the probe's free-running microsecond clock at the first sample (wraps every 71.6 min),
``crc`` is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over ver..last level. The decoder resyncs on the
next A5 5A after a bad CRC or length, counts every byte it skipped, every bad frame and every sequence gap,
and unwraps ``t0_us`` and ``seq``.

Bounds: a frame is at most ``MAX_FRAME`` bytes (n is one byte), so the buffer never holds more than one
frame's worth after a feed; ``t0_us`` is unwrapped by its signed 32-bit difference, so a frame whose
clock went backwards (a board reset, a corrupt frame that passed the CRC) is dropped and counted instead
of being read as a 71-minute jump forward. What cannot be a working probe raises ``FramingError``:
``MAX_RESYNC_BYTES`` without a good frame (wrong baud rate, not a probe), or ``MAX_BACKWARDS`` frames in
a row whose clock went backwards.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

SYNC = b"\xa5\x5a"
VERSION = 1
HEADER = struct.Struct("<BBHIH")  # ver, n, seq, t0_us, period_us
MAX_SAMPLES = 255
MAX_FRAME = 2 + HEADER.size + 2 * MAX_SAMPLES + 2  # 524 bytes
MAX_RESYNC_BYTES = 64 * 1024
MAX_BACKWARDS = 20


class FramingError(ValueError):
    """The byte stream is not a working probe's: one line saying what it sent."""


def crc16_ccitt(data: bytes, crc: int = 0xFFFF) -> int:
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def encode_frame(seq: int, t0_us: int, period_us: int, levels: NDArray[np.integer] | list[int]) -> bytes:
    lv = np.asarray(levels, dtype="<u2")
    if not 1 <= lv.size <= MAX_SAMPLES:
        raise ValueError(f"a frame holds 1..{MAX_SAMPLES} samples, got {lv.size}")
    body = HEADER.pack(VERSION, lv.size, seq & 0xFFFF, t0_us & 0xFFFFFFFF, period_us) + lv.tobytes()
    return SYNC + body + struct.pack("<H", crc16_ccitt(body))


@dataclass
class DecodedFrame:
    seq: int  # unwrapped
    t0_s: float  # unwrapped probe time of the first sample
    period_s: float
    levels: NDArray[np.float64]


@dataclass
class FrameDecoder:
    buf: bytearray = field(default_factory=bytearray)
    frames: int = 0
    bad_crc: int = 0
    bad_header: int = 0
    skipped_bytes: int = 0
    seq_gaps: int = 0
    backwards: int = 0  # frames dropped because their clock went backwards
    _seq: int | None = None
    _t_us: int | None = None
    _since_good: int = 0  # bytes skipped since the last good frame
    _backwards_run: int = 0

    def feed(self, data: bytes) -> list[DecodedFrame]:
        self.buf += data
        out: list[DecodedFrame] = []
        while True:
            i = self.buf.find(SYNC)
            if i < 0:
                keep = 1 if self.buf[-1:] == SYNC[:1] else 0
                n = len(self.buf) - keep
                del self.buf[:n]
                self._skip(n)
                return out
            if i:
                del self.buf[:i]
                self._skip(i)
            if len(self.buf) < 2 + HEADER.size:
                return out
            ver, n, seq, t0, period = HEADER.unpack_from(self.buf, 2)
            if ver != VERSION or n == 0 or period == 0:
                self.bad_header += 1
                del self.buf[:2]
                self._skip(2)
                continue
            size = 2 + HEADER.size + 2 * n + 2
            if len(self.buf) < size:
                return out
            body = bytes(self.buf[2 : size - 2])
            (crc,) = struct.unpack_from("<H", self.buf, size - 2)
            if crc != crc16_ccitt(body):
                self.bad_crc += 1
                del self.buf[:2]
                self._skip(2)
                continue
            del self.buf[:size]
            frame = self._accept(seq, t0, period, np.frombuffer(body[HEADER.size :], dtype="<u2"))
            if frame is not None:
                out.append(frame)

    def _skip(self, n: int) -> None:
        self.skipped_bytes += n
        self._since_good += n
        if self._since_good > MAX_RESYNC_BYTES:
            self._since_good = 0
            raise FramingError(
                f"light probe sent over {MAX_RESYNC_BYTES >> 10} KiB without a valid frame "
                f"({self.bad_crc} bad CRCs, {self.bad_header} bad headers, {self.skipped_bytes} bytes skipped): "
                "wrong baud rate, or not a probe speaking docs/probe-protocol.md"
            )

    def _accept(self, seq: int, t0: int, period: int, levels: NDArray[np.uint16]) -> DecodedFrame | None:
        self._since_good = 0
        if self._t_us is not None:
            # signed 32-bit difference: a wrap forward is small and positive, a step back negative
            d = ((t0 - self._t_us + (1 << 31)) & 0xFFFFFFFF) - (1 << 31)
            if d <= 0:
                self.backwards += 1
                self._backwards_run += 1
                if self._backwards_run >= MAX_BACKWARDS:
                    raise FramingError(
                        f"light probe's clock went backwards in {self._backwards_run} frames in a row "
                        f"({self.backwards} in all): the board restarted or its clock is broken"
                    )
                return None
        self._backwards_run = 0
        if self._seq is None:
            useq = seq
        else:
            step = (seq - self._seq) & 0xFFFF
            useq = self._seq + step
            if step != 1:
                self.seq_gaps += 1
        if self._t_us is None:
            ut = t0
        else:
            ut = self._t_us + (((t0 - self._t_us + (1 << 31)) & 0xFFFFFFFF) - (1 << 31))
        self._seq, self._t_us = useq, ut
        self.frames += 1
        return DecodedFrame(useq, ut * 1e-6, period * 1e-6, levels.astype(np.float64))

    def as_dict(self) -> dict[str, int]:
        return {
            "frames": self.frames,
            "bad_crc": self.bad_crc,
            "bad_header": self.bad_header,
            "skipped_bytes": self.skipped_bytes,
            "seq_gaps": self.seq_gaps,
            "backwards": self.backwards,
        }
