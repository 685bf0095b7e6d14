"""DK2 HID report codec: bytes <-> typed dataclasses in SI units. Pure functions, no I/O.

Layouts follow the DK2 firmware specification, summarised in ``docs/dk2-protocol.md`` (offsets count the report-ID byte as
offset 0, integers little-endian, 21-bit triplets big-endian bit-packed). Each report is described once,
as a table of ``(field, offset, codec)`` rows; one generic decoder and one generic encoder walk the tables.

Round-trip guarantee: ``encode_report(decode_report(x)) == x[:size]`` for every report the firmware can
produce. Floats derived from integers are ``raw / scale`` and encode back as ``round(value * scale)``, which
recovers the integer exactly (the float error is far below half a unit). Fields with no exact float form
(IEEE floats, text) keep their raw form. One bit is not kept: the unused lowest bit of a packed triplet,
which the firmware always writes as 0 (§2.2).
"""

from __future__ import annotations

import dataclasses
import struct
from dataclasses import dataclass
from typing import Any, ClassVar

__all__ = [
    "FEATURE_SIZES",
    "FORBIDDEN_SET_IDS",
    "IN_SIZES",
    "MAX_NUM_SAMPLES",
    "REPORT_NAMES",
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

#: Report sizes in bytes including the ID byte (docs/dk2-protocol.md §1.3, Spec/driver column).
IN_SIZES: dict[int, int] = {1: 62, 11: 64}
FEATURE_SIZES: dict[int, int] = {
    2: 7,
    3: 69,
    4: 8,
    5: 6,
    6: 4,
    7: 5,
    8: 5,
    9: 56,
    10: 15,
    12: 13,
    13: 16,
    14: 52,
    15: 30,
    16: 12,
    17: 6,
    18: 16,
    19: 23,
    20: 24,
    21: 18,
    22: 64,
}
REPORT_NAMES: dict[int, str] = {
    1: "Dk1Sensor",
    2: "Config",
    3: "Calibrate",
    4: "Range",
    5: "Register",
    6: "Dfu",
    7: "Gpio",
    8: "KeepAlive",
    9: "DisplayInfo",
    10: "Serial",
    11: "TrackerSensor",
    12: "Tracking",
    13: "Display",
    14: "MagCalibration",
    15: "PositionCalibration",
    16: "CustomPattern",
    17: "KeepAliveMux",
    18: "Manufacturing",
    19: "Uuid",
    20: "Temperature",
    21: "GyroOffset",
    22: "LensDistortion",
}
#: Never SET these: 6 reboots into the bootloader, 8 switches a DK2 to the DK1 IN format (§3.6, §3.8).
FORBIDDEN_SET_IDS: frozenset[int] = frozenset({6, 8})

MAX_NUM_SAMPLES = 254  # firmware cap on samples one IN report represents (§2.3)
_TRIPLET_MIN, _TRIPLET_MAX = -(1 << 20), (1 << 20) - 1
_CAL_SCALE = (1 << 20) - 1  # Calibrate matrix element scale S (§3.3)


class MalformedReport(ValueError):
    """A report that cannot be decoded. ``kind`` is a short stable tag for counting, ``detail`` says why."""

    def __init__(self, kind: str, detail: str):
        super().__init__(f"{kind}: {detail}")
        self.kind = kind
        self.detail = detail


# ---------------------------------------------------------------------------------------------------
# 21-bit triplets (§2.2)


def unpack21(b: bytes) -> tuple[int, int, int]:
    """Three signed 21-bit integers from 8 bytes packed MSB-first (the last bit is unused)."""
    w = int.from_bytes(b[:8], "big")
    x, y, z = (w >> 43) & 0x1FFFFF, (w >> 22) & 0x1FFFFF, (w >> 1) & 0x1FFFFF
    return (
        x - (1 << 21) if x & (1 << 20) else x,
        y - (1 << 21) if y & (1 << 20) else y,
        z - (1 << 21) if z & (1 << 20) else z,
    )


def pack21(x: int, y: int, z: int) -> bytes:
    """Inverse of :func:`unpack21`; raises ValueError for values outside the 21-bit range."""
    for v in (x, y, z):
        if not _TRIPLET_MIN <= v <= _TRIPLET_MAX:
            raise ValueError(f"{v} does not fit a signed 21-bit field")
    w = (x & 0x1FFFFF) << 43 | (y & 0x1FFFFF) << 22 | (z & 0x1FFFFF) << 1
    return w.to_bytes(8, "big")


# ---------------------------------------------------------------------------------------------------
# Field codecs: each knows its byte size, how to read a value at an offset and write one back.


class _Int:
    """Little-endian integer; with ``scale`` the value is the float ``(raw - bias) / scale``."""

    def __init__(self, fmt: str, scale: float | None = None, bias: int = 0):
        self.st = struct.Struct("<" + fmt)
        self.size = self.st.size
        self.scale, self.bias = scale, bias

    def decode(self, buf: bytes, off: int) -> Any:
        raw = self.st.unpack_from(buf, off)[0]
        return raw if self.scale is None else (raw - self.bias) / self.scale

    def encode_into(self, buf: bytearray, off: int, value: Any) -> None:
        raw = int(value) if self.scale is None else round(value * self.scale) + self.bias
        self.st.pack_into(buf, off, raw)


class _Triplet:
    """Packed 21-bit (x, y, z); values are ``raw / scale``."""

    size = 8

    def __init__(self, scale: float):
        self.scale = scale

    def decode(self, buf: bytes, off: int) -> tuple[float, float, float]:
        x, y, z = unpack21(buf[off : off + 8])
        return (x / self.scale, y / self.scale, z / self.scale)

    def encode_into(self, buf: bytearray, off: int, value: Any) -> None:
        buf[off : off + 8] = pack21(*(round(v * self.scale) for v in value))


class _CalMatrix:
    """Calibrate 3x3 matrix: three packed rows, m_ii = 1 + v/S and m_ij = v/S (§3.3)."""

    size = 24

    def decode(self, buf: bytes, off: int) -> tuple[tuple[float, ...], ...]:
        rows = []
        for i in range(3):
            v = unpack21(buf[off + 8 * i : off + 8 * i + 8])
            rows.append(tuple((1.0 if i == j else 0.0) + v[j] / _CAL_SCALE for j in range(3)))
        return tuple(rows)

    def encode_into(self, buf: bytearray, off: int, value: Any) -> None:
        for i, row in enumerate(value):
            ints = (round((row[j] - (1.0 if i == j else 0.0)) * _CAL_SCALE) for j in range(3))
            buf[off + 8 * i : off + 8 * i + 8] = pack21(*ints)


class _Seq:
    """``count`` copies of an inner codec, ``stride`` bytes apart; the value is a tuple."""

    def __init__(self, inner: Any, count: int, stride: int | None = None):
        self.inner, self.count = inner, count
        self.stride = inner.size if stride is None else stride
        self.size = self.stride * (count - 1) + inner.size

    def decode(self, buf: bytes, off: int) -> tuple:
        return tuple(self.inner.decode(buf, off + k * self.stride) for k in range(self.count))

    def encode_into(self, buf: bytearray, off: int, value: Any) -> None:
        if len(value) != self.count:
            raise ValueError(f"expected {self.count} values, got {len(value)}")
        for k, v in enumerate(value):
            self.inner.encode_into(buf, off + k * self.stride, v)


class _Bytes:
    def __init__(self, size: int):
        self.size = size

    def decode(self, buf: bytes, off: int) -> bytes | str:  # str in _Text
        return bytes(buf[off : off + self.size])

    def encode_into(self, buf: bytearray, off: int, value: Any) -> None:
        if len(value) != self.size:
            raise ValueError(f"expected {self.size} bytes, got {len(value)}")
        buf[off : off + self.size] = value


class _Text(_Bytes):
    """Fixed-size text; latin-1 maps every byte to one character, so any content round-trips."""

    def decode(self, buf: bytes, off: int) -> str:
        return bytes(buf[off : off + self.size]).decode("latin-1")

    def encode_into(self, buf: bytearray, off: int, value: Any) -> None:
        super().encode_into(buf, off, value.encode("latin-1"))


U8, U16, S16, U32 = _Int("B"), _Int("H"), _Int("h"), _Int("I")
CENTI = _Int("h", 100.0)  # 0.01 degC
TENTH_MILLI_S16 = _Int("h", 1e4)  # 1e-4 SI units (gauss)
MICRO_U16, MICRO_U32 = _Int("H", 1e6), _Int("I", 1e6)  # microseconds or micrometres -> SI
TRIPLET = _Triplet(1e4)  # 1e-4 m/s^2 or 1e-4 rad/s


def _flag(bit: int) -> property:
    """A bool view of one bit of the dataclass's ``flags`` field."""

    def get(self: Any) -> bool:
        return bool(self.flags >> bit & 1)

    get.bit = bit  # type: ignore[attr-defined]  # read by _Flags.with_flags
    return property(get, doc=f"flags bit {bit}")


class _Flags:
    def with_flags(self, **bits: bool) -> Any:
        """A copy with the named flag bits set or cleared, e.g. ``display.with_flags(read_pixel=True)``."""
        flags = self.flags  # type: ignore[attr-defined]
        for name, on in bits.items():
            prop = getattr(type(self), name, None)
            bit = getattr(getattr(prop, "fget", None), "bit", None)
            if bit is None:
                raise AttributeError(f"{type(self).__name__} has no flag {name!r}")
            flags = flags | (1 << bit) if on else flags & ~(1 << bit)
        return dataclasses.replace(self, flags=flags)  # type: ignore[type-var]


# ---------------------------------------------------------------------------------------------------
# Reports. LAYOUT rows: (field name, byte offset, codec). Every byte after the ID is covered.


@dataclass(frozen=True)
class TrackerReport:
    """DK2 sensor IN report, id 11, 64 bytes (§2.1). Slot 1 is junk when num_samples == 1; for
    num_samples > 2 slot 0 is the average of the first num_samples - 1 samples (§2.3)."""

    REPORT_ID: ClassVar[int] = 11
    command_id: int = 0  # LastCommandID: echo of the latest feature SET
    num_samples: int = 1
    sample_count: int = 0  # 16-bit number of the first sample in the report
    temperature_c: float = 0.0
    timestamp_us: int = 0  # raw 32-bit device us timestamp of the newest sample
    accel: tuple = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))  # m/s^2, two slots
    gyro: tuple = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))  # rad/s, two slots
    mag: tuple = (0.0, 0.0, 0.0)  # gauss
    frame_count: int = 0
    frame_timestamp_us: int = 0
    frame_id: int = 0
    tracking_pattern: int = 0
    tracking_count: int = 0
    tracking_timestamp_us: int = 0
    LAYOUT: ClassVar = (
        ("command_id", 1, U16),
        ("num_samples", 3, U8),
        ("sample_count", 4, U16),
        ("temperature_c", 6, CENTI),
        ("timestamp_us", 8, U32),
        ("accel", 12, _Seq(TRIPLET, 2, 16)),
        ("gyro", 20, _Seq(TRIPLET, 2, 16)),
        ("mag", 44, _Seq(TENTH_MILLI_S16, 3)),
        ("frame_count", 50, U16),
        ("frame_timestamp_us", 52, U32),
        ("frame_id", 56, U8),
        ("tracking_pattern", 57, U8),
        ("tracking_count", 58, U16),
        ("tracking_timestamp_us", 60, U32),
    )


