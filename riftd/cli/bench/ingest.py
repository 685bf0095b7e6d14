"""`riftd bench ingest [CAPTURE]`: how fast riftd turns a pcapng capture into IMU samples.

Three figures, each the best of ``--repeat`` runs (samples per second of wall time):

* vectorized: ``SampleStream.feed_array`` on the capture's reports (the replay path);
* end to end: read the pcapng file + select the DK2 + decode, vectorized (what `riftd dump` does);
* file read: the pcapng walk alone, in reports/s;
* scalar: ``SampleStream.feed`` one report at a time (the reference path; on a prefix of the reports).

Without CAPTURE it synthesises a 60 s capture (2-sample reports, a stall) in a temporary folder.
The target is >= 1e6 samples/s vectorized on a 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from riftd.cli.args import Subparsers

T = TypeVar("T")

TARGET = 1e6


def add_parser(bsub: Subparsers) -> None:
    p = bsub.add_parser("ingest", help="capture decode throughput (samples/s), vectorized and scalar")
    p.add_argument("capture", nargs="?", help="pcapng/pcap capture (default: a synthetic 60 s capture)")
    p.add_argument("--seconds", type=float, default=60.0, help="length of the synthetic capture (default 60)")
    p.add_argument("--repeat", type=int, default=5, help="runs per figure; the best is reported (default 5)")
    p.add_argument(
        "--scalar-reports", type=int, default=20000, help="reports timed on the scalar path (default 20000)"
    )
    p.add_argument("--json", metavar="OUT", help="also write the figures to this JSON file")
    p.set_defaults(func=run)


def _progress(msg: str) -> None:
    print(f"[bench ingest] {msg}", file=sys.stderr, flush=True)


def _best(fn: Callable[[], T], repeat: int) -> tuple[float, T]:
    """The shortest of ``repeat`` runs (at least one) and the last run's result."""
    t = time.perf_counter()
    out = fn()
    best = time.perf_counter() - t
    for _ in range(max(1, repeat) - 1):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def measure(path: Path, repeat: int = 5, scalar_reports: int = 20000) -> dict[str, Any]:
    from riftd.drivers.dk2.stream import SampleStream
    from riftd.drivers.usbmon import read_capture

    _progress(f"reading {path}")
    cap = read_capture(path)
    data = cap.in_data() if cap.all_in_are_64 else cap.in_payloads()
    t_host = cap.in_t_host_s

    def quiet(kind: str, message: str) -> None:
        return None

    def vectorized() -> int:
        return len(SampleStream(log=quiet).feed_array(data, t_host))

    def end_to_end() -> int:
        c = read_capture(path)
        d = c.in_data() if c.all_in_are_64 else c.in_payloads()
        return len(SampleStream(log=quiet).feed_array(d, c.in_t_host_s))

    k = min(scalar_reports, cap.n_in)
    payloads = cap.in_payloads(0, k)
    times = t_host[:k].tolist()

    def scalar() -> int:
        s = SampleStream(log=quiet)
        return sum(len(s.feed(b, t)) for b, t in zip(payloads, times, strict=True))

    def read_only() -> object:
        c = read_capture(path)
        return c.in_data() if c.all_in_are_64 else c.in_payloads()

    _progress("reading the file (pcapng -> report array)")
    tr, _ = _best(read_only, repeat)
    _progress(f"vectorized path, {cap.n_in} reports x {repeat}")
    tv, n = _best(vectorized, repeat)
    _progress("end to end (file -> samples)")
    te, n2 = _best(end_to_end, repeat)
    _progress(f"scalar path, {k} reports")
    ts, ns = _best(scalar, max(1, repeat // 2))
    return {
        "capture": str(path),
        "file_bytes": path.stat().st_size,
        "reports": cap.n_in,
        "samples": n,
        "vectorized_samples_per_s": n / tv if tv > 0 else None,
        "end_to_end_samples_per_s": n2 / te if te > 0 else None,
        "read_reports_per_s": cap.n_in / tr if tr > 0 else None,
        "scalar_samples_per_s": ns / ts if ts > 0 else None,
        "scalar_reports_timed": k,
        "repeat": repeat,
        "target_samples_per_s": TARGET,
        "machine": {
            "python": platform.python_version(),
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
        },
    }


@dataclass(frozen=True)
class IngestArgs:
    capture: Path | None
    seconds: float
    repeat: int
    scalar_reports: int
    json: Path | None

    @classmethod
    def read(cls, ns: argparse.Namespace) -> IngestArgs:
        return cls(
            Path(ns.capture) if ns.capture else None,
            ns.seconds,
            ns.repeat,
            ns.scalar_reports,
            Path(ns.json) if ns.json else None,
        )


def run(ns: argparse.Namespace) -> int:
    from riftd.core.errors import UserError

    args = IngestArgs.read(ns)
    with tempfile.TemporaryDirectory(prefix="riftd-bench-") as tmp:
        if args.capture:
            path = args.capture
            if not path.is_file():
                raise UserError(f"capture not found: {path}")
        else:
            from riftd.sim.dk2_capture import synth_capture

            path = Path(tmp) / "bench.pcapng"
            _progress(f"synthesising a {args.seconds:g} s capture")
            synth_capture(
                path, "demo", args.seconds, seed=1, double_every=5, stalls=((args.seconds / 2, 0.05),)
            )
        try:
            r = measure(path, args.repeat, args.scalar_reports)
        except Exception as exc:
            from riftd.core.sensor import SensorError

            if isinstance(exc, SensorError):
                raise UserError(str(exc)) from None
            raise
    if not args.capture:
        r["capture"] = f"synthetic {args.seconds:g} s (demo motion, 2-sample reports every 5th, one stall)"
    ok = (r["vectorized_samples_per_s"] or 0) >= TARGET
    print(
        f"ingest: {r['reports']} reports, {r['samples']} samples from {r['capture']} ({r['file_bytes'] / 1e6:.1f} MB)"
    )
    print(
        f"  vectorized    {r['vectorized_samples_per_s']:>12,.0f} samples/s  (target {TARGET:,.0f}: {'met' if ok else 'NOT met'})"
    )
    print(
        f"  end to end    {r['end_to_end_samples_per_s']:>12,.0f} samples/s  (read pcapng + select + decode)"
    )
    print(f"  scalar        {r['scalar_samples_per_s']:>12,.0f} samples/s  (one report at a time)")
    print(
        f"  file read     {r['read_reports_per_s']:>12,.0f} reports/s  (pcapng -> report array, no decoding)"
    )
    print(
        f"  machine       {r['machine']['platform']}, {r['machine']['cpus']} CPUs, Python {r['machine']['python']}"
    )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(r, indent=2))
    return 0
