"""The shipped Wireshark dissector (configs/wireshark/riftd_dk2.lua) run by tshark: on the bundled capture
and on synthetic extreme ones, every sample's number, time and values equal `riftd dump`'s, and every
feature-report field equals riftd's own decoder (drivers/dk2/reports.py layouts). Skipped without
tshark; required when CI is set."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from riftd.configs import __file__ as _configs_init
from riftd.drivers.dk2.codec import encode_report
from riftd.drivers.dk2.reports import FEATURE_SIZES, REPORT_TYPES, Dk1Report
from riftd.drivers.usbmon.writer import CaptureWriter

from riftd.cli.main import main
from riftd.core import paths
from riftd.sim.dk2_reports import pack_tracker_reports

LUA = Path(_configs_init).parent / "wireshark" / "riftd_dk2.lua"
SAMPLE_FIELDS = ["dk2.sample.count", "dk2.sample.time_us", "dk2.sample.averaged"] + [
    f"dk2.{s}_{a}" for s in ("accel", "gyro") for a in "xyz"
]
REPORT_FIELDS = ["dk2.temperature"] + [f"dk2.mag_{a}" for a in "xyz"]


def _tshark() -> str:
    exe = shutil.which("tshark")
    if exe is None:
        msg = "tshark (Wireshark) not installed (Debian: apt-get install -y tshark)"
        if os.environ.get("CI"):
            pytest.fail(f"{msg}, and CI is set: the CI setup must provide it")
        pytest.skip(msg)
    return exe


def tshark_fields(capture: Path, fields: list[str], display_filter: str) -> list[list[list[str]]]:
    """Per matching frame, per field, its values (a field occurring several times gives several)."""
    cmd = [_tshark(), "-X", f"lua_script:{LUA}", "-r", str(capture), "-Y", display_filter, "-T", "fields"]
    cmd += ["-E", "occurrence=a", "-E", "aggregator=;"]
    for f in fields:
        cmd += ["-e", f]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "Lua: Error" not in res.stderr, res.stderr
    return [[v.split(";") if v else [] for v in line.split("\t")] for line in res.stdout.splitlines()]


def dissected_samples(capture: Path) -> Iterator[dict[str, float]]:
    """One dict per sample, in capture order, with the report's temperature and magnetometer."""
    for row in tshark_fields(capture, SAMPLE_FIELDS + REPORT_FIELDS, 'dk2.transfer == "IN"'):
        per_sample, per_report = row[: len(SAMPLE_FIELDS)], row[len(SAMPLE_FIELDS) :]
        for i in range(len(per_sample[0])):
            d = {
                f: float(v[i] == "True") if f.endswith("averaged") else float(v[i])
                for f, v in zip(SAMPLE_FIELDS, per_sample, strict=True)
            }
            d.update({f: float(v[0]) for f, v in zip(REPORT_FIELDS, per_report, strict=True)})
            yield d


def dumped(capture: Path, capsys: pytest.CaptureFixture[str]) -> list[dict[str, float]]:
    assert main(["dump", str(capture), "--format", "jsonl"]) == 0
    return [json.loads(line) for line in capsys.readouterr().out.splitlines()]


