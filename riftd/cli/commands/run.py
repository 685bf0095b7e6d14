"""`riftd run`: the daemon with the headset: live HID link -> tracking -> frames, served on the socket.

``--source SPEC`` picks the sensor source through ``riftd.drivers.open_source`` (default ``dk2:``), so the
same daemon runs on any registered source; ``--device PATH`` is kept as ``dk2:path=PATH``."""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

from riftd.cli.service import (
    add_config_flags,
    add_display_flag,
    load_config,
    renderer_factory,
    serve,
    socket_path,
    summary,
)
from riftd.core.errors import UserError
from riftd.outputs import add_output_flag, open_outputs, report_outputs

log = logging.getLogger("riftd.run")


def add_parser(sub):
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


def source_spec(args) -> str:
    """The spec ``--source``/``--device`` name (``dk2:`` when neither is given)."""
    if args.device and args.source:
        raise UserError("give --source or --device, not both (--device PATH is --source dk2:path=PATH)")
    if args.device:
        return f"dk2:path={args.device}"
    return args.source or "dk2:"


def run(args, **source_opts) -> int:
    """``source_opts`` go to ``open_source`` (tests pass ``hid_module``, the fake hidapi of
    riftd.sim.dk2)."""
    from riftd.core.sensor import SensorError
    from riftd.daemon.latency_stage import LatencyStage
    from riftd.daemon.pipeline import Pipeline
    from riftd.daemon.present import PresentStage
    from riftd.drivers import open_source
    from riftd.drivers.registry import parse_spec
    from riftd.latency import frame_log_path

    config = load_config(args)
    render = config["render.enabled"] and not args.no_render
    spec = source_spec(args)
    try:
        if parse_spec(spec).scheme == "dk2":  # the live headset: its accelerometer range from [hmd]
            source_opts = {"accel_range_g": config["hmd.accel_range_g"], **source_opts}
        link = open_source(spec, **source_opts)
    except SensorError as exc:
        raise UserError(str(exc)) from None
    outputs = open_outputs(args.output)  # before the recording file: a refused output leaves none
    writer = None
    offset = time.time() - time.monotonic()  # the recording shows wall-clock dates
    if args.record:
        from riftd.drivers.usbmon import BackgroundCaptureWriter, CaptureWriter

        if not callable(getattr(link, "record_to", None)):
            raise UserError(f"--record records a live headset; the source {spec!r} cannot be recorded")
        if Path(args.record).exists() and not args.force:  # the same rule as `riftd record`
            raise UserError(f"{args.record} exists; pass --force to overwrite it")
        comment = json.dumps({"riftd_config": config.as_dict()}, sort_keys=True)
        try:
            file_writer = CaptureWriter(Path(args.record), clock_offset_s=offset, comment=comment)
        except Exception as exc:
            raise UserError(str(exc)) from None
        writer = BackgroundCaptureWriter(file_writer)  # the disk never stalls the sensor path
        link.record_to(writer)
    if parse_spec(spec).scheme == "dk2":
        _say_if_absent()
    stage = PresentStage(args.display or config["display.output"] or "auto", link)
    latency = LatencyStage(
        link,
        display=stage.display,
        frame_log=frame_log_path(args.record) if args.record else None,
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
    state = {"last": None}

    def tick() -> None:
        now = pipeline.state()
        if now != state["last"]:
            state["last"] = now
            print(f"riftd run: headset {now}", file=sys.stderr)

    def cleanup() -> None:
        if writer is not None:
            error = writer.close()  # drains and flushes: every exchange up to the stop, if it could
            lost = f", {writer.dropped} exchanges not recorded" if writer.dropped else ""
            if error:
                print(f"riftd run: recording failed: {error}{lost}", file=sys.stderr)
            print(
                f"riftd run: recording {args.record}: {writer.counts['in']} IN reports written{lost}",
                file=sys.stderr,
            )

    rc = serve(
        pipeline,
        serve_socket=True,
        socket=socket_path(config),
        on_tick=tick,
        cleanup=cleanup,
        notify_systemd=True,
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
