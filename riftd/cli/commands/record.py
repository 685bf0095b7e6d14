"""`riftd record OUT.pcapng [--seconds S]`: record a live DK2 to a usbmon pcapng capture.

It records through the same link `riftd run` uses (keep-alive, features, reconnects), so the file
replays exactly what the daemon saw. Nothing is lost silently: at the end it checks that every
report read was written and prints both numbers.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from riftd.cli.args import Subparsers
from riftd.core.errors import UserError

if TYPE_CHECKING:
    from riftd.core.sensor import SensorSource


def add_parser(sub: Subparsers) -> None:
    p = sub.add_parser(
        "record",
        help="record a live DK2 to a pcapng capture",
        description="Record the headset's IN reports and feature transfers as a Linux usbmon pcapng "
        "capture (Wireshark opens it; `riftd replay`/`riftd dump` read it). Ctrl-C stops early.",
    )
    p.add_argument("out", help="output file (.pcapng, or .pcapng.gz to compress)")
    p.add_argument(
        "--seconds", type=float, default=None, help="stop after this many seconds (default: until Ctrl-C)"
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing file")
    p.add_argument(
        "--source",
        metavar="SPEC",
        default="dk2:",
        help="the headset: dk2: (default), dk2:serial=XYZ, dk2:path=...",
    )
    p.set_defaults(func=run)


@dataclass(frozen=True)
class RecordArgs:
    out: Path
    seconds: float | None
    force: bool
    source: str

    @classmethod
    def read(cls, ns: argparse.Namespace) -> RecordArgs:
        return cls(Path(ns.out), ns.seconds, ns.force, ns.source)


def make_link(spec: str = "dk2:") -> SensorSource:
    """The live source ``spec`` names (tests replace this with one on a fake hidapi)."""
    from riftd.drivers import open_source

    return open_source(spec)


def _check_out(path: Path, force: bool) -> None:
    if path.exists() and not force:
        raise UserError(f"{path} exists; pass --force to overwrite it")
    if path.is_dir():
        raise UserError(f"{path} is a folder; give a file name such as {path / 'dk2.pcapng'}")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise UserError(f"folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise UserError(f"cannot write to folder {parent} (permission denied)")


def run(ns: argparse.Namespace) -> int:
    from riftd.core.sensor import LinkState, SensorError
    from riftd.drivers.dk2.link import Dk2Link
    from riftd.drivers.usbmon import CaptureWriteError, CaptureWriter

    args = RecordArgs.read(ns)
    out = args.out
    if args.seconds is not None and not args.seconds > 0:
        raise UserError("--seconds must be > 0")
    _check_out(out, args.force)
    try:
        link = make_link(args.source)
    except SensorError as exc:
        raise UserError(str(exc)) from None
    if not isinstance(link, Dk2Link):  # `riftd record` is the DK2's recorder (its link counters below)
        raise UserError(f"riftd record records a live headset; the source {args.source!r} cannot be recorded")
    try:
        link.open()
    except SensorError as exc:
        raise UserError(str(exc)) from None
    try:
        writer = CaptureWriter(
            out, clock_offset_s=time.time() - link.clock(), comment="riftd record: live DK2"
        )
    except CaptureWriteError as exc:
        link.close()
        raise UserError(str(exc)) from None
    dev = link.device
    print(
        f"recording the DK2 {dev.serial or ''} at {dev.path} to {out}"
        + (f" for {args.seconds:g} s" if args.seconds else " (Ctrl-C stops)"),
        file=sys.stderr,
    )
    t0 = link.clock()
    last_note = t0
    error: str | None = None
    was_connected = True
    try:
        link.record_to(writer)
        while args.seconds is None or link.clock() - t0 < args.seconds:
            link.read(0.1)
            connected = link.state == LinkState.CONNECTED
            if connected != was_connected:
                print(
                    "\nheadset disconnected, waiting for it..."
                    if not connected
                    else "\nheadset back, recording",
                    file=sys.stderr,
                )
                was_connected = connected
            if link.clock() - last_note >= 1.0:
                last_note = link.clock()
                print(f"\r  {last_note - t0:7.1f} s  {writer.counts['in']} reports", end="", file=sys.stderr)
    except KeyboardInterrupt:
        pass
    except CaptureWriteError as exc:
        error = f"{exc} (disk full?); the capture holds everything up to this point"
    finally:
        link.record_to(None)
        link.close()
        try:
            writer.close()
        except CaptureWriteError as exc:
            error = error or f"{exc} (disk full?)"
    print(file=sys.stderr)
    read, written = link.reports_read, writer.counts["in"]
    st = link.stats
    print(
        f"recorded {out}: reports read {read}, IN packets written {written}, feature transfers "
        f"{writer.counts['get']} GET / {writer.counts['set']} SET; {st.samples} samples, "
        f"{st.dropped_samples} dropped, {st.malformed_reports} malformed, {link.disconnects} disconnects"
    )
    _say_link_trouble(st.link)
    if error:
        print(f"riftd record: error: {error}", file=sys.stderr)
        return 1
    if read != written:
        print(f"riftd record: error: {read - written} reports read but not written", file=sys.stderr)
        return 1
    return 0


def _say_link_trouble(link: Mapping[str, object]) -> None:
    """What the link met besides the stream (docs/drivers.md, "The live link"), when it met anything."""
    counts = {
        "keep-alive SETs failed": link.get("keepalive_failures"),
        "keep-alives re-sent after silence": link.get("silent_keepalives"),
        "reconnects after silence": link.get("silent_reconnects"),
    }
    said = [f"{v} {k}" for k, v in counts.items() if isinstance(v, int) and v > 0]
    if said:
        print(f"riftd record: link: {', '.join(said)}", file=sys.stderr)
    note = link.get("foreign_driver")
    if isinstance(note, str):
        print(f"riftd record: {note}", file=sys.stderr)
