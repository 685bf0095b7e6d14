"""DK2 tracker reports (IN report 11) packed in bulk: the firmware's 64-byte layout (docs/dk2-protocol.md
section 2) from integer columns, vectorised in numpy for the simulators that make thousands a second.

The layout is cross-checked against ``riftd.drivers.dk2.codec.encode_report`` in the tests.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

REPORT11 = np.dtype(
    [
        ("id", "u1"),
        ("command_id", "<u2"),
        ("num_samples", "u1"),
        ("sample_count", "<u2"),
        ("temperature", "<i2"),
        ("timestamp", "<u4"),
        ("accel0", ">u8"),
        ("gyro0", ">u8"),
        ("accel1", ">u8"),
        ("gyro1", ">u8"),
        ("mag", "<i2", (3,)),
        ("frame_count", "<u2"),
        ("frame_timestamp", "<u4"),
        ("frame_id", "u1"),
        ("tracking_pattern", "u1"),
        ("tracking_count", "<u2"),
        ("tracking_timestamp", "<u4"),
    ]
)
assert REPORT11.itemsize == 64 and REPORT11.fields is not None
#: Byte offset of FrameCount (u16), FrameTimestamp (u32 at +2) and FrameID (u8 at +6): the fields the
#: firmware fills from the panel (its latency tester).
FRAME_FIELDS_AT: int = REPORT11.fields["frame_count"][1]
#: The integer columns ``pack_tracker_reports`` copies as they are (accel and gyro are packed).
PLAIN_FIELDS = (
    "command_id",
    "num_samples",
    "sample_count",
    "temperature",
    "timestamp",
    "mag",
    "frame_count",
    "frame_timestamp",
    "frame_id",
    "tracking_pattern",
    "tracking_count",
    "tracking_timestamp",
)


def pack21_array(v: NDArray[np.integer]) -> NDArray[np.uint64]:
    """[N, 3] signed ints -> [N] uint64 words (x << 43 | y << 22 | z << 1), 21 bits each (docs/dk2-protocol.md 2.2)."""
    u = v.astype(np.int64) & 0x1FFFFF
    words: NDArray[np.uint64] = (
        (u[:, 0].astype(np.uint64) << np.uint64(43))
        | (u[:, 1].astype(np.uint64) << np.uint64(22))
        | (u[:, 2].astype(np.uint64) << np.uint64(1))
    )
    return words


def pack_tracker_reports(fields: Mapping[str, npt.ArrayLike]) -> NDArray[np.uint8]:
    """uint8 [N, 64] report-11 bytes from integer columns: ``num_samples`` [N] (required), ``accel`` and
    ``gyro`` [N, 2, 3] in 1e-4 units (required), ``mag`` [N, 3], the rest [N]; missing columns are 0."""
    n = len(np.asarray(fields["num_samples"]))
    rec = np.zeros(n, REPORT11)
    rec["id"] = 11
    for name in PLAIN_FIELDS:
        if name in fields:
            rec[name] = fields[name]
    accel, gyro = np.asarray(fields["accel"]), np.asarray(fields["gyro"])
    for slot in (0, 1):
        rec[f"accel{slot}"] = pack21_array(accel[:, slot])
        rec[f"gyro{slot}"] = pack21_array(gyro[:, slot])
    return rec.view(np.uint8).reshape(n, 64)


def stamp_frame(report: bytes, frame_count: int, frame_timestamp_us: int, frame_id: int) -> bytes:
    """``report`` (64 bytes, id 11) with its FrameCount, FrameTimestamp and FrameID replaced (wrapped to
    their 16, 32 and 8 bits)."""
    out = bytearray(report)
    at = FRAME_FIELDS_AT
    out[at : at + 2] = (frame_count & 0xFFFF).to_bytes(2, "little")
    out[at + 2 : at + 6] = (frame_timestamp_us & 0xFFFFFFFF).to_bytes(4, "little")
    out[at + 6] = frame_id & 0xFF
    return bytes(out)


def dk1_format(report: bytes) -> bytes:
    """A DK2 report-11 as the firmware emits it in the DK1 format after a SET of report 8 (id 1, 62 bytes;
    firmware in_report.c ``g_format_dk1``): NumSamples at 1, the sample counter at 2 (where the DK1 had
    its ms timestamp), CommandID at 4, temperature at 6, three 16-byte slots from 8, mag at 56; no
    vsync or camera fields. The two DK2 slots fill the first two; with NumSamples > 2 the DK1 firmware
    would average n-2 samples, which the DK2 slots cannot give back, so they stand in (approximate)."""
    if report[:1] != b"\x0b" or len(report) < 50:
        return report
    out = bytearray(62)
    out[0] = 1
    out[1] = report[3]
    out[2:4] = report[4:6]
    out[4:6] = report[1:3]
    out[6:8] = report[6:8]
    out[8:40] = report[12:44]
    out[56:62] = report[44:50]
    return bytes(out)
