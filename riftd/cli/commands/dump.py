"""`riftd dump [CAPTURE]`: a capture's IMU samples as CSV/JSON lines, or a summary of what it holds.

It reads through the same source `riftd replay` uses (``riftd.drivers.open_source``; a capture at
full speed), so it shows exactly what the tracker is fed. The CSV columns are a contract other tools rely on (docs/drivers.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from riftd.cli.args import Subparsers
from riftd.core.errors import UserError

if TYPE_CHECKING:
    from riftd.core.sensor import SensorSource

#: The CSV header: each column's unit is the end of its name (s, m/s^2, rad/s, gauss, deg C);
#: sample_count is a count.
COLUMNS = (
    "t_device_s,t_host_s,sample_count,accel_x_m_s2,accel_y_m_s2,accel_z_m_s2,gyro_x_rad_s,gyro_y_rad_s,"
    "gyro_z_rad_s,mag_x_gauss,mag_y_gauss,mag_z_gauss,temperature_c"
).split(",")
_FMT = ["%.6f", "%.6f", "%d"] + ["%.4f"] * 9 + ["%.2f"]


def add_parser(sub: Subparsers) -> None:
    p = sub.add_parser(
        "dump",
        help="print a capture's IMU samples (CSV/JSON lines) or a summary",
        description="Decode a usbmon capture (pcapng/pcap, .gz ok) of a DK2 and print one line per IMU "
        "sample, or with --summary what it holds. Without CAPTURE: the bundled demo capture.",
    )
    p.add_argument(
        "capture",
        nargs="?",
        metavar="SPEC",
        help="capture file or source spec (replay:PATH, dk2: ...); default: the bundled demo capture",
    )
    p.add_argument(
        "--format", choices=("csv", "jsonl"), default="csv", help="per-sample output format (default csv)"
    )
    p.add_argument(
        "--summary",
        action="store_true",
        help="print counts (reports, samples, drops, ...) instead of samples",
    )
    p.add_argument("--json", action="store_true", help="with --summary (implied): machine-readable JSON")
    p.add_argument("--device", metavar="BUS:DEV", help="which USB device in a multi-device capture")
    add_max_capture_flag(p)
    p.set_defaults(func=run)


@dataclass(frozen=True)
class DumpArgs:
    capture: str | None
    format: str
    summary: bool
    json: bool
    device: str | None
    max_capture_mb: float | None

    @classmethod
    def read(cls, ns: argparse.Namespace) -> DumpArgs:
        return cls(ns.capture, ns.format, ns.summary, ns.json, ns.device, ns.max_capture_mb)


def add_max_capture_flag(p: argparse.ArgumentParser) -> None:
    """``--max-capture-mb``, for the commands that read a capture file."""
    p.add_argument(
        "--max-capture-mb",
        type=float,
        metavar="MB",
        help="refuse a capture past MB MiB once decompressed (default 4096; guards against gzip bombs; "
        "memory follows the DK2 reports kept, not this)",
    )


def max_capture_opts(max_capture_mb: float | None) -> dict[str, int]:
    """``--max-capture-mb`` as ``open_source`` options (none when not given)."""
    if max_capture_mb is None:
        return {}
    from riftd.drivers.usbmon import max_capture_bytes

    try:
        return {"max_bytes": max_capture_bytes(max_capture_mb)}
    except ValueError as exc:
        raise UserError(f"--max-capture-mb: {exc}") from None


def parse_device(text: str | None) -> tuple[int, int] | None:
    if not text:
        return None
    try:
        bus, dev = (int(x) for x in text.split(":"))
    except ValueError:
        raise UserError(f"--device wants BUS:DEV (e.g. 3:7), got {text!r}") from None
    return bus, dev


def resolve_capture(path: str | None) -> Path:
    from riftd.core.paths import bundled_capture

    if path == "-":
        return Path("-")  # stdin, asked for explicitly (a pipe given by name is refused as not a file)
    p = Path(path) if path else bundled_capture()
    if not p.exists():
        raise UserError(f"capture not found: {p}")
    if p.is_dir():
        raise UserError(f"{p} is a folder, not a capture file")
    return p


def _rows(samples: NDArray[np.void]) -> NDArray[np.float64]:
    """SAMPLE_DTYPE rows as the float columns of COLUMNS."""
    cols = [
        samples["t_device_s"],
        samples["t_host_s"],
        samples["sample_count"],
        samples["accel"],
        samples["gyro"],
    ]
    return np.column_stack([*cols, samples["mag"], samples["temperature_c"]]).astype(np.float64)


def write_csv(samples: NDArray[np.void], out: IO[str]) -> None:
    if len(samples):
        np.savetxt(out, _rows(samples), fmt=_FMT, delimiter=",")


def write_jsonl(samples: NDArray[np.void], out: IO[str]) -> None:
    for row in _rows(samples):
        obj = {
            k: (float(fmt % v) if fmt != "%d" else int(v))
            for k, fmt, v in zip(COLUMNS, _FMT, row, strict=True)
        }
        out.write(json.dumps(obj) + "\n")


@dataclass(frozen=True)
class _Plan:
    """What to open: the spec, its options, and the capture file when it is one (else None)."""

    spec: str
    opts: dict[str, object]
    path: Path | None


def _plan(args: DumpArgs, summary: bool) -> _Plan:
    from riftd.core.sensor import SensorError
    from riftd.drivers.registry import parse_spec

    try:
        parsed = parse_spec(args.capture) if args.capture else None
    except SensorError as exc:
        raise UserError(str(exc)) from None
    if not args.capture or parsed is None or parsed.scheme == "replay":  # a capture: full speed, big batches
        path = resolve_capture(parsed.target if parsed else None)
        opts: dict[str, object] = {"speed": 0, "max_batch": 4096}
        device = parse_device(args.device)
        if device is not None:
            opts["device"] = device
        opts.update(max_capture_opts(args.max_capture_mb))
        return _Plan(args.capture or str(path), opts, path)
    if args.device:
        raise UserError("--device picks a headset in a multi-device capture; SPEC is not a capture")
    if args.max_capture_mb is not None:
        raise UserError("--max-capture-mb bounds a capture file; SPEC is not a capture")
    if summary:
        raise UserError(f"--summary describes a capture file; {args.capture!r} is not one")
    return _Plan(args.capture, {}, None)


def run(ns: argparse.Namespace) -> int:
    from riftd.core.sensor import EndOfStream, SensorError
    from riftd.drivers import open_source

    args = DumpArgs.read(ns)
    summary = args.summary or args.json
    plan = _plan(args, summary)
    try:
        src = open_source(plan.spec, **plan.opts)
        src.open()
    except SensorError as exc:
        raise UserError(str(exc)) from None
    out = sys.stdout
    if not summary and args.format == "csv":
        out.write(",".join(COLUMNS) + "\n")
    write = write_csv if args.format == "csv" else write_jsonl
    first: np.void | None = None
    last: np.void | None = None
    error = None
    while True:
        try:
            batch = src.read()
        except EndOfStream:
            break
        except SensorError as exc:
            error = str(exc)
            break
        if batch is None or not len(batch):
            continue
        s: NDArray[np.void] = batch.samples
        first = s[0] if first is None else first
        last = s[-1]
        if not summary:
            write(s, out)
    out.flush()
    if summary:
        assert plan.path is not None  # _plan refuses a summary of anything but a capture
        info = summarize(src, plan.path, first, last, error)
        if args.json:
            print(json.dumps(asdict(info), indent=2))
        else:
            print_summary(info)
    if error:
        print(f"riftd dump: error: {error}", file=sys.stderr)
        return 1
    return 0


@dataclass(frozen=True)
class SampleSummary:
    accel: list[float]
    gyro: list[float]
    mag: list[float]
    temperature_c: float

    @classmethod
    def of(cls, s: np.void) -> SampleSummary:
        return cls(
            accel=[round(float(v), 4) for v in s["accel"]],
            gyro=[round(float(v), 4) for v in s["gyro"]],
            mag=[round(float(v), 4) for v in s["mag"]],
            temperature_c=round(float(s["temperature_c"]), 2),
        )


@dataclass(frozen=True)
class CaptureSummary:
    """What ``--summary`` reports; ``--json`` prints these fields in this order."""

    capture: str
    bundled_demo: bool
    container: str
    link_types: list[int]
    size_bytes: int | None
    device_address: list[int] | None
    device_addresses: list[list[int]]
    notes: list[str]
    serial: str | None
    reports: int
    samples: int
    dropped_samples: int
    averaged_samples: int
    duplicates: int
    out_of_order: int
    malformed_reports: int
    malformed_by_kind: dict[str, int]
    foreign_format_reports: int
    gaps: int
    duration_s: float
    sample_rate_hz: float | None
    feature_gets: list[str]
    feature_sets: int
    other_devices_urbs: int
    usb_errors: int
    first_sample: SampleSummary | None
    error: str | None


def summarize(
    src: SensorSource, path: Path, first: np.void | None, last: np.void | None, error: str | None
) -> CaptureSummary:
    from riftd.core.paths import bundled_capture
    from riftd.drivers.dk2.codec import REPORT_NAMES
    from riftd.drivers.dk2.replay import ReplaySource

    cap = src.capture if isinstance(src, ReplaySource) else None
    if cap is None:
        raise UserError(f"--summary describes a capture file; {path} was not read as one")
    st = src.stats
    duration = (
        float(last["t_device_s"] - first["t_device_s"]) if first is not None and last is not None else 0.0
    )
    features = cap.features
    return CaptureSummary(
        capture=str(path),
        bundled_demo=path.resolve() == bundled_capture().resolve(),
        container=cap.container + (" (gzip)" if cap.compressed else ""),
        link_types=cap.linktypes,
        size_bytes=None if str(path) == "-" else path.stat().st_size,  # stdin has no size
        device_address=list(cap.device_address) if cap.device_address else None,
        device_addresses=[list(a) for a in cap.device_addresses],
        notes=cap.notes,
        serial=src.device.serial,
        reports=st.reports,
        samples=st.samples,
        dropped_samples=st.dropped_samples,
        averaged_samples=st.averaged_samples,
        duplicates=st.duplicate_reports,
        out_of_order=st.out_of_order_reports,
        malformed_reports=st.malformed_reports,
        malformed_by_kind=st.malformed_by_kind,
        foreign_format_reports=st.foreign_format_reports,
        gaps=st.gaps,
        duration_s=round(duration, 6),
        sample_rate_hz=round((st.samples - 1) / duration, 3) if duration > 0 else None,
        feature_gets=sorted(
            {
                str(p.report_id) if p.report_id is None else REPORT_NAMES.get(p.report_id, str(p.report_id))
                for p in features
                if p.kind == "get"
            }
        ),
        feature_sets=sum(1 for p in features if p.kind == "set"),
        other_devices_urbs=cap.counts.foreign_urbs,
        usb_errors=cap.counts.in_errors,
        first_sample=SampleSummary.of(first) if first is not None else None,
        error=error,
    )


def print_summary(i: CaptureSummary) -> None:
    what = "the bundled synthetic demo capture" if i.bundled_demo else i.container
    size = "size unknown" if i.size_bytes is None else f"{i.size_bytes / 1e6:.2f} MB"  # stdin has none
    print(f"Capture        {i.capture}  ({what}, {size})")
    addr = i.device_address
    print(
        f"Headset        Oculus Rift DK2 at USB {f'{addr[0]}:{addr[1]}' if addr else 'address unknown'}"
        + (f", serial {i.serial}" if i.serial else ", serial unknown")
    )
    rate = f" at {i.sample_rate_hz:.0f} Hz" if i.sample_rate_hz else ""
    print(f"Duration       {i.duration_s:.3f} s of head motion (device clock){rate}")
    print(f"Reports        {i.reports} sensor reports from the headset (USB HID report 11)")
    print(f"Samples        {i.samples} IMU samples (accelerometer, gyroscope, magnetometer)")
    print(f"Dropped        {i.dropped_samples} samples that reached the host neither alone nor averaged")
    if i.averaged_samples:
        print(f"Averaged       {i.averaged_samples} samples delivered folded into averaged slots")
    print(f"Duplicates     {i.duplicates} repeated reports (skipped)")
    kinds = ", ".join(f"{k} {v}" for k, v in sorted(i.malformed_by_kind.items()))
    print(
        f"Malformed      {i.malformed_reports} reports that could not be decoded (skipped)"
        + (f": {kinds}" if kinds else "")
    )
    if i.foreign_format_reports:
        print(f"Foreign format {i.foreign_format_reports} DK1-format reports in the DK2 stream (skipped)")
    if i.out_of_order or i.gaps:
        print(f"Out of order   {i.out_of_order} reports, {i.gaps} gaps in the sample counter")
    if i.feature_gets:
        print(f"Feature reads  {', '.join(i.feature_gets)}; {i.feature_sets} keep-alive/config writes")
    if i.usb_errors:
        print(
            f"USB errors     {i.usb_errors} failed IN transfers (the headset was unplugged or the link broke there)"
        )
    if i.other_devices_urbs:
        print(f"Other devices  {i.other_devices_urbs} USB packets from other devices ignored")
    s = i.first_sample
    if s:
        g = float(np.linalg.norm(s.accel))
        print(
            f"First sample   accel {s.accel} m/s^2 (|a| = {g:.2f}, gravity), gyro {s.gyro} rad/s, "
            f"mag {s.mag} gauss, {s.temperature_c:.2f} degC"
        )
    for note in i.notes:
        print(f"Note           {note}")
    if i.error:
        print(f"Damaged        {i.error}")
    print(
        "Next           `riftd dump --format csv` prints every sample; `riftd replay` streams it to the tracker"
    )
