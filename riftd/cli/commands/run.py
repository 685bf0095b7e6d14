"""`riftd run`: the daemon with the headset: live HID link -> tracking -> frames, served on the socket.

``--source SPEC`` picks the sensor source through ``riftd.drivers.open_source`` (default ``dk2:``), so the
same daemon runs on any registered source; ``--device PATH`` is kept as ``dk2:path=PATH``."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from riftd.cli.args import Subparsers
from riftd.cli.service import (
    add_config_flags,
    add_display_flag,
    load_config,
    neck_position,
    renderer_factory,
    serve,
    socket_path,
    summary,
)
from riftd.core.errors import UserError
from riftd.outputs import add_output_flag, open_outputs, report_outputs

if TYPE_CHECKING:
    from riftd.core.sensor import SensorSource
    from riftd.daemon.config import Config
    from riftd.drivers.usbmon import BackgroundCaptureWriter

log = logging.getLogger("riftd.run")


def add_parser(sub: Subparsers) -> None:
    p = sub.add_parser(
        "run",
        help="run the daemon with the DK2 attached (serves the socket API)",
        description="Read the DK2 over USB HID, track, render and serve the socket API. "
        "Reconnects after an unplug; without a headset it says so and waits.",
    )
    p.add_argument("--record", metavar="FILE", help="record every HID exchange losslessly (usbmon pcapng)")
    p.add_argument("--force", action="store_true", help="with --record: overwrite an existing FILE")
    p.add_argument("--no-render", action="store_true", help="track only (frames are ticked, no rays)")
    p.add_argument("--frames", type=int, metavar="N", help="stop after N frames")
    p.add_argument(
        "--source",
        metavar="SPEC",
        help="sensor source: dk2: (default, the first DK2), dk2:serial=XYZ, replay:PATH?speed=1, a capture path",
    )
    p.add_argument(
        "--device", metavar="PATH", help="hidraw path of the headset (the same as --source dk2:path=PATH)"
    )
    add_output_flag(p)
    add_config_flags(p)
    add_display_flag(p)
    p.set_defaults(func=run)


@dataclass(frozen=True)
class RunArgs:
    record: Path | None
    force: bool
    no_render: bool
    frames: int | None
    source: str | None
    device: str | None
    output: list[str] | None
    display: str | None

    @classmethod
    def read(cls, ns: argparse.Namespace) -> RunArgs:
        return cls(
            record=Path(ns.record) if ns.record else None,
            force=ns.force,
            no_render=ns.no_render,
            frames=ns.frames,
            source=ns.source,
            device=ns.device,
            output=ns.output,
            display=ns.display,
        )


def source_spec(args: RunArgs) -> str:
    """The spec ``--source``/``--device`` name (``dk2:`` when neither is given)."""
    if args.device and args.source:
        raise UserError("give --source or --device, not both (--device PATH is --source dk2:path=PATH)")
    if args.device:
        return f"dk2:path={args.device}"
    return args.source or "dk2:"


def _open_link(spec: str, config: Config, source_opts: dict[str, object]) -> SensorSource:
    from riftd.core.sensor import SensorError
    from riftd.drivers import open_source
    from riftd.drivers.registry import parse_spec

    try:
        if parse_spec(spec).scheme == "dk2":  # the live headset: its accelerometer range from [hmd]
            source_opts = {"accel_range_g": config["hmd.accel_range_g"], **source_opts}
        return open_source(spec, **source_opts)
    except SensorError as exc:
        raise UserError(str(exc)) from None


def _start_recording(
    link: SensorSource, spec: str, record: Path, force: bool, config: Config, offset: float
) -> BackgroundCaptureWriter:
    """Every HID exchange of ``link`` into ``record`` (usbmon pcapng), written off the sensor path."""
    from riftd.core.sensor import RecordableSource
    from riftd.drivers.usbmon import BackgroundCaptureWriter, CaptureWriter

    if not isinstance(link, RecordableSource):
        raise UserError(f"--record records a live headset; the source {spec!r} cannot be recorded")
    if record.exists() and not force:  # the same rule as `riftd record`
        raise UserError(f"{record} exists; pass --force to overwrite it")
    comment = json.dumps({"riftd_config": config.as_dict()}, sort_keys=True)
    try:
        file_writer = CaptureWriter(record, clock_offset_s=offset, comment=comment)
    except Exception as exc:
        raise UserError(str(exc)) from None
    writer = BackgroundCaptureWriter(file_writer)  # the disk never stalls the sensor path
    link.record_to(writer)
    return writer


def _close_recording(writer: BackgroundCaptureWriter, record: Path) -> None:
    error = writer.close()  # drains and flushes: every exchange up to the stop, if it could
    lost = f", {writer.dropped} exchanges not recorded" if writer.dropped else ""
    if error:
        print(f"riftd run: recording failed: {error}{lost}", file=sys.stderr)
    print(f"riftd run: recording {record}: {writer.counts['in']} IN reports written{lost}", file=sys.stderr)


class _HasState(Protocol):
    def state(self) -> str: ...


class _StateLine:
    """Says on stderr each time the headset's link state changes. Until the headset was connected once
    there is nothing to lose: one "not connected yet" line, not "disconnected"/"reconnecting" per try."""

    WAITING = ("disconnected", "reconnecting")

    def __init__(self, pipeline: _HasState):
        self.pipeline = pipeline
        self.last: str | None = None
        self.seen_connected = False

    def __call__(self) -> None:
        now = self.pipeline.state()
        if now == self.last:
            return
        if not self.seen_connected and now in self.WAITING:
            if self.last not in self.WAITING:
                print("riftd run: headset not connected yet; waiting for it", file=sys.stderr)
            self.last = now
            return
        self.last = now
        if now in ("connected", "starting"):
            self.seen_connected = True
        print(f"riftd run: headset {now}", file=sys.stderr)


def run(ns: argparse.Namespace, **source_opts: object) -> int:
    """``source_opts`` go to ``open_source`` (tests pass ``hid_module``, the fake hidapi of
    riftd.sim.dk2)."""
    from riftd.daemon.latency_stage import LatencyStage
    from riftd.daemon.pipeline import Pipeline
    from riftd.daemon.present import PresentStage
    from riftd.drivers.registry import parse_spec
    from riftd.latency import frame_log_path

    args = RunArgs.read(ns)
    config = load_config(ns)
    render = config["render.enabled"] and not args.no_render
    spec = source_spec(args)
    link = _open_link(spec, config, source_opts)
    # before the recording file: a refused output leaves none
    outputs = open_outputs(args.output, neck_position)
    offset = time.time() - time.monotonic()  # the recording shows wall-clock dates
    record = args.record
    writer = _start_recording(link, spec, record, args.force, config, offset) if record else None
    if parse_spec(spec).scheme == "dk2":
        _say_if_absent()
    stage = PresentStage(args.display or config["display.output"] or "auto", link)
    latency = LatencyStage(
        link,
        display=stage.display,
        frame_log=frame_log_path(record) if record else None,
        frame_log_meta={"capture_clock_offset_s": offset},
    )
    pipeline = Pipeline(
        link,
        config,
        renderer_factory=renderer_factory(render, stage.display),
        realtime=True,
        max_frames=args.frames,
        stages=(stage, latency),
        observers=outputs,
    )
    rc = serve(
        pipeline,
        serve_socket=True,
        socket=socket_path(config),
        on_tick=_StateLine(pipeline),
        cleanup=(lambda: _close_recording(writer, record)) if writer is not None and record else None,
        notify_systemd=True,
        companions=outputs,
    )
    print(f"riftd run: {summary(pipeline)}")
    report_outputs(outputs, "riftd run")
    if writer is not None and writer.error:
        return rc or 1
    return rc


def _say_if_absent() -> None:
    """Tell the user plainly when no DK2 is attached (and keep waiting for one: never invent data)."""
    try:
        from riftd.drivers.dk2 import discovery as dk2_discovery
    except ModuleNotFoundError:
        return
    try:
        found = dk2_discovery.find_headsets()
    except Exception as exc:  # probing is advisory only
        log.debug("headset probe failed: %s", exc)
        return
    if not found:
        print(
            "riftd run: no Oculus DK2 found (USB 2833:0021). Waiting for one to be plugged in; "
            "`riftd doctor` checks permissions and cabling. No pose is served until it is.",
            file=sys.stderr,
        )