@dataclass(frozen=True)
class Dk1Report:
    """DK1-format sensor IN report, id 1, 62 bytes (§2.4): three slots, 16-bit ms timestamp of the first
    sample. For num_samples > 3 slot 0 averages the first num_samples - 2 samples."""

    REPORT_ID: ClassVar[int] = 1
    num_samples: int = 1
    timestamp_ms: int = 0  # 16-bit sample number (1 kHz) of the first sample
    command_id: int = 0
    temperature_c: float = 0.0
    accel: tuple = ((0.0, 0.0, 0.0),) * 3
    gyro: tuple = ((0.0, 0.0, 0.0),) * 3
    mag: tuple = (0.0, 0.0, 0.0)
    LAYOUT: ClassVar = (
        ("num_samples", 1, U8),
        ("timestamp_ms", 2, U16),
        ("command_id", 4, U16),
        ("temperature_c", 6, CENTI),
        ("accel", 8, _Seq(TRIPLET, 3, 16)),
        ("gyro", 16, _Seq(TRIPLET, 3, 16)),
        ("mag", 56, _Seq(TENTH_MILLI_S16, 3)),
    )


@dataclass(frozen=True)
class Config(_Flags):
    """Config, id 2 (§3.2). DK2 power-on flags 0x2C: UseCalibration | AutoCalibration | CommandKeepAlive."""

    REPORT_ID: ClassVar[int] = 2
    command_id: int = 0
    flags: int = 0x2C
    packet_interval: int = 0  # one IN report every packet_interval + 1 samples
    sample_rate: int = 1000  # Hz, read-only
    LAYOUT: ClassVar = (
        ("command_id", 1, U16),
        ("flags", 3, U8),
        ("packet_interval", 4, U8),
        ("sample_rate", 5, U16),
    )
    use_raw = _flag(0)
    internal_calibration = _flag(1)
    use_calibration = _flag(2)
    auto_calibration = _flag(3)
    motion_keep_alive = _flag(4)
    command_keep_alive = _flag(5)
    sensor_coordinates = _flag(6)
    override_power = _flag(7)


