"""The DK2's reports as frozen dataclasses in SI units, each with its ID and byte layout, and the report
tables (sizes, names, the IDs never SET). Layouts follow the DK2 firmware specification, summarised in
``docs/dk2-protocol.md``: offsets count the report-ID byte as offset 0. Each report is described once,
as a ``LAYOUT`` of ``(field, offset, codec)`` rows covering every byte after the ID; the generic decoder
and encoder in :mod:`riftd.drivers.dk2.codec` walk them.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import ClassVar

from riftd.drivers.dk2.fields import (
    CENTI,
    MICRO_U16,
    MICRO_U32,
    TENTH_MILLI_S16,
    TRIPLET,
    U8,
    U16,
    U32,
    Bytes,
    CalMatrix,
    Flag,
    Flags,
    Int,
    Layout,
    Mat3,
    ReportBase,
    Seq,
    Text,
    Vec3,
)

from riftd.core.sensor import STANDARD_GRAVITY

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


@dataclass(frozen=True)
class TrackerReport(ReportBase):
    """DK2 sensor IN report, id 11, 64 bytes (§2.1). Slot 1 is junk when num_samples == 1; for
    num_samples > 2 slot 0 is the average of the first num_samples - 1 samples (§2.3)."""

    REPORT_ID: ClassVar[int] = 11
    command_id: int = 0  # LastCommandID: echo of the latest feature SET
    num_samples: int = 1
    sample_count: int = 0  # 16-bit number of the first sample in the report
    temperature_c: float = 0.0
    timestamp_us: int = 0  # raw 32-bit device us timestamp of the newest sample
    accel: tuple[Vec3, Vec3] = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))  # m/s^2, two slots
    gyro: tuple[Vec3, Vec3] = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))  # rad/s, two slots
    mag: Vec3 = (0.0, 0.0, 0.0)  # gauss
    frame_count: int = 0
    frame_timestamp_us: int = 0
    frame_id: int = 0
    tracking_pattern: int = 0
    tracking_count: int = 0
    tracking_timestamp_us: int = 0
    LAYOUT: ClassVar[Layout] = (
        ("command_id", 1, U16),
        ("num_samples", 3, U8),
        ("sample_count", 4, U16),
        ("temperature_c", 6, CENTI),
        ("timestamp_us", 8, U32),
        ("accel", 12, Seq(TRIPLET, 2, 16)),
        ("gyro", 20, Seq(TRIPLET, 2, 16)),
        ("mag", 44, Seq(TENTH_MILLI_S16, 3)),
        ("frame_count", 50, U16),
        ("frame_timestamp_us", 52, U32),
        ("frame_id", 56, U8),
        ("tracking_pattern", 57, U8),
        ("tracking_count", 58, U16),
        ("tracking_timestamp_us", 60, U32),
    )


@dataclass(frozen=True)
class Dk1Report(ReportBase):
    """DK1-format sensor IN report, id 1, 62 bytes (§2.4): three slots, 16-bit ms timestamp of the first
    sample. For num_samples > 3 slot 0 averages the first num_samples - 2 samples."""

    REPORT_ID: ClassVar[int] = 1
    num_samples: int = 1
    timestamp_ms: int = 0  # 16-bit sample number (1 kHz) of the first sample
    command_id: int = 0
    temperature_c: float = 0.0
    accel: tuple[Vec3, Vec3, Vec3] = ((0.0, 0.0, 0.0),) * 3
    gyro: tuple[Vec3, Vec3, Vec3] = ((0.0, 0.0, 0.0),) * 3
    mag: Vec3 = (0.0, 0.0, 0.0)
    LAYOUT: ClassVar[Layout] = (
        ("num_samples", 1, U8),
        ("timestamp_ms", 2, U16),
        ("command_id", 4, U16),
        ("temperature_c", 6, CENTI),
        ("accel", 8, Seq(TRIPLET, 3, 16)),
        ("gyro", 16, Seq(TRIPLET, 3, 16)),
        ("mag", 56, Seq(TENTH_MILLI_S16, 3)),
    )


@dataclass(frozen=True)
class Config(Flags):
    """Config, id 2 (§3.2). DK2 power-on flags 0x2C: UseCalibration | AutoCalibration | CommandKeepAlive."""

    REPORT_ID: ClassVar[int] = 2
    command_id: int = 0
    flags: int = 0x2C
    packet_interval: int = 0  # one IN report every packet_interval + 1 samples
    sample_rate: int = 1000  # Hz, read-only
    LAYOUT: ClassVar[Layout] = (
        ("command_id", 1, U16),
        ("flags", 3, U8),
        ("packet_interval", 4, U8),
        ("sample_rate", 5, U16),
    )
    use_raw = Flag(0)
    internal_calibration = Flag(1)
    use_calibration = Flag(2)
    auto_calibration = Flag(3)
    motion_keep_alive = Flag(4)
    command_keep_alive = Flag(5)
    sensor_coordinates = Flag(6)
    override_power = Flag(7)


@dataclass(frozen=True)
class Calibrate(ReportBase):
    """IMU factory calibration, id 3 (§3.3): gyro' = G (gyro - offset), accel' = A (accel - offset)."""

    REPORT_ID: ClassVar[int] = 3
    command_id: int = 0
    accel_offset: Vec3 = (0.0, 0.0, 0.0)  # m/s^2
    gyro_offset: Vec3 = (0.0, 0.0, 0.0)  # rad/s
    accel_matrix: Mat3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))  # rows
    gyro_matrix: Mat3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    temperature_c: float = 0.0  # temperature at which the calibration was recorded
    LAYOUT: ClassVar[Layout] = (
        ("command_id", 1, U16),
        ("accel_offset", 3, TRIPLET),
        ("gyro_offset", 11, TRIPLET),
        ("accel_matrix", 19, CalMatrix()),
        ("gyro_matrix", 43, CalMatrix()),
        ("temperature_c", 67, CENTI),
    )


@dataclass(frozen=True)
class Range(ReportBase):
    """Sensor ranges, id 4 (§3.4). Kept in the report's integer units; SI views as properties."""

    REPORT_ID: ClassVar[int] = 4
    command_id: int = 0
    accel_range_g: int = 4
    gyro_range_dps: int = 2000
    mag_range_mgauss: int = 4000
    LAYOUT: ClassVar[Layout] = (
        ("command_id", 1, U16),
        ("accel_range_g", 3, U8),
        ("gyro_range_dps", 4, U16),
        ("mag_range_mgauss", 6, U16),
    )

    @property
    def accel_range_m_s2(self) -> float:
        return self.accel_range_g * STANDARD_GRAVITY

    @property
    def gyro_range_rad_s(self) -> float:
        return self.gyro_range_dps * 0.017453292519943295

    @property
    def mag_range_gauss(self) -> float:
        return self.mag_range_mgauss / 1000.0


