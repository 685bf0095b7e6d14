"""`riftd replay [SPEC]`: play a capture through the same pipeline as the headset, on its clock.

SPEC is a capture path or any source spec ``riftd.drivers.open_source`` knows (``replay:PATH?speed=0``,
a scheme a plugin or test registered); ``--speed``/``--loop``/``--start``/``--seconds`` override the
spec's parameters when given."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from riftd.cli.commands.dump import add_max_capture_flag, max_capture_opts
from riftd.cli.service import (
    add_config_flags,
    add_display_flag,
    load_config,
    renderer_factory,
    serve,
    socket_path,
    summary,
)
from riftd.core import paths
from riftd.core.errors import UserError
from riftd.daemon.latency_stage import LatencyStage
from riftd.daemon.present import PresentStage
from riftd.outputs import add_output_flag, open_outputs, report_outputs


def add_parser(sub):
    p = sub.add_parser(
        "replay",
        help="replay a capture through tracking and rendering (optionally serving the API)",
        description="Replay a usbmon capture (default: the bundled demo capture) through the "
        "same pipeline as `riftd run`, on the capture's own clock.",
    )
    p.add_argument(
        "capture",
        nargs="?",
        metavar="SPEC",
        help="capture file (.pcapng, .pcap, .gz) or source spec (replay:PATH?speed=0); default: the bundled demo",
    )
    p.add_argument(
        "--speed", type=float, default=None, help="1 real time (default), 0 as fast as possible, or a factor"
    )
    p.add_argument("--loop", action="store_true", help="start again at the end instead of stopping")
    p.add_argument("--start", type=float, default=None, metavar="S", help="skip the first S seconds")
    p.add_argument("--seconds", type=float, metavar="S", help="replay only S seconds")
    p.add_argument("--frames", type=int, metavar="N", help="stop after N frames")
    add_max_capture_flag(p)
    p.add_argument("--serve", action="store_true", help="serve the socket API while replaying")
    p.add_argument(
        "--hold", action="store_true", help="with --serve: keep serving after the end until a signal"
    )
    p.add_argument("--out", metavar="DIR", help="write every rendered frame as a PNG into DIR")
    p.add_argument("--trace", metavar="FILE", help="write t_device_s,qw,qx,qy,qz per IMU sample (CSV)")
    p.add_argument(
        "--latency-report",
        action="store_true",
        help="analyse the motion-to-photon latency of the recorded run (its frame log) and exit",
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument("--no-render", action="store_true", help="track only (frames are ticked, no rays)")
    g.add_argument("--render", action="store_true", help="render even when only tracing")
    add_output_flag(p)
    add_config_flags(p)
    add_display_flag(p)
    p.set_defaults(func=run)


def _source_opts(args) -> dict:
    """The replay flags the user gave, as ``open_source`` options (they override the spec's parameters)."""
    if args.speed is not None and args.speed < 0:
        raise UserError("--speed must be >= 0 (0 = as fast as possible)")
    if args.start is not None and args.start < 0:
        raise UserError("--start must be >= 0")
    opts: dict = {}
    if args.speed is not None:
        opts["speed"] = args.speed
    if args.loop:
        opts["loop"] = True
    if args.start is not None:
        opts["start_s"] = args.start
    if args.seconds is not None:
        opts["end_s"] = (args.start or 0.0) + args.seconds
    opts.update(max_capture_opts(args))
    return opts


def run(args) -> int:
    from riftd.core.sensor import SensorError
    from riftd.daemon.pipeline import Pipeline
    from riftd.drivers import open_source
    from riftd.drivers.registry import parse_spec

    config = load_config(args)
    spec = args.capture or str(paths.bundled_capture())
    try:
        parsed = parse_spec(spec)
    except SensorError as exc:
        raise UserError(str(exc)) from None
    capture = Path(parsed.target) if parsed.scheme == "replay" else None
    if capture is not None and not capture.is_file():
        raise UserError(f"{capture}: no such capture file")
    if args.latency_report:
        from riftd.latency import report

        if capture is None:
            raise UserError(
                f"--latency-report analyses a recorded capture (a path or replay:PATH), not {spec!r}"
            )
        return report(capture, args.out)
    if args.frames is not None and args.frames < 1:
        raise UserError("--frames must be >= 1")
    if args.seconds is not None and args.seconds <= 0:
        raise UserError("--seconds must be > 0")
    render = config["render.enabled"]
    if args.no_render:
        render = False
    elif args.trace and not (args.render or args.out or args.serve):
        render = False  # tracing alone needs no rays
    if args.out and not render:
        raise UserError("--out writes rendered frames; it cannot be combined with --no-render")
    try:
        source = open_source(spec, **_source_opts(args))
    except (SensorError, TypeError, ValueError) as exc:  # TypeError: a scheme without these options
        raise UserError(str(exc)) from None
    # A virtual-clock source paced at speed 0 runs as fast as possible; everything else in real time.
    speed = float(getattr(source, "speed", 1.0))
    outputs = open_outputs(args.output)

    trace = None
    if args.trace:
        from riftd.core.paths import AtomicTextOutput

        try:
            trace = AtomicTextOutput(args.trace)  # appears only when complete; a full disk is reported
        except OSError as exc:
            raise UserError(f"--trace: {exc.strerror}") from None
    stage = PresentStage(args.display or config["display.output"] or "none", source)
    pipeline = Pipeline(
        source,
        config,
        renderer_factory=renderer_factory(render, stage.display),
        realtime=speed > 0,
        max_frames=args.frames,
        out_dir=Path(args.out) if args.out else None,
        trace_out=trace,
        stages=(stage, LatencyStage(source, display=stage.display)),
        observers=outputs,
    )
    progress = _Progress(pipeline, source) if sys.stderr.isatty() else None
    try:
        rc = serve(
            pipeline,
            serve_socket=args.serve,
            socket=socket_path(config),
            hold=args.hold and args.serve,
            on_tick=progress,
        )
    finally:
        trace_error = trace.commit() if trace is not None else None
    if progress:
        progress.done()
    print(f"riftd replay {capture.name if capture is not None else spec}: {summary(pipeline)}")
    report_outputs(outputs, "riftd replay")
    if pipeline.error:
        print(f"riftd replay: {pipeline.error}", file=sys.stderr)
    if trace_error:
        print(f"riftd replay: --trace: {trace_error} (no trace written)", file=sys.stderr)
        return rc or 1
    return rc


class _Progress:
    """One status line on stderr, refreshed at most every half second."""

    def __init__(self, pipeline, source):
        self.pipeline, self.source = pipeline, source
        self.last = 0.0

    def __call__(self) -> None:
        now = time.monotonic()
        if now - self.last < 0.5:
            return
        self.last = now
        frac = getattr(self.source, "progress", 0.0)
        st = self.pipeline.status()
        sys.stderr.write(
            f"\r  {frac * 100:5.1f}%  samples {st['samples']}  frames {st['frames']}  "
            f"{self.pipeline.fps():5.1f} fps "
        )
        sys.stderr.flush()

    def done(self) -> None:
        sys.stderr.write("\n")