@dataclass(frozen=True)
class Calibrate:
    """IMU factory calibration, id 3 (§3.3): gyro' = G (gyro - offset), accel' = A (accel - offset)."""

    REPORT_ID: ClassVar[int] = 3
    command_id: int = 0
    accel_offset: tuple = (0.0, 0.0, 0.0)  # m/s^2
    gyro_offset: tuple = (0.0, 0.0, 0.0)  # rad/s
    accel_matrix: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))  # rows
    gyro_matrix: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    temperature_c: float = 0.0  # temperature at which the calibration was recorded
    LAYOUT: ClassVar = (
        ("command_id", 1, U16),
        ("accel_offset", 3, TRIPLET),
        ("gyro_offset", 11, TRIPLET),
        ("accel_matrix", 19, _CalMatrix()),
        ("gyro_matrix", 43, _CalMatrix()),
        ("temperature_c", 67, CENTI),
    )


@dataclass(frozen=True)
class Range:
    """Sensor ranges, id 4 (§3.4). Kept in the report's integer units; SI views as properties."""

    REPORT_ID: ClassVar[int] = 4
    command_id: int = 0
    accel_range_g: int = 4
    gyro_range_dps: int = 2000
    mag_range_mgauss: int = 4000
    LAYOUT: ClassVar = (
        ("command_id", 1, U16),
        ("accel_range_g", 3, U8),
        ("gyro_range_dps", 4, U16),
        ("mag_range_mgauss", 6, U16),
    )

    @property
    def accel_range_m_s2(self) -> float:
        return self.accel_range_g * 9.80665

    @property
    def gyro_range_rad_s(self) -> float:
        return self.gyro_range_dps * 0.017453292519943295

    @property
    def mag_range_gauss(self) -> float:
        return self.mag_range_mgauss / 1000.0