@dataclass(frozen=True)
class DisplayInfo(ReportBase):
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
    distortion_k_bits: tuple[int, ...] = (0,) * 6
    LAYOUT: ClassVar[Layout] = (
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
        ("distortion_k_bits", 32, Seq(U32, 6)),
    )

    @property
    def distortion_k(self) -> tuple[float, ...]:
        return struct.unpack("<6f", struct.pack("<6I", *self.distortion_k_bits))


@dataclass(frozen=True)
class Serial(ReportBase):
    """Serial, id 10 (§3.10): 12 characters. ``text`` strips padding."""

    REPORT_ID: ClassVar[int] = 10
    command_id: int = 0
    serial: str = "\0" * 12
    LAYOUT: ClassVar[Layout] = (("command_id", 1, U16), ("serial", 3, Text(12)))

    @property
    def text(self) -> str:
        return self.serial.rstrip("\0 ")


@dataclass(frozen=True)
class Tracking(Flags):
    """IR LED / camera sync, id 12 (§3.12). Times in seconds."""

    REPORT_ID: ClassVar[int] = 12
    command_id: int = 0
    pattern: int = 0  # 255 = all LEDs steady
    flags: int = 0x07
    exposure_length_s: float = 350e-6
    frame_interval_s: float = 16666e-6
    vsync_offset_s: float = 0.0
    duty_cycle: int = 0x7F  # 85 kHz carrier duty, 128 = 50 %
    LAYOUT: ClassVar[Layout] = (
        ("command_id", 1, U16),
        ("pattern", 3, U8),
        ("flags", 4, U16),
        ("exposure_length_s", 6, MICRO_U16),
        ("frame_interval_s", 8, MICRO_U16),
        ("vsync_offset_s", 10, MICRO_U16),
        ("duty_cycle", 12, U8),
    )
    enable = Flag(0)
    auto_increment = Flag(1)
    use_carrier = Flag(2)
    sync_input = Flag(3)
    vsync_lock = Flag(4)
    custom_pattern = Flag(5)


