"""Vectorized decoder for many DK2 tracker IN reports (id 11) at once, for fast replay.

The little-endian integer fields are read through a zero-copy structured view of the ``[N, 64]`` byte
array; the packed 21-bit triplets (§2.2) are read as big-endian u64 words and split with shifts. SI values
use the same arithmetic as the scalar codec (``raw / scale`` in float64), so every field equals
:func:`riftd.drivers.dk2.codec.decode_report` exactly. Rows the scalar decoder would reject carry a
nonzero ``error`` code (``ERROR_KINDS[code]`` is the ``MalformedReport.kind``); their other fields are
whatever the bytes say and must be ignored.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from riftd.drivers.dk2.codec import MAX_NUM_SAMPLES, TrackerReport

ERROR_KINDS: tuple[str, ...] = ("", "empty", "wrong_id", "short", "bad_num_samples")
ERR_OK, ERR_EMPTY, ERR_WRONG_ID, ERR_SHORT, ERR_BAD_NUM_SAMPLES = range(5)
REPORT_SIZE = 64

#: Decoded tracker reports: the raw integers plus SI views (accel/gyro [slot, axis]).
TRACKER_DTYPE = np.dtype(
    [
        ("error", "u1"),
        ("command_id", "u2"),
        ("num_samples", "u1"),
        ("sample_count", "u2"),
        ("temperature_raw", "i2"),
        ("temperature_c", "f8"),
        ("timestamp_us", "u4"),
        ("accel_raw", "i4", (2, 3)),
        ("accel", "f8", (2, 3)),
        ("gyro_raw", "i4", (2, 3)),
        ("gyro", "f8", (2, 3)),
        ("mag_raw", "i2", (3,)),
        ("mag", "f8", (3,)),
        ("frame_count", "u2"),
        ("frame_timestamp_us", "u4"),
        ("frame_id", "u1"),
        ("tracking_pattern", "u1"),
        ("tracking_count", "u2"),
        ("tracking_timestamp_us", "u4"),
    ]
)

# Byte layout of report 11 (§2.1) as a structured view; triplets as big-endian words.
_WIRE = np.dtype(
    {
        "names": [
            "report_id",
            "command_id",
            "num_samples",
            "sample_count",
            "temperature",
            "timestamp_us",
            "a0",
            "g0",
            "a1",
            "g1",
            "mag",
            "frame_count",
            "frame_timestamp_us",
            "frame_id",
            "tracking_pattern",
            "tracking_count",
            "tracking_timestamp_us",
        ],
        "formats": [
            "u1",
            "<u2",
            "u1",
            "<u2",
            "<i2",
            "<u4",
            ">u8",
            ">u8",
            ">u8",
            ">u8",
            ("<i2", (3,)),
            "<u2",
            "<u4",
            "u1",
            "u1",
            "<u2",
            "<u4",
        ],
        "offsets": [0, 1, 3, 4, 6, 8, 12, 20, 28, 36, 44, 50, 52, 56, 57, 58, 60],
        "itemsize": REPORT_SIZE,
    }
)


def _unpack21(words: NDArray[np.uint64], out: NDArray[np.int32]) -> None:
    """[N] big-endian packed triplets -> ``out`` [N, 3] (§2.2).

    Each value sits in the top bits of the signed 64-bit word after a left shift, so an arithmetic right
    shift by 43 both extracts and sign-extends it.
    """
    w = words.astype(np.int64)  # native byte order, same 64 bits
    out[:, 0] = w >> 43
    out[:, 1] = (w << 21) >> 43
    out[:, 2] = (w << 42) >> 43


def as_report_array(buf: NDArray[np.uint8] | list[bytes]) -> tuple[NDArray[np.uint8], NDArray[np.int64]]:
    """A C-contiguous ``uint8 [N, 64]`` array plus each report's true length.

    Lists of bytes may hold reports of any length: longer ones are cut to 64 (the Windows n + 1 quirk),
    shorter ones are zero-padded and keep their real length so the decoder marks them ``short``.
    """
    if isinstance(buf, np.ndarray):
        if buf.ndim != 2 or buf.shape[1] < REPORT_SIZE or buf.dtype != np.uint8:
            raise ValueError(f"expected a uint8 [N, >=64] array, got {buf.dtype} {buf.shape}")
        arr = np.ascontiguousarray(buf[:, :REPORT_SIZE])
        return arr, np.full(len(arr), REPORT_SIZE, np.int64)
    arr = np.zeros((len(buf), REPORT_SIZE), np.uint8)
    lengths = np.empty(len(buf), np.int64)
    for i, data in enumerate(buf):
        n = min(len(data), REPORT_SIZE)
        arr[i, :n] = np.frombuffer(bytes(data[:n]), np.uint8)
        lengths[i] = len(data)
    return arr, lengths


def decode_tracker_array(
    buf: NDArray[np.uint8] | list[bytes], lengths: NDArray[np.int64] | None = None
) -> NDArray[np.void]:
    """Decode ``[N, 64]`` uint8 reports (or a list of byte strings) into a ``TRACKER_DTYPE`` array.

    ``lengths`` gives each row's true byte count when rows were padded (see :func:`as_report_array`).
    """
    if lengths is None:
        buf, lengths = as_report_array(buf)
    else:
        if not isinstance(buf, np.ndarray):  # padded rows come as an array; a list has its own lengths
            raise TypeError("lengths goes with a uint8 [N, 64] array, not a list of reports")
        buf = np.ascontiguousarray(buf[:, :REPORT_SIZE])
    wire = buf.view(_WIRE).reshape(len(buf))
    out = np.empty(len(buf), TRACKER_DTYPE)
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
        out[name] = wire[name]
    out["temperature_raw"] = wire["temperature"]
    np.divide(wire["temperature"], 100.0, out=out["temperature_c"])
    for field, slots in (("accel", ("a0", "a1")), ("gyro", ("g0", "g1"))):
        raw = np.empty((len(buf), 2, 3), np.int32)
        for s, col in enumerate(slots):
            _unpack21(wire[col], raw[:, s])
        out[field + "_raw"] = raw
        np.divide(raw, 1e4, out=out[field])
    out["mag_raw"] = wire["mag"]
    np.divide(wire["mag"], 1e4, out=out["mag"])

    # Error codes in the scalar decoder's order of checks: empty, wrong id, short, NumSamples.
    err = np.zeros(len(buf), np.uint8)
    n = wire["num_samples"]
    err[(n == 0) | (n > MAX_NUM_SAMPLES)] = ERR_BAD_NUM_SAMPLES
    err[lengths < REPORT_SIZE] = ERR_SHORT
    err[wire["report_id"] != TrackerReport.REPORT_ID] = ERR_WRONG_ID
    err[lengths == 0] = ERR_EMPTY
    out["error"] = err
    return out
