"""`riftd dump [CAPTURE]`: a capture's IMU samples as CSV/JSON lines, or a summary of what it holds.

It reads through the same source `riftd replay` uses (``riftd.drivers.open_source``; a capture at
full speed), so it shows exactly what the tracker is fed. The CSV columns are a contract other tools rely on (docs/drivers.md).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from riftd.core.errors import UserError

COLUMNS = (
    "t_device_s,t_host_s,sample_count,accel_x,accel_y,accel_z,gyro_x,gyro_y,gyro_z,mag_x,mag_y,mag_z,temperature_c"
).split(",")
_FMT = ["%.6f", "%.6f", "%d"] + ["%.4f"] * 9 + ["%.2f"]


def add_parser(sub):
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


def add_max_capture_flag(p) -> None:
    """``--max-capture-mb``, for the commands that read a capture file."""
    p.add_argument(
        "--max-capture-mb",
        type=float,
        metavar="MB",
        help="refuse a capture past MB MiB once decompressed (default 4096; guards against gzip bombs; "
        "memory follows the DK2 reports kept, not this)",
    )


def max_capture_opts(args) -> dict:
    """``--max-capture-mb`` as ``open_source`` options (none when not given)."""
    if args.max_capture_mb is None:
        return {}
    from riftd.drivers.usbmon import max_capture_bytes

    try:
        return {"max_bytes": max_capture_bytes(args.max_capture_mb)}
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


def _rows(samples: np.ndarray) -> np.ndarray:
    cols = [
        samples["t_device_s"],
        samples["t_host_s"],
        samples["sample_count"],
        samples["accel"],
        samples["gyro"],
    ]
    return np.column_stack([*cols, samples["mag"], samples["temperature_c"]])


def write_csv(samples: np.ndarray, out) -> None:
    if len(samples):
        np.savetxt(out, _rows(samples), fmt=_FMT, delimiter=",")


def write_jsonl(samples: np.ndarray, out) -> None:
    for row in _rows(samples):
        obj = {
            k: (float(fmt % v) if fmt != "%d" else int(v))
            for k, fmt, v in zip(COLUMNS, _FMT, row, strict=True)
        }
        out.write(json.dumps(obj) + "\n")


def run(args) -> int:
    from riftd.core.sensor import EndOfStream, SensorError
    from riftd.drivers import open_source
    from riftd.drivers.registry import parse_spec

    try:
        parsed = parse_spec(args.capture) if args.capture else None
    except SensorError as exc:
        raise UserError(str(exc)) from None
    summary = args.summary or args.json
    if parsed is None or parsed.scheme == "replay":  # a capture: full speed, big batches
        path: Path | None = resolve_capture(parsed.target if parsed else None)
        opts: dict = {"speed": 0, "max_batch": 4096}
        device = parse_device(args.device)
        if device is not None:
            opts["device"] = device
        opts.update(max_capture_opts(args))
        spec = args.capture or str(path)
    else:
        if args.device:
            raise UserError("--device picks a headset in a multi-device capture; SPEC is not a capture")
        if args.max_capture_mb is not None:
            raise UserError("--max-capture-mb bounds a capture file; SPEC is not a capture")
        if summary:
            raise UserError(f"--summary describes a capture file; {args.capture!r} is not one")
        path, opts, spec = None, {}, args.capture
    try:
        src = open_source(spec, **opts)
        src.open()
    except SensorError as exc:
        raise UserError(str(exc)) from None
    out = sys.stdout
    if not summary and args.format == "csv":
        out.write(",".join(COLUMNS) + "\n")
    first = last = None
    n_samples = 0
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
        s = batch.samples
        first = s[0] if first is None else first
        last = s[-1]
        n_samples += len(s)
        if not summary:
            (write_csv if args.format == "csv" else write_jsonl)(s, out)
    out.flush()
    if summary:
        info = summarize(src, path, first, last, error)
        if args.json:
            print(json.dumps(info, indent=2))
        else:
            print_summary(info)
    if error:
        print(f"riftd dump: error: {error}", file=sys.stderr)
        return 1
    return 0


def summarize(src, path: Path, first, last, error: str | None) -> dict:
    from riftd.core.paths import bundled_capture
    from riftd.drivers.dk2.codec import REPORT_NAMES

    cap = src.capture
    st = src.stats
    dev = src.device
    duration = float(last["t_device_s"] - first["t_device_s"]) if first is not None else 0.0
    features = cap.features

    return {
        "capture": str(path),
        "bundled_demo": path.resolve() == bundled_capture().resolve(),
        "container": cap.container + (" (gzip)" if cap.compressed else ""),
        "link_types": cap.linktypes,
        "size_bytes": None if str(path) == "-" else path.stat().st_size,  # stdin has no size
        "device_address": list(cap.device_address) if cap.device_address else None,
        "device_addresses": [list(a) for a in cap.device_addresses],
        "notes": cap.notes,
        "serial": dev.serial,
        "reports": st.reports,
        "samples": st.samples,
        "dropped_samples": st.dropped_samples,
        "averaged_samples": st.averaged_samples,
        "duplicates": st.duplicate_reports,
        "out_of_order": st.out_of_order_reports,
        "malformed_reports": st.malformed_reports,
        "malformed_by_kind": st.malformed_by_kind,
        "foreign_format_reports": st.foreign_format_reports,
        "gaps": st.gaps,
        "duration_s": round(duration, 6),
        "sample_rate_hz": round((st.samples - 1) / duration, 3) if duration > 0 else None,
        "feature_gets": sorted(
            {REPORT_NAMES.get(p.report_id, str(p.report_id)) for p in features if p.kind == "get"}
        ),
        "feature_sets": sum(1 for p in features if p.kind == "set"),
        "other_devices_urbs": cap.counts.foreign_urbs,
        "usb_errors": cap.counts.in_errors,
        "first_sample": _sample_dict(first),
        "error": error,
    }


def _sample_dict(s) -> dict | None:
    if s is None:
        return None
    return {
        "accel": [round(float(v), 4) for v in s["accel"]],
        "gyro": [round(float(v), 4) for v in s["gyro"]],
        "mag": [round(float(v), 4) for v in s["mag"]],
        "temperature_c": round(float(s["temperature_c"]), 2),
    }


def print_summary(i: dict) -> None:
    what = "the bundled synthetic demo capture" if i["bundled_demo"] else i["container"]
    print(f"Capture        {i['capture']}  ({what}, {i['size_bytes'] / 1e6:.2f} MB)")
    addr = i["device_address"]
    print(
        f"Headset        Oculus Rift DK2 at USB {addr[0]}:{addr[1]}"
        + (f", serial {i['serial']}" if i["serial"] else ", serial unknown")
    )
    rate = f" at {i['sample_rate_hz']:.0f} Hz" if i["sample_rate_hz"] else ""
    print(f"Duration       {i['duration_s']:.3f} s of head motion (device clock){rate}")
    print(f"Reports        {i['reports']} sensor reports from the headset (USB HID report 11)")
    print(f"Samples        {i['samples']} IMU samples (accelerometer, gyroscope, magnetometer)")
    print(f"Dropped        {i['dropped_samples']} samples that reached the host neither alone nor averaged")
    if i["averaged_samples"]:
        print(f"Averaged       {i['averaged_samples']} samples delivered folded into averaged slots")
    print(f"Duplicates     {i['duplicates']} repeated reports (skipped)")
    kinds = ", ".join(f"{k} {v}" for k, v in sorted(i["malformed_by_kind"].items()))
    print(
        f"Malformed      {i['malformed_reports']} reports that could not be decoded (skipped)"
        + (f": {kinds}" if kinds else "")
    )
    if i["foreign_format_reports"]:
        print(f"Foreign format {i['foreign_format_reports']} DK1-format reports in the DK2 stream (skipped)")
    if i["out_of_order"] or i["gaps"]:
        print(f"Out of order   {i['out_of_order']} reports, {i['gaps']} gaps in the sample counter")
    if i["feature_gets"]:
        print(f"Feature reads  {', '.join(i['feature_gets'])}; {i['feature_sets']} keep-alive/config writes")
    if i["usb_errors"]:
        print(
            f"USB errors     {i['usb_errors']} failed IN transfers (the headset was unplugged or the link broke there)"
        )
    if i["other_devices_urbs"]:
        print(f"Other devices  {i['other_devices_urbs']} USB packets from other devices ignored")
    s = i["first_sample"]
    if s:
        g = float(np.linalg.norm(s["accel"]))
        print(
            f"First sample   accel {s['accel']} m/s^2 (|a| = {g:.2f}, gravity), gyro {s['gyro']} rad/s, "
            f"mag {s['mag']} gauss, {s['temperature_c']:.2f} degC"
        )
    for note in i["notes"]:
        print(f"Note           {note}")
    if i["error"]:
        print(f"Damaged        {i['error']}")
    print(
        "Next           `riftd dump --format csv` prints every sample; `riftd replay` streams it to the tracker"
    )