@dataclass(frozen=True)
class DisplayInfo:
    """Panel geometry, id 9 (§3.9). Lengths in metres; the six K floats are kept as raw IEEE bits."""

    REPORT_ID: ClassVar[int] = 9
    command_id: int = 0
    distortion_type: int = 1
    resolution_x: int = 1920
    resolution_y: int = 1080
    screen_width_m: float = 0.12576
    screen_height_m: float = 0.07074
    center_v_m: float = 0.03537
    lens_separation_m: float = 0.0635
    lens_distance_l_m: float = 0.03962
    lens_distance_r_m: float = 0.03962
    distortion_k_bits: tuple = (0,) * 6
    LAYOUT: ClassVar = (
        ("command_id", 1, U16),
        ("distortion_type", 3, U8),
        ("resolution_x", 4, U16),
        ("resolution_y", 6, U16),
        ("screen_width_m", 8, MICRO_U32),
        ("screen_height_m", 12, MICRO_U32),
        ("center_v_m", 16, MICRO_U32),
        ("lens_separation_m", 20, MICRO_U32),
        ("lens_distance_l_m", 24, MICRO_U32),
        ("lens_distance_r_m", 28, MICRO_U32),
        ("distortion_k_bits", 32, _Seq(U32, 6)),
    )

    @property
    def distortion_k(self) -> tuple[float, ...]:
        return struct.unpack("<6f", struct.pack("<6I", *self.distortion_k_bits))


@dataclass(frozen=True)
class Serial:
    """Serial, id 10 (§3.10): 12 characters. ``text`` strips padding."""

    REPORT_ID: ClassVar[int] = 10
    command_id: int = 0
    serial: str = "\0" * 12
    LAYOUT: ClassVar = (("command_id", 1, U16), ("serial", 3, _Text(12)))

    @property
    def text(self) -> str:
        return self.serial.rstrip("\0 ")


