"""`riftd dump`: the CSV contract, the summary counts, damage handling, and the end-to-end check that a
synthetic capture with every irregularity dumps exactly the values that were encoded."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from riftd.cli.main import main
from riftd.sim.dk2_capture import SynthResult, synth_capture

HEADER = (
    "t_device_s,t_host_s,sample_count,accel_x_m_s2,accel_y_m_s2,accel_z_m_s2,gyro_x_rad_s,gyro_y_rad_s,"
    "gyro_z_rad_s,mag_x_gauss,mag_y_gauss,mag_z_gauss,temperature_c"
)
UNITS = ("_s", "_m_s2", "_rad_s", "_gauss", "_c")


def test_every_csv_column_but_the_counter_names_its_unit() -> None:
    cols = HEADER.split(",")
    assert [c for c in cols if not c.endswith(UNITS)] == ["sample_count"]


Messy = tuple[Path, SynthResult]


@pytest.fixture(scope="module")
def messy(tmp_path_factory: pytest.TempPathFactory) -> Messy:
    """Feature transfers, both wraparounds (counter at ~2 s, timestamp at ~3 s), a 100 ms stall
    (NumSamples 101), a 350 ms stall (254-sample cap), 2-sample reports, duplicates and garbage."""
    path = tmp_path_factory.mktemp("dump") / "messy.pcapng"
    res = synth_capture(
        path,
        "demo",
        6.0,
        seed=11,
        stalls=((4.0, 0.1), (5.0, 0.35)),
        duplicates=6,
        garbage=10,
        double_every=9,
        timestamp_start_us=(1 << 32) - 3_000_000,
        sample_count_start=65536 - 2000,
    )
    return path, res


def _dump(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str, str]:
    rc = main(["dump", *map(str, argv)])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_messy_capture_dumps_exactly_what_was_encoded(
    messy: Messy, capsys: pytest.CaptureFixture[str]
) -> None:
    path, res = messy
    rc, out, err = _dump(capsys, path, "--format", "csv")
    assert rc == 0, err
    lines = out.splitlines()
    assert lines[0] == HEADER
    got = np.loadtxt(io.StringIO(out), delimiter=",", skiprows=1)
    e = res.encoded
    assert len(got) == len(e)
    np.testing.assert_allclose(got[:, 3:6], e["accel"] * 1e-4, atol=1e-9)
    np.testing.assert_allclose(got[:, 6:9], e["gyro"] * 1e-4, atol=1e-9)
    np.testing.assert_allclose(got[:, 9:12], e["mag"] * 1e-4, atol=1e-9)
    np.testing.assert_allclose(got[:, 12], e["temperature"] * 0.01, atol=1e-9)
    np.testing.assert_array_equal(got[:, 2], e["sample_count"])  # unwrapped across the 16-bit wrap
    np.testing.assert_allclose(got[:, 1], e["t_host_ns"] * 1e-9, atol=1e-6)
    # Device time: the slot's sample time, unwrapped across the 32-bit wrap; the averaged slot of a
    # NumSamples > 2 report sits at the midpoint of the samples it folds in (SampleTimestamp - n/2 ms).
    expect_t = e["t_device_s"].copy()
    avg = np.flatnonzero(e["averaged"])
    assert len(avg) == 2 and res.cap_events == 1
    expect_t[avg] = e["t_device_s"][avg + 1] - e["num_samples"][avg] * 0.5e-3
    np.testing.assert_allclose(got[:, 0], expect_t, atol=1e-9)
    assert got[-1, 2] > 65536 and got[-1, 0] > 3.5  # both wraps are inside


def test_messy_capture_summary_counts(messy: Messy, capsys: pytest.CaptureFixture[str]) -> None:
    path, res = messy
    rc, out, _ = _dump(capsys, path, "--summary", "--json")
    assert rc == 0
    s: dict[str, Any] = json.loads(out)
    n = res.encoded["num_samples"][res.encoded["slot"] == 0]
    assert s["reports"] == res.reports
    assert s["samples"] == res.samples
    assert s["dropped_samples"] == res.dropped_by_cap  # averaged samples reached the host: not dropped
    assert s["averaged_samples"] == int(np.sum(n[n > 2] - 1))
    assert s["duplicates"] == res.duplicates == 6
    assert s["malformed_reports"] == res.garbage == 10
    assert s["serial"] == res.uuid
    assert s["duration_s"] == pytest.approx(res.encoded["t_device_s"][-1], abs=1e-6)
    assert s["error"] is None


def test_text_summary_reads_like_a_sentence(messy: Messy, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = _dump(capsys, messy[0], "--summary")
    assert rc == 0
    for word in ("Reports", "Samples", "Dropped", "Duplicates", "Malformed", "serial", "Duration"):
        assert word in out


def test_jsonl_has_the_same_columns(messy: Messy, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = _dump(capsys, messy[0], "--format", "jsonl")
    rows = [json.loads(x) for x in out.splitlines()]
    assert rc == 0 and list(rows[0]) == HEADER.split(",") and len(rows) == messy[1].samples


def test_default_is_the_bundled_demo(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = _dump(capsys, "--summary")
    assert rc == 0 and "bundled synthetic demo capture" in out and "10000 IMU samples" in out


def test_corrupt_capture_prints_readable_rows_then_names_offset(
    messy: Messy, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    raw = messy[0].read_bytes()
    cut = tmp_path / "cut.pcapng"
    cut.write_bytes(raw[: len(raw) // 2 + 77])
    rc, out, err = _dump(capsys, cut)
    rows = list(csv.reader(io.StringIO(out)))
    assert rc == 1
    assert rows[0] == HEADER.split(",") and 0.4 * messy[1].samples < len(rows) - 1 < 0.6 * messy[1].samples
    assert "byte offset" in err and "truncated" in err


@pytest.mark.parametrize(
    ("argv", "msg"),
    [
        (["/nonexistent.pcapng"], "not found"),
        (["--device", "x"], "BUS:DEV"),
        (["--device", "9:9"], "no traffic for device 9:9"),
        (["--max-capture-mb", "0.5"], f"more than {1 << 19} bytes (decompressed)"),  # the 1.6 MB demo
        (["--max-capture-mb", "-1"], "--max-capture-mb: max_capture_mb must be a positive number"),
        (["dk2:", "--max-capture-mb", "5"], "--max-capture-mb bounds a capture file"),
    ],
)
def test_user_errors_exit_2_with_a_message(
    argv: list[str], msg: str, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, _, err = _dump(capsys, *argv)
    assert rc == 2 and msg in err


def test_a_stray_dk1_and_a_truncated_report_change_no_dumped_row_and_are_counted(
    messy: Messy, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """The messy capture rewritten twice, once as is and once with a DK1-format report (id 1, 62 bytes,
    no new sample) and a truncated DK2 report in the middle: every dumped sample row is the same."""
    from riftd.drivers.dk2.codec import Dk1Report, encode_report
    from riftd.drivers.usbmon import CaptureWriter, read_capture

    cap = read_capture(messy[0])
    ins = [(int(t), cap.in_payload(i)) for i, t in enumerate(cap.in_t_ns)]
    k = len(ins) // 2
    stray = encode_report(Dk1Report(num_samples=1, timestamp_ms=123))
    truncated = ins[k][1][:20]
    paths: list[Path] = []
    for name, rows in (
        ("clean", ins),
        ("stray", [*ins[:k], (ins[k][0], stray), *ins[k : k + 7], (ins[k + 7][0], truncated), *ins[k + 7 :]]),
    ):
        paths.append(tmp_path / f"{name}.pcapng")
        with CaptureWriter(paths[-1]) as w:
            for t, data in rows:
                w.write_in(t_ns=t, data=data)
    dumps = [_dump(capsys, p, "--format", "csv")[1] for p in paths]
    assert dumps[0] == dumps[1] and len(dumps[0].splitlines()) > 5000
    a, b = (json.loads(_dump(capsys, p, "--summary", "--json")[1]) for p in paths)
    assert b["foreign_format_reports"] == 1 and b["malformed_reports"] == a["malformed_reports"] + 1
    for key in (
        "reports",
        "samples",
        "dropped_samples",
        "averaged_samples",
        "duplicates",
        "gaps",
        "out_of_order",
    ):
        assert a[key] == b[key], key


def test_max_capture_mb_in_the_spec_and_as_a_flag(capsys: pytest.CaptureFixture[str]) -> None:
    from riftd.core.paths import bundled_capture

    demo = bundled_capture()
    rc, _, err = _dump(capsys, f"replay:{demo}?max_capture_mb=1", "--summary")
    assert rc == 2 and f"more than {1 << 20} bytes" in err
    rc, out, _ = _dump(capsys, f"replay:{demo}?max_capture_mb=2", "--summary", "--json")
    assert rc == 0 and json.loads(out)["reports"] == 10000
    rc, _, err = _dump(capsys, f"replay:{demo}?max_capture_mb=x")
    assert rc == 2 and "max_capture_mb must be a number" in err
    rc, out, _ = _dump(capsys, demo, "--max-capture-mb", "2", "--summary", "--json")
    assert rc == 0 and json.loads(out)["reports"] == 10000


def test_replay_takes_the_same_bound(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["replay", "--speed", "0", "--no-render", "--max-capture-mb", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and f"more than {1 << 20} bytes" in err and "--max-capture-mb" in err
