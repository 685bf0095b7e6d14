"""`riftd replay [SPEC]`: play a capture through the same pipeline as the headset, on its clock.

SPEC is a capture path or any source spec ``riftd.drivers.open_source`` knows (``replay:PATH?speed=0``,
a scheme a plugin or test registered); ``--speed``/``--loop``/``--start``/``--seconds`` override the
spec's parameters when given."""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from riftd.cli.args import Subparsers
from riftd.cli.commands.dump import add_max_capture_flag, max_capture_opts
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
from riftd.core import paths
from riftd.core.errors import UserError
from riftd.daemon.latency_stage import LatencyStage
from riftd.daemon.present import PresentStage
from riftd.outputs import add_output_flag, open_outputs, report_outputs

if TYPE_CHECKING:
    from riftd.core.paths import AtomicTextOutput
    from riftd.core.sensor import SensorSource
    from riftd.daemon.config import Config
    from riftd.daemon.pipeline import Pipeline


def add_parser(sub: Subparsers) -> None:
    p = sub.add_parser(
        "replay",
        help="replay a capture through tracking and rendering (optionally serving the API)",
        description="Replay a usbmon capture (default: the bundled demo capture) through the "
        "same pipeline as `riftd run`, on the capture's own clock. A replay that renders starts its "
        "clock once the renderer is ready (its context made and its first frame compiled), so that no "
        "slot is skipped while the renderer starts.",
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
    p.add_argument(
        "--frames",
        type=int,
        metavar="N",
        help="stop after N rendered frames (ticked frames with --no-render)",
    )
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


@dataclass(frozen=True)
class ReplayArgs:
    capture: str | None
    speed: float | None
    loop: bool
    start: float | None
    seconds: float | None
    frames: int | None
    max_capture_mb: float | None
    serve: bool
    hold: bool
    out: Path | None
    trace: str | None
    latency_report: bool
    no_render: bool
    render: bool
    output: list[str] | None
    display: str | None

    @classmethod
    def read(cls, ns: argparse.Namespace) -> ReplayArgs:
        return cls(
            capture=ns.capture,
            speed=ns.speed,
            loop=ns.loop,
            start=ns.start,
            seconds=ns.seconds,
            frames=ns.frames,
            max_capture_mb=ns.max_capture_mb,
            serve=ns.serve,
            hold=ns.hold,
            out=Path(ns.out) if ns.out else None,
            trace=ns.trace,
            latency_report=ns.latency_report,
            no_render=ns.no_render,
            render=ns.render,
            output=ns.output,
            display=ns.display,
        )


def _source_opts(args: ReplayArgs) -> dict[str, object]:
    """The replay flags the user gave, as ``open_source`` options (they override the spec's parameters)."""
    if args.speed is not None and args.speed < 0:
        raise UserError("--speed must be >= 0 (0 = as fast as possible)")
    if args.start is not None and args.start < 0:
        raise UserError("--start must be >= 0")
    opts: dict[str, object] = {}
    if args.speed is not None:
        opts["speed"] = args.speed
    if args.loop:
        opts["loop"] = True
    if args.start is not None:
        opts["start_s"] = args.start
    if args.seconds is not None:
        opts["end_s"] = (args.start or 0.0) + args.seconds
    opts.update(max_capture_opts(args.max_capture_mb))
    return opts


def _capture_path(spec: str) -> Path | None:
    """The capture file ``spec`` names (checked to exist), None for a source that is not a capture."""
    from riftd.core.sensor import SensorError
    from riftd.drivers.registry import parse_spec

    try:
        parsed = parse_spec(spec)
    except SensorError as exc:
        raise UserError(str(exc)) from None
    capture = Path(parsed.target) if parsed.scheme == "replay" else None
    if capture is not None and not capture.is_file():
        raise UserError(f"{capture}: no such capture file")
    return capture


def _renders(args: ReplayArgs, config: Config) -> bool:
    """Whether frames are raycast: the config's choice, unless the flags say otherwise."""
    if args.frames is not None and args.frames < 1:
        raise UserError("--frames must be >= 1")
    if args.seconds is not None and args.seconds <= 0:
        raise UserError("--seconds must be > 0")
    render = bool(config["render.enabled"])
    if args.no_render:
        render = False
    elif args.trace and not (args.render or args.out or args.serve):
        render = False  # tracing alone needs no rays
    if args.out and not render:
        raise UserError("--out writes rendered frames; it cannot be combined with --no-render")
    return render


def _open_source(spec: str, args: ReplayArgs) -> SensorSource:
    from riftd.core.sensor import SensorError
    from riftd.drivers import open_source

    try:
        return open_source(spec, **_source_opts(args))
    except (SensorError, TypeError, ValueError) as exc:  # TypeError: a scheme without these options
        raise UserError(str(exc)) from None


def _open_trace(path: str | None) -> AtomicTextOutput | None:
    from riftd.core.paths import AtomicTextOutput

    if not path:
        return None
    try:
        return AtomicTextOutput(path)  # appears only when complete; a full disk is reported
    except OSError as exc:
        raise UserError(f"--trace: {exc.strerror}") from None


def _speed(source: SensorSource) -> float:
    """A virtual-clock source's pace (0: as fast as possible); 1 for any other source."""
    speed: object = getattr(source, "speed", 1.0)
    return float(speed) if isinstance(speed, int | float) else 1.0


def run(ns: argparse.Namespace) -> int:
    from riftd.daemon.pipeline import Pipeline

    args = ReplayArgs.read(ns)
    config = load_config(ns)
    spec = args.capture or str(paths.bundled_capture())
    capture = _capture_path(spec)
    if args.latency_report:
        from riftd.latency import report

        if capture is None:
            raise UserError(
                f"--latency-report analyses a recorded capture (a path or replay:PATH), not {spec!r}"
            )
        return report(capture, args.out)
    render = _renders(args, config)
    source = _open_source(spec, args)
    speed = _speed(source)  # speed 0 runs as fast as possible; everything else in real time
    outputs = open_outputs(args.output, neck_position)
    trace = _open_trace(args.trace)
    stage = PresentStage(args.display or config["display.output"] or "none", source)
    pipeline = Pipeline(
        source,
        config,
        renderer_factory=renderer_factory(render, stage.display),
        realtime=speed > 0,
        max_frames=args.frames,
        out_dir=args.out,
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
            companions=outputs,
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

    def __init__(self, pipeline: Pipeline, source: SensorSource):
        self.pipeline, self.source = pipeline, source
        self.last = 0.0

    def __call__(self) -> None:
        now = time.monotonic()
        if now - self.last < 0.5:
            return
        self.last = now
        frac: object = getattr(self.source, "progress", 0.0)
        done = float(frac) if isinstance(frac, int | float) else 0.0
        st = self.pipeline.status()
        sys.stderr.write(
            f"\r  {done * 100:5.1f}%  samples {st['samples']}  frames {st['frames']}  "
            f"{self.pipeline.fps():5.1f} fps "
        )
        sys.stderr.flush()

    def done(self) -> None:
        sys.stderr.write("\n")