def check_against_dump(capture: Path, capsys: pytest.CaptureFixture[str], wrap_us: int = 2**32) -> int:
    """``wrap_us``: the period of the sample times (the DK2's u32 us clock; DK1: its 16-bit ms counter)."""
    ours = list(dissected_samples(capture))
    theirs = dumped(capture, capsys)
    assert len(ours) == len(theirs) > 0
    t = np.array([d["dk2.sample.time_us"] for d in ours])
    t_unwrapped = np.concatenate([[0], np.cumsum((np.diff(t) + wrap_us // 2) % wrap_us - wrap_us // 2)])
    for k, (a, b) in enumerate(zip(ours, theirs, strict=True)):
        assert a["dk2.sample.count"] == b["sample_count"] % 65536, k
        assert t_unwrapped[k] * 1e-6 == pytest.approx(b["t_device_s"], abs=1e-6), k
        for axis in "xyz":
            for s, unit in (("accel", "m_s2"), ("gyro", "rad_s"), ("mag", "gauss")):
                want = b[f"{s}_{axis}_{unit}"]
                assert round(a[f"dk2.{s}_{axis}"], 4) == pytest.approx(want, abs=1e-9), (k, s)
        assert round(a["dk2.temperature"], 2) == pytest.approx(b["temperature_c"], abs=1e-9), k
    return len(ours)


def test_bundled_capture_matches_riftd_dump(capsys: pytest.CaptureFixture[str]) -> None:
    assert check_against_dump(paths.bundled_capture(), capsys) == 10000


def _extreme_reports() -> np.ndarray:
    """Reports of 1, 2, 3, 17 and 254 samples, full-scale triplets both ways, the 16-bit counter and the
    32-bit microsecond clock wrapping between them."""
    ns = np.array([1, 2, 1, 3, 2, 17, 1, 254, 2, 1, 2, 1])
    sc = (65530 + np.concatenate([[0], np.cumsum(ns)[:-1]])) % 65536
    ts = (2**32 - 4000 + 1000 * (np.cumsum(ns) - 1)) % 2**32
    lo, hi = -(1 << 20), (1 << 20) - 1
    rng = np.random.default_rng(25)
    accel = rng.integers(lo, hi + 1, (len(ns), 2, 3))
    gyro = rng.integers(lo, hi + 1, (len(ns), 2, 3))
    accel[0] = [[hi, lo, 0], [0, 0, 0]]
    gyro[1] = [[lo, hi, -1], [1, -1, hi]]
    mag = rng.integers(-32768, 32768, (len(ns), 3))
    temp = rng.integers(-32768, 32768, len(ns))
    return pack_tracker_reports(
        {
            "num_samples": ns,
            "sample_count": sc,
            "timestamp": ts,
            "accel": accel,
            "gyro": gyro,
            "mag": mag,
            "temperature": temp,
        }
    )


def test_synthetic_extremes_match_riftd_dump(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "extreme.pcapng"
    with CaptureWriter(path) as w:
        for i, rep in enumerate(_extreme_reports()):
            w.write_in(t=1.0 + i * 0.01, data=rep.tobytes())
    n = check_against_dump(path, capsys)
    assert n == 1 + 2 + 1 + 2 + 2 + 2 + 1 + 2 + 2 + 1 + 2 + 1  # the averaged slot counts once
    rows = tshark_fields(path, ["dk2.sample.averaged_of"], "dk2.sample.averaged == 1")
    assert [int(r[0][0]) for r in rows] == [2, 16, 253]


def _vec3(v: np.ndarray) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])


def test_dk1_format_reports_match_riftd_dump(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A DK2 told to send the DK1 format (report 8): three slots, the averaged one at n > 3, the 16-bit
    sample number wrapping."""
    rng = np.random.default_rng(1)
    ns = [1, 3, 2, 5, 3, 1, 9, 2, 3, 1, 4, 2]
    first = 65530
    path = tmp_path / "dk1.pcapng"
    with CaptureWriter(path) as w:
        for i, n in enumerate(ns):
            vecs = [_vec3(rng.integers(-(1 << 20), 1 << 20, 3) / 1e4) for _ in range(6)]
            rep = Dk1Report(
                num_samples=n,
                timestamp_ms=first % 65536,
                temperature_c=float(rng.integers(-3000, 6000)) / 100,
                accel=(vecs[0], vecs[1], vecs[2]),
                gyro=(vecs[3], vecs[4], vecs[5]),
                mag=(0.1234, -0.5, 1.0),
            )
            w.write_in(t=1.0 + 0.01 * i, data=encode_report(rep))
            first += n
    n = check_against_dump(path, capsys, wrap_us=65536 * 1000)
    assert n == sum(min(k, 3) for k in ns)


def _flat(value: object) -> list[object]:
    if isinstance(value, tuple | list):
        return [x for v in value for x in _flat(v)]
    return [value]


def test_every_feature_field_matches_riftds_decoder(tmp_path: Path) -> None:
    path = tmp_path / "features.pcapng"
    rng = np.random.default_rng(7)
    sent: list[bytes] = []
    with CaptureWriter(path) as w:
        for rid in REPORT_TYPES:
            if rid in (1, 11):
                continue
            data = bytes([rid]) + rng.integers(0, 256, FEATURE_SIZES[rid] - 1, dtype=np.uint8).tobytes()
            if rid in (10, 19):  # text fields: printable, as the firmware's serial and UUID are
                data = data[:3] + bytes(rng.integers(65, 91, len(data) - 3, dtype=np.uint8))  # A-Z
            w.write_get(t=1.0 + rid, report_id=rid, data=data)
            w.write_set(t=1.5 + rid, data=data)
            sent += [data, data]
    checked = 0
    for rid, cls in REPORT_TYPES.items():
        if rid in (1, 11):
            continue
        layout = [(name, off, codec) for name, off, codec in cls.LAYOUT if name != "command_id"]
        names = [f"dk2.{cls.__name__.lower()}.{name}" for name, _, _ in layout]
        rows = tshark_fields(path, ["dk2.transfer", *names], f"dk2.report_id == {rid}")
        assert [r[0] for r in rows] == [["GET_REPORT"], ["SET_REPORT"]], rid
        data = next(d for d in sent if d[0] == rid)
        for row in rows:
            for (name, off, codec), got in zip(layout, row[1:], strict=True):
                want = _flat(codec.decode(data, off))
                assert len(got) == len(want), (rid, name)
                for g, v in zip(got, want, strict=True):
                    if isinstance(v, bytes):
                        assert g.replace(":", "") == v.hex(), (rid, name)
                    elif isinstance(v, str):
                        assert g == v, (rid, name)
                    else:
                        assert isinstance(v, int | float), (rid, name)
                        value = int(g, 16) if g.startswith("0x") else float(g)  # base.HEX fields print 0x
                        assert value == pytest.approx(float(v), rel=1e-12, abs=1e-12), (rid, name)
                checked += 1
    assert checked == 2 * sum(
        len(c.LAYOUT) - 1 for r, c in REPORT_TYPES.items() if r not in (1, 11)
    )  # GET, SET


def test_short_and_unknown_reports_get_expert_info(tmp_path: Path) -> None:
    path = tmp_path / "bad.pcapng"
    good = _extreme_reports()[1].tobytes()
    with CaptureWriter(path) as w:
        w.write_in(t=1.0, data=good[:40])  # truncated
        w.write_in(t=1.1, data=bytes([42]) + good[1:])  # not a DK2 IN report
        w.write_in(t=1.2, data=good[:3] + b"\0" + good[4:])  # NumSamples 0
        w.write_in(t=1.3, data=good)
    rows = tshark_fields(path, ["dk2.report_id", "_ws.expert.message"], "dk2")
    msgs = [";".join(r[1]) for r in rows]
    assert "Report 11: 40 bytes, its layout needs 64" in msgs[0]
    assert "Report id 42 is not a DK2 IN report" in msgs[1]
    assert "NumSamples is 0" in msgs[2]
    assert msgs[3] == ""