@dataclass(frozen=True)
class Tracking(_Flags):
    """IR LED / camera sync, id 12 (§3.12). Times in seconds."""

    REPORT_ID: ClassVar[int] = 12
    command_id: int = 0
    pattern: int = 0  # 255 = all LEDs steady
    flags: int = 0x07
    exposure_length_s: float = 350e-6
    frame_interval_s: float = 16666e-6
    vsync_offset_s: float = 0.0
    duty_cycle: int = 0x7F  # 85 kHz carrier duty, 128 = 50 %
    LAYOUT: ClassVar = (
        ("command_id", 1, U16),
        ("pattern", 3, U8),
        ("flags", 4, U16),
        ("exposure_length_s", 6, MICRO_U16),
        ("frame_interval_s", 8, MICRO_U16),
        ("vsync_offset_s", 10, MICRO_U16),
        ("duty_cycle", 12, U8),
    )
    enable = _flag(0)
    auto_increment = _flag(1)
    use_carrier = _flag(2)
    sync_input = _flag(3)
    vsync_lock = _flag(4)
    custom_pattern = _flag(5)


@dataclass(frozen=True)
class Display(_Flags):
    """Panel settings, id 13, 16 bytes (§3.13). ``read_pixel`` makes IN reports carry FrameID."""

    REPORT_ID: ClassVar[int] = 13
    command_id: int = 0
    brightness: int = 0
    flags: int = 0
    persistence: int = 0  # rows lit per frame
    lighting_offset: int = 0  # rows after vsync
    pixel_settle_s: float = 0.0  # read-only
    total_rows: int = 0  # read-only, incl. blanking
    LAYOUT: ClassVar = (
        ("command_id", 1, U16),
        ("brightness", 3, U8),
        ("flags", 4, U32),
        ("persistence", 8, U16),
        ("lighting_offset", 10, U16),
        ("pixel_settle_s", 12, MICRO_U16),
        ("total_rows", 14, U16),
    )
    use_rolling = _flag(6)
    reverse_rolling = _flag(7)
    high_brightness = _flag(8)
    self_refresh = _flag(9)
    read_pixel = _flag(10)
    direct_pentile = _flag(11)

    @property
    def shutter_type(self) -> int:
        return self.flags & 0xF

    @property
    def current_limit(self) -> int:
        return self.flags >> 4 & 0x3


@dataclass(frozen=True)
class KeepAliveMux:
    """DK2 keep-alive, id 17 (§3.17): which IN report to stream and the keep-alive threshold."""

    REPORT_ID: ClassVar[int] = 17
    command_id: int = 0
    in_report: int = 11
    interval_ms: int = 10000
    LAYOUT: ClassVar = (("command_id", 1, U16), ("in_report", 3, U8), ("interval_ms", 4, U16))


@dataclass(frozen=True)
class Uuid:
    """UUID, id 19 (§3.19): 20 Crockford-Base32 characters, equal to the USB serial string."""

    REPORT_ID: ClassVar[int] = 19
    command_id: int = 0
    uuid: str = "\0" * 20
    LAYOUT: ClassVar = (("command_id", 1, U16), ("uuid", 3, _Text(20)))

    @property
    def text(self) -> str:
        return self.uuid.rstrip("\0 ")


@dataclass(frozen=True)
class Temperature:
    """One entry of the gyro-offset-vs-temperature table, id 20 (§3.20)."""

    REPORT_ID: ClassVar[int] = 20
    command_id: int = 0
    version: int = 0
    num_bins: int = 7
    bin: int = 0
    num_samples: int = 5
    sample: int = 0
    target_temperature_c: float = 15.0
    actual_temperature_c: float = 0.0
    time: int = 0  # Unix time the sample was stored
    offset: tuple = (0.0, 0.0, 0.0)  # rad/s
    LAYOUT: ClassVar = (
        ("command_id", 1, U16),
        ("version", 3, U8),
        ("num_bins", 4, U8),
        ("bin", 5, U8),
        ("num_samples", 6, U8),
        ("sample", 7, U8),
        ("target_temperature_c", 8, CENTI),
        ("actual_temperature_c", 10, CENTI),
        ("time", 12, U32),
        ("offset", 16, TRIPLET),
    )


@dataclass(frozen=True)
class GyroOffset:
    """Latest autocalibrated gyro offset, id 21 (§3.21). version 0 = none."""

    REPORT_ID: ClassVar[int] = 21
    command_id: int = 0
    version: int = 0
    offset: tuple = (0.0, 0.0, 0.0)  # rad/s
    timestamp_us: int = 0
    temperature_c: float = 0.0
    LAYOUT: ClassVar = (
        ("command_id", 1, U16),
        ("version", 3, U8),
        ("offset", 4, TRIPLET),
        ("timestamp_us", 12, U32),
        ("temperature_c", 16, CENTI),
    )


