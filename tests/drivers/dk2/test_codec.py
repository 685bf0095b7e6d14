"""DK2 codec: the spec's test vectors (docs/dk2-protocol.md §2.2), every report type's round trip, malformed input."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from riftd.drivers.dk2 import codec
from riftd.drivers.dk2.codec import (
    FEATURE_SIZES,
    FORBIDDEN_SET_IDS,
    Config,
    Display,
    MalformedReport,
    TrackerReport,
    decode_report,
    default_feature_reports,
    encode_report,
    pack21,
    unpack21,
)
from riftd.drivers.dk2.fields import FieldCodec, Seq

# §2.2 self-made vectors.
TRIPLETS = [
    ((10000, -20000, 30000), "01 38 87 ec 78 00 ea 60"),
    ((-40000, 50000, -60000), "fb 1e 00 30 d4 3e 2b 40"),
    ((0, 98100, 0), "00 00 00 5f cd 00 00 00"),
    ((-1, -1, -1), "ff ff ff ff ff ff ff fe"),
    ((1048575, -1048576, 0), "7f ff fc 00 00 00 00 00"),
]
SYNTHETIC_REPORT = bytes.fromhex(
    "0b 00 00 02 34 12 d0 09 80 96 98 00 00 00 00 5f"
    "cd 00 00 00 00 03 27 ff ce 00 02 58 01 38 87 ec"
    "78 00 ea 60 fb 1e 00 30 d4 3e 2b 40 d2 04 d7 f6"
    "80 0d 02 01 70 6f 98 00 2a 03 07 00 f8 82 98 00"
)
# Where each report type holds packed triplets (their last bit is unused and not kept), per the doc.
TRIPLET_OFFSETS = {
    11: [12, 20, 28, 36],
    1: [8, 16, 24, 32, 40, 48],
    3: [3, 11, 19, 27, 35, 43, 51, 59],
    20: [16],
    21: [4],
}
DECODED_IDS = [1, 2, 3, 4, 9, 10, 11, 12, 13, 17, 19, 20, 21, 22]


@pytest.mark.parametrize(("values", "hexbytes"), TRIPLETS)
def test_triplet_vectors(values: tuple[int, int, int], hexbytes: str) -> None:
    b = bytes.fromhex(hexbytes)
    assert unpack21(b) == values
    assert pack21(*values) == b


@pytest.mark.parametrize("bad", [(1 << 20, 0, 0), (0, -(1 << 20) - 1, 0)])
def test_pack21_rejects_out_of_range(bad: tuple[int, int, int]) -> None:
    with pytest.raises(ValueError, match="21-bit"):
        pack21(*bad)


def test_synthetic_report_decodes_to_the_spec_values() -> None:
    r = decode_report(SYNTHETIC_REPORT)
    assert isinstance(r, TrackerReport)
    assert (r.num_samples, r.sample_count, r.timestamp_us) == (2, 4660, 10_000_000)
    assert r.temperature_c == pytest.approx(25.12)
    assert r.accel[0] == pytest.approx((0, 9.81, 0))
    assert r.gyro[0] == pytest.approx((0.01, -0.02, 0.03))
    assert r.accel[1] == pytest.approx((1.0, -2.0, 3.0))
    assert r.gyro[1] == pytest.approx((-4.0, 5.0, -6.0))
    assert r.mag == pytest.approx((0.1234, -0.2345, 0.3456))
    assert (r.frame_count, r.frame_timestamp_us, r.frame_id) == (0x0102, 9_990_000, 0x2A)
    assert (r.tracking_pattern, r.tracking_count, r.tracking_timestamp_us) == (3, 7, 9_995_000)
    assert encode_report(r) == SYNTHETIC_REPORT


def test_synthetic_report_encodes_from_fields() -> None:
    r = TrackerReport(
        num_samples=2,
        sample_count=4660,
        temperature_c=25.12,
        timestamp_us=10_000_000,
        accel=((0, 9.81, 0), (1, -2, 3)),
        gyro=((0.01, -0.02, 0.03), (-4, 5, -6)),
        mag=(0.1234, -0.2345, 0.3456),
        frame_count=0x0102,
        frame_timestamp_us=9_990_000,
        frame_id=0x2A,
        tracking_pattern=3,
        tracking_count=7,
        tracking_timestamp_us=9_995_000,
    )
    assert encode_report(r) == SYNTHETIC_REPORT


def _size(rid: int) -> int:
    return codec.report_size(rid)


@st.composite
def valid_report_bytes(draw: st.DrawFn, rid: int | None = None) -> bytes:
    rid = draw(st.sampled_from(DECODED_IDS)) if rid is None else rid
    body = bytearray(draw(st.binary(min_size=_size(rid), max_size=_size(rid))))
    body[0] = rid
    for off in TRIPLET_OFFSETS.get(rid, []):
        body[off + 7] &= 0xFE
    if rid == 11:
        body[3] = draw(st.integers(1, 254))
    if rid == 1:
        body[1] = draw(st.integers(1, 254))
    return bytes(body)


@settings(max_examples=600, deadline=None)
@given(valid_report_bytes())
def test_every_report_round_trips(data: bytes) -> None:
    obj = decode_report(data)
    assert type(obj).REPORT_ID == data[0]
    assert encode_report(obj) == data
    assert decode_report(encode_report(obj)) == obj


@settings(max_examples=100, deadline=None)
@given(valid_report_bytes())
def test_longer_buffers_decode_the_same(data: bytes) -> None:
    assert decode_report(data + b"\x99") == decode_report(data)  # hidapi's n + 1 on Windows


@pytest.mark.parametrize("rid", DECODED_IDS)
def test_short_reports_are_malformed(rid: int) -> None:
    data = encode_report(codec.REPORT_TYPES[rid]())
    with pytest.raises(MalformedReport) as e:
        decode_report(data[:-1])
    assert e.value.kind == "short"
    assert str(_size(rid)) in e.value.detail


@pytest.mark.parametrize(
    ("data", "kind"),
    [
        (b"", "empty"),
        (b"\x00" * 64, "unknown_id"),
        (b"\x06\x00\x00\x01", "unknown_id"),
    ],
)
def test_undecodable_ids(data: bytes, kind: str) -> None:
    with pytest.raises(MalformedReport) as e:
        decode_report(data)
    assert e.value.kind == kind


def test_decode_as_checks_the_id() -> None:
    with pytest.raises(MalformedReport) as e:
        codec.decode_as(TrackerReport, encode_report(Config()) + bytes(60))
    assert e.value.kind == "wrong_id"


@pytest.mark.parametrize(("rid", "count_offset"), [(11, 3), (1, 1)])
@pytest.mark.parametrize("count", [0, 255])
def test_impossible_sample_counts_are_malformed(rid: int, count_offset: int, count: int) -> None:
    data = bytearray(_size(rid))
    data[0], data[count_offset] = rid, count
    with pytest.raises(MalformedReport) as e:
        decode_report(bytes(data))
    assert e.value.kind == "bad_num_samples"


@pytest.mark.parametrize("rid", DECODED_IDS)
def test_layout_covers_every_byte_once(rid: int) -> None:
    covered = [0] * _size(rid)

    def cover(off: int, fc: FieldCodec) -> None:
        if isinstance(fc, Seq):  # a repeated field: each copy separately
            for k in range(fc.count):
                cover(off + k * fc.stride, fc.inner)
        else:
            for b in range(off, off + fc.size):
                covered[b] += 1

    for _name, off, fc in codec.REPORT_TYPES[rid].LAYOUT:
        cover(off, fc)
    assert covered[1:] == [1] * (_size(rid) - 1)


def test_encode_names_the_bad_field() -> None:
    with pytest.raises(ValueError, match=r"TrackerReport\.accel"):
        encode_report(TrackerReport(accel=((200.0, 0, 0), (0, 0, 0))))
    with pytest.raises(ValueError, match=r"Config\.packet_interval"):
        encode_report(Config(packet_interval=256))


def test_flag_properties_and_with_flags() -> None:
    c = Config()
    assert (c.use_calibration, c.auto_calibration, c.command_keep_alive) == (True, True, True)
    assert not (c.use_raw or c.motion_keep_alive or c.sensor_coordinates or c.override_power)
    d = Display(flags=0x3).with_flags(read_pixel=True)
    assert d.read_pixel and d.flags == 0x403 and d.shutter_type == 3
    assert not d.with_flags(read_pixel=False).read_pixel
    with pytest.raises(AttributeError):
        d.with_flags(no_such_flag=True)


def test_default_feature_reports_hold_the_firmware_defaults() -> None:
    defaults = default_feature_reports()
    for rid, b in defaults.items():
        assert len(b) == FEATURE_SIZES[rid] and b[0] == rid
    cfg, rng = codec.decode_as(Config, defaults[2]), codec.decode_as(codec.Range, defaults[4])
    assert cfg.flags == 0x2C and cfg.packet_interval == 0 and cfg.sample_rate == 1000
    assert (rng.accel_range_g, rng.gyro_range_dps, rng.mag_range_mgauss) == (4, 2000, 4000)
    di = codec.decode_as(codec.DisplayInfo, defaults[9])
    assert (di.resolution_x, di.resolution_y) == (1920, 1080)
    assert di.screen_width_m == pytest.approx(0.12576) and di.lens_separation_m == pytest.approx(0.0635)
    assert di.distortion_k == (0.0,) * 6
    ld = codec.decode_as(codec.LensDistortion, defaults[22])
    assert ld.version == 1 and ld.eye_relief_m == pytest.approx(0.017)
    assert ld.k[0] == pytest.approx(1.003, abs=1e-3) and ld.k[10] == pytest.approx(1.380, abs=1e-3)
    assert ld.meters_per_tan_angle_at_center == pytest.approx(0.036, abs=1e-4)
    assert ld.chromatic_aberration == pytest.approx((-0.015, -0.020, 0.025, 0.020), abs=1e-4)
    ka = codec.decode_as(codec.KeepAliveMux, defaults[17])
    assert ka.in_report == 11 and ka.interval_ms == 10000
    assert not FORBIDDEN_SET_IDS & set(default_feature_reports())


def test_sizes_and_forbidden_ids_match_the_spec() -> None:
    assert FORBIDDEN_SET_IDS == {6, 8}
    assert codec.IN_SIZES == {1: 62, 11: 64}
    assert (FEATURE_SIZES[13], FEATURE_SIZES[19], FEATURE_SIZES[22], FEATURE_SIZES[3]) == (16, 23, 64, 69)


def test_calibrate_matrix_diagonal_offset() -> None:
    data = bytearray(encode_report(codec.Calibrate()))
    data[19:27] = pack21(-1048575, 1048575, 0)  # row 0: m00 = 1 - 1 = 0, m01 = 1
    cal = codec.decode_as(codec.Calibrate, bytes(data))
    assert isinstance(decode_report(bytes(data)), codec.Calibrate)
    assert cal.accel_matrix[0] == (0.0, 1.0, 0.0)
    assert cal.accel_matrix[1] == (0.0, 1.0, 0.0)
    assert encode_report(cal) == bytes(data)


def test_text_reports_round_trip_any_bytes() -> None:
    data = bytes([19, 0, 0]) + b"2DK2ABCDEFGHJKMNPQRS"
    u = decode_report(data)
    assert isinstance(u, codec.Uuid) and u.text == "2DK2ABCDEFGHJKMNPQRS" and encode_report(u) == data
    s = decode_report(bytes([10, 0, 0]) + b"ABC\xff" + bytes(8))
    assert isinstance(s, codec.Serial) and s.text == "ABC\xff"