@dataclass(frozen=True)
class Display(Flags):
    """Panel settings, id 13, 16 bytes (§3.13). ``read_pixel`` makes IN reports carry FrameID."""

    REPORT_ID: ClassVar[int] = 13
    command_id: int = 0
    brightness: int = 0
    flags: int = 0
    persistence: int = 0  # rows lit per frame
    lighting_offset: int = 0  # rows after vsync
    pixel_settle_s: float = 0.0  # read-only
    total_rows: int = 0  # read-only, incl. blanking
    LAYOUT: ClassVar[Layout] = (
        ("command_id", 1, U16),
        ("brightness", 3, U8),
        ("flags", 4, U32),
        ("persistence", 8, U16),
        ("lighting_offset", 10, U16),
        ("pixel_settle_s", 12, MICRO_U16),
        ("total_rows", 14, U16),
    )
    use_rolling = Flag(6)
    reverse_rolling = Flag(7)
    high_brightness = Flag(8)
    self_refresh = Flag(9)
    read_pixel = Flag(10)
    direct_pentile = Flag(11)

    @property
    def shutter_type(self) -> int:
        return self.flags & 0xF

    @property
    def current_limit(self) -> int:
        return self.flags >> 4 & 0x3


@dataclass(frozen=True)
class KeepAliveMux(ReportBase):
    """DK2 keep-alive, id 17 (§3.17): which IN report to stream and the keep-alive threshold."""

    REPORT_ID: ClassVar[int] = 17
    command_id: int = 0
    in_report: int = 11
    interval_ms: int = 10000
    LAYOUT: ClassVar[Layout] = (("command_id", 1, U16), ("in_report", 3, U8), ("interval_ms", 4, U16))


@dataclass(frozen=True)
class Uuid(ReportBase):
    """UUID, id 19 (§3.19): 20 Crockford-Base32 characters, equal to the USB serial string."""

    REPORT_ID: ClassVar[int] = 19
    command_id: int = 0
    uuid: str = "\0" * 20
    LAYOUT: ClassVar[Layout] = (("command_id", 1, U16), ("uuid", 3, Text(20)))

    @property
    def text(self) -> str:
        return self.uuid.rstrip("\0 ")


@dataclass(frozen=True)
class Temperature(ReportBase):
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
    offset: Vec3 = (0.0, 0.0, 0.0)  # rad/s
    LAYOUT: ClassVar[Layout] = (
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
class GyroOffset(ReportBase):
    """Latest autocalibrated gyro offset, id 21 (§3.21). version 0 = none."""

    REPORT_ID: ClassVar[int] = 21
    command_id: int = 0
    version: int = 0
    offset: Vec3 = (0.0, 0.0, 0.0)  # rad/s
    timestamp_us: int = 0
    temperature_c: float = 0.0
    LAYOUT: ClassVar[Layout] = (
        ("command_id", 1, U16),
        ("version", 3, U8),
        ("offset", 4, TRIPLET),
        ("timestamp_us", 12, U32),
        ("temperature_c", 16, CENTI),
    )


@dataclass(frozen=True)
class LensDistortion(ReportBase):
    """Catmull-Rom-10 lens table, id 22 (§3.22). Defaults are the FW's "DK2 lens A"."""

    REPORT_ID: ClassVar[int] = 22
    command_id: int = 0
    num_distortions: int = 2
    distortion_index: int = 0
    bitmask: int = 0
    lens_type: int = 0
    version: int = 1  # 1 = CatmullRom10 v1
    eye_relief_m: float = 0.017
    k: tuple[float, ...] = tuple(
        r / 16384 for r in (16433, 16712, 17072, 17465, 17924, 18448, 19038, 19710, 20480, 21463, 22610)
    )
    max_r: float = 1.0
    meters_per_tan_angle_at_center: float = 18874 / (1 << 19)
    chromatic_aberration: tuple[float, ...] = tuple(
        (r - 32768) / (1 << 19) for r in (24904, 22282, 45875, 43254)
    )
    reserved: bytes = bytes(18)
    LAYOUT: ClassVar[Layout] = (
        ("command_id", 1, U16),
        ("num_distortions", 3, U8),
        ("distortion_index", 4, U8),
        ("bitmask", 5, U8),
        ("lens_type", 6, U16),
        ("version", 8, U16),
        ("eye_relief_m", 10, MICRO_U16),
        ("k", 12, Seq(Int("H", 1 << 14), 11)),
        ("max_r", 34, Int("H", 1 << 14)),
        ("meters_per_tan_angle_at_center", 36, Int("H", 1 << 19)),
        ("chromatic_aberration", 38, Seq(Int("H", 1 << 19, bias=32768), 4)),
        ("reserved", 46, Bytes(18)),
    )


#: report id -> its dataclass, for every report the codec decodes.
REPORT_TYPES: dict[int, type[ReportBase]] = {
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