@dataclass(frozen=True)
class LensDistortion:
    """Catmull-Rom-10 lens table, id 22 (§3.22). Defaults are the FW's "DK2 lens A"."""

    REPORT_ID: ClassVar[int] = 22
    command_id: int = 0
    num_distortions: int = 2
    distortion_index: int = 0
    bitmask: int = 0
    lens_type: int = 0
    version: int = 1  # 1 = CatmullRom10 v1
    eye_relief_m: float = 0.017
    k: tuple = tuple(
        r / 16384 for r in (16433, 16712, 17072, 17465, 17924, 18448, 19038, 19710, 20480, 21463, 22610)
    )
    max_r: float = 1.0
    meters_per_tan_angle_at_center: float = 18874 / (1 << 19)
    chromatic_aberration: tuple = tuple((r - 32768) / (1 << 19) for r in (24904, 22282, 45875, 43254))
    reserved: bytes = bytes(18)
    LAYOUT: ClassVar = (
        ("command_id", 1, U16),
        ("num_distortions", 3, U8),
        ("distortion_index", 4, U8),
        ("bitmask", 5, U8),
        ("lens_type", 6, U16),
        ("version", 8, U16),
        ("eye_relief_m", 10, MICRO_U16),
        ("k", 12, _Seq(_Int("H", 1 << 14), 11)),
        ("max_r", 34, _Int("H", 1 << 14)),
        ("meters_per_tan_angle_at_center", 36, _Int("H", 1 << 19)),
        ("chromatic_aberration", 38, _Seq(_Int("H", 1 << 19, bias=32768), 4)),
        ("reserved", 46, _Bytes(18)),
    )


_TYPES: dict[int, type] = {
    cls.REPORT_ID: cls
    for cls in (
        TrackerReport,
        Dk1Report,
        Config,
        Calibrate,
        Range,
        DisplayInfo,
        Serial,
        Tracking,
        Display,
        KeepAliveMux,
        Uuid,
        Temperature,
        GyroOffset,
        LensDistortion,
    )
}


def report_size(report_id: int) -> int:
    """Size in bytes (with the ID byte) of an IN or feature report; KeyError for unknown IDs."""
    return IN_SIZES.get(report_id) or FEATURE_SIZES[report_id]


# ---------------------------------------------------------------------------------------------------
# Generic decode / encode


def decode_report(data: bytes | bytearray | memoryview) -> Any:
    """Decode one report (IN 1/11 or a feature report) by its ID byte.

    Accepts buffers longer than the report (hidapi on Windows returns n + 1 bytes); shorter ones, unknown
    IDs and impossible field values raise :class:`MalformedReport`.
    """
    if len(data) == 0:
        raise MalformedReport("empty", "zero-length report")
    rid = data[0]
    cls = _TYPES.get(rid)
    if cls is None:
        raise MalformedReport("unknown_id", f"no decoder for report id {rid}")
    return decode_as(cls, data)


def decode_as(cls: type[Any], data: bytes | bytearray | memoryview) -> Any:
    """Decode ``data`` as report type ``cls``; a different ID byte is ``wrong_id``."""
    rid, size = cls.REPORT_ID, report_size(cls.REPORT_ID)
    if len(data) == 0:
        raise MalformedReport("empty", f"zero-length {REPORT_NAMES[rid]} report")
    if data[0] != rid:
        raise MalformedReport("wrong_id", f"expected report id {rid}, got {data[0]}")
    if len(data) < size:
        raise MalformedReport("short", f"{REPORT_NAMES[rid]} report has {len(data)} bytes, needs {size}")
    obj = cls(**{name: codec.decode(data, off) for name, off, codec in cls.LAYOUT})
    if cls in (TrackerReport, Dk1Report) and not 1 <= obj.num_samples <= MAX_NUM_SAMPLES:
        raise MalformedReport("bad_num_samples", f"NumSamples {obj.num_samples} outside 1..{MAX_NUM_SAMPLES}")
    return obj


def encode_report(obj: Any) -> bytes:
    """Bytes for a report dataclass (exact report size, ID byte first). Out-of-range values raise
    ValueError naming the field; semantic checks (e.g. NumSamples) are left to the decoder so that tests
    and synthesizers can build malformed reports on purpose."""
    cls = type(obj)
    if cls not in _TYPES.values():
        raise TypeError(f"not a report dataclass: {cls.__name__}")
    buf = bytearray(report_size(cls.REPORT_ID))
    buf[0] = cls.REPORT_ID
    for name, off, codec in cls.LAYOUT:
        try:
            codec.encode_into(buf, off, getattr(obj, name))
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
    reports = (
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
