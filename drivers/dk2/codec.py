"""DK2 HID report codec: bytes <-> typed dataclasses in SI units. Pure functions, no I/O.

The reports, their tables and layouts are in :mod:`riftd.drivers.dk2.reports` (re-exported here: this is
the codec's interface), the field codecs the layouts are built from in :mod:`riftd.drivers.dk2.fields`;
one generic decoder and one generic encoder walk the layouts (docs/dk2-protocol.md: offsets count the
report-ID byte as offset 0, integers little-endian, 21-bit triplets big-endian bit-packed).

Round-trip guarantee: ``encode_report(decode_report(x)) == x[:size]`` for every report the firmware can
produce. Floats derived from integers are ``raw / scale`` and encode back as ``round(value * scale)``, which
recovers the integer exactly (the float error is far below half a unit). Fields with no exact float form
(IEEE floats, text) keep their raw form. One bit is not kept: the unused lowest bit of a packed triplet,
which the firmware always writes as 0 (§2.2).
"""

from __future__ import annotations

import struct
from typing import TypeVar

from riftd.drivers.dk2.fields import ReportBase, pack21, unpack21
from riftd.drivers.dk2.reports import (
    FEATURE_SIZES,
    FORBIDDEN_SET_IDS,
    IN_SIZES,
    MAX_NUM_SAMPLES,
    REPORT_NAMES,
    REPORT_TYPES,
    Calibrate,
    Config,
    Display,
    DisplayInfo,
    Dk1Report,
    GyroOffset,
    KeepAliveMux,
    LensDistortion,
    Range,
    Serial,
    Temperature,
    TrackerReport,
    Tracking,
    Uuid,
)

__all__ = [
    "FEATURE_SIZES",
    "FORBIDDEN_SET_IDS",
    "IN_SIZES",
    "MAX_NUM_SAMPLES",
    "REPORT_NAMES",
    "REPORT_TYPES",
    "Calibrate",
    "Config",
    "Display",
    "DisplayInfo",
    "Dk1Report",
    "GyroOffset",
    "KeepAliveMux",
    "LensDistortion",
    "MalformedReport",
    "Range",
    "ReportBase",
    "Serial",
    "Temperature",
    "TrackerReport",
    "Tracking",
    "Uuid",
    "decode_as",
    "decode_report",
    "default_feature_reports",
    "encode_report",
    "pack21",
    "report_size",
    "unpack21",
]

R = TypeVar("R", bound=ReportBase)


class MalformedReport(ValueError):
    """A report that cannot be decoded. ``kind`` is a short stable tag for counting, ``detail`` says why."""

    def __init__(self, kind: str, detail: str):
        super().__init__(f"{kind}: {detail}")
        self.kind = kind
        self.detail = detail


def report_size(report_id: int) -> int:
    """Size in bytes (with the ID byte) of an IN or feature report; KeyError for unknown IDs."""
    return IN_SIZES.get(report_id) or FEATURE_SIZES[report_id]


def decode_report(data: bytes | bytearray | memoryview) -> ReportBase:
    """Decode one report (IN 1/11 or a feature report) by its ID byte.

    Accepts buffers longer than the report (hidapi on Windows returns n + 1 bytes); shorter ones, unknown
    IDs and impossible field values raise :class:`MalformedReport`.
    """
    if len(data) == 0:
        raise MalformedReport("empty", "zero-length report")
    rid = data[0]
    cls = REPORT_TYPES.get(rid)
    if cls is None:
        raise MalformedReport("unknown_id", f"no decoder for report id {rid}")
    return decode_as(cls, data)


def decode_as(cls: type[R], data: bytes | bytearray | memoryview) -> R:
    """Decode ``data`` as report type ``cls``; a different ID byte is ``wrong_id``."""
    rid, size = cls.REPORT_ID, report_size(cls.REPORT_ID)
    if len(data) == 0:
        raise MalformedReport("empty", f"zero-length {REPORT_NAMES[rid]} report")
    if data[0] != rid:
        raise MalformedReport("wrong_id", f"expected report id {rid}, got {data[0]}")
    if len(data) < size:
        raise MalformedReport("short", f"{REPORT_NAMES[rid]} report has {len(data)} bytes, needs {size}")
    # The layout names every field, so the dataclass is filled field by field (no __init__ to type the
    # values against: each comes from its field's codec).
    obj = cls.__new__(cls)
    for name, off, field in cls.LAYOUT:
        object.__setattr__(obj, name, field.decode(data, off))
    if isinstance(obj, TrackerReport | Dk1Report) and not 1 <= obj.num_samples <= MAX_NUM_SAMPLES:
        raise MalformedReport("bad_num_samples", f"NumSamples {obj.num_samples} outside 1..{MAX_NUM_SAMPLES}")
    return obj


def encode_report(obj: ReportBase) -> bytes:
    """Bytes for a report dataclass (exact report size, ID byte first). Out-of-range values raise
    ValueError naming the field; semantic checks (e.g. NumSamples) are left to the decoder so that tests
    and synthesizers can build malformed reports on purpose."""
    cls = type(obj)
    if cls not in REPORT_TYPES.values():
        raise TypeError(f"not a report dataclass: {cls.__name__}")
    buf = bytearray(report_size(cls.REPORT_ID))
    buf[0] = cls.REPORT_ID
    for name, off, field in cls.LAYOUT:
        try:
            field.encode_into(buf, off, getattr(obj, name))
        except (struct.error, ValueError, TypeError, OverflowError) as e:
            raise ValueError(f"{cls.__name__}.{name}: {e}") from None
    return bytes(buf)


def default_feature_reports() -> dict[int, bytes]:
    """DK2 firmware defaults for an empty EEPROM, for replays of captures that hold no feature GETs.

    Values: Config, Range, DisplayInfo and LensDistortion are the FW defaults (docs/dk2-protocol.md §3.2, §3.4,
    §3.9, §3.22); KeepAliveMux its default {11, 10 000 ms} (§3.17); Tracking the values drivers send
    (§3.12); Temperature/GyroOffset the empty tables (version 0, §3.20-3.21); Calibrate the neutral
    calibration (zero offsets, identity matrices), which is not a FW value but changes nothing.
    """
    reports: tuple[ReportBase, ...] = (
        Config(),
        Calibrate(),
        Range(),
        DisplayInfo(),
        Tracking(),
        KeepAliveMux(),
        Temperature(),
        GyroOffset(),
        LensDistortion(),
    )
    return {type(r).REPORT_ID: encode_report(r) for r in reports}
