"""`make demo`: the first thing a newcomer runs.

Replays the bundled capture in real time (looping) with rendering on, serves the socket API on a
private socket, shows a live stats table read back through that API, and runs three phases of equal
wall time once the first frame is on screen, switching the sampling mode through `config.set`
(adaptive, full, conventional), so the report compares them. The frame-time governor holds each
frame within DEMO_BUDGET_MS by lowering density where the CPU renders (llvmpipe); the report says what
it chose per phase. Writes the last frame of each phase (both eyes, PNG, through the API's `snapshot`),
the ray table, the phases and the frame rates to ./demo-report/ (stats.json: ``phases``, a list of
{mode, fps, frames, governor}; the report itself: riftd.cli.demo_report). Only those frames are written:
encoding every frame as a PNG costs more CPU than rendering it, and would starve the renderer.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from riftd.cli.demo_report import DemoResult, PhaseStats, write_report
from riftd.cli.replies import Frame, Pose, Reply, Stats, objects
from riftd.core import paths
from riftd.core.contracts import JsonObject

if TYPE_CHECKING:
    from rich.live import Live

    from riftd.api.client import Client
    from riftd.cli.commands.watch import Reading
    from riftd.daemon.pipeline import Pipeline

DEMO_SECONDS = 9.0  # wall seconds of the three phases together
PHASE_MODES = ("adaptive", "full", "conventional")
#: Frame-time budget of the demo: 80 ms = 12.5 fps, so that a moving picture (>= 10 fps) survives
#: some jitter on a 2-core llvmpipe machine; the daemon's default is the display period (13.3 ms).
DEMO_BUDGET_MS = 80.0
FIRST_FRAME_TIMEOUT_S = 180.0  # renderer start-up (process, context, shader compiles) on a busy machine
POLL_S = 0.1  # how often the table is read back through the API


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m riftd.cli.demo", description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--out", default="demo-report", help="report folder (default ./demo-report)")
    ap.add_argument(
        "--seconds", type=float, default=DEMO_SECONDS, help="wall seconds of the three phases together"
    )
    ap.add_argument("--no-render", action="store_true", help="skip the raycaster (no GL needed)")
    ns = ap.parse_args(argv)
    seconds: float = ns.seconds
    no_render: bool = ns.no_render

    from riftd.core.logs import setup_logging

    setup_logging(0)
    out = Path(ns.out).resolve()
    if out.exists():
        shutil.rmtree(out)
    (out / "frames").mkdir(parents=True)
    t_start = time.monotonic()
    gl = None if no_render else _gl_renderer()
    result = _run(out, seconds, gl is not None)
    result.gl_renderer = gl
    result.demo_wall_s = time.monotonic() - t_start
    write_report(out, result)
    print(
        f"\nriftd demo: report written to {out}/ (report.md, frames/*.png, stats.json) "
        f"in {result.demo_wall_s:.1f} s"
    )
    return 0 if Reply.of(result.status, "status").raw("error", None) is None else 1


def _gl_renderer() -> str | None:
    """The GL renderer's name (e.g. llvmpipe), or None with the reason printed when there is no GL."""
    from riftd.render.context import GLUnavailable, create_context, describe

    try:
        ctx = create_context()
    except GLUnavailable as exc:
        print(f"riftd demo: rendering off: {exc}", file=sys.stderr)
        return None
    name = describe(ctx)["GL_RENDERER"]
    ctx.release()
    return name


@dataclass
class _Phase:
    """One sampling mode's stretch of wall time (monotonic seconds; ``t1`` None while it runs)."""

    mode: str
    t0: float
    t1: float | None = None


@dataclass
class _Phases:
    """Drives the phases through the API: the first once a frame is on screen (or rendering is off,
    or the renderer took FIRST_FRAME_TIMEOUT_S to start), the next each ``phase_s``; each phase ends
    with a snapshot of its newest frame."""

    client: Client
    render: bool
    phase_s: float
    t_open: float
    calls: list[JsonObject] = field(default_factory=list)
    phases: list[_Phase] = field(default_factory=list)

    def step(self, stats: Stats) -> bool:
        """After one poll: start or end a phase when it is due; True once the last one ended."""
        now = time.monotonic()
        started = stats.frames > 0 or not self.render or now - self.t_open > FIRST_FRAME_TIMEOUT_S
        if not started or (self.phases and now - self.phases[-1].t0 < self.phase_s):
            return False
        if self.phases:
            self.phases[-1].t1 = now
            if self.render:  # the phase's newest frame, in frames/
                name = f"phase{len(self.phases)}_{self.phases[-1].mode}.png"
                self.calls.append({"method": "snapshot", "result": self.client.call("snapshot", name=name)})
                now = time.monotonic()  # the next phase starts after the read-back
        if len(self.phases) == len(PHASE_MODES):
            return True
        mode = PHASE_MODES[len(self.phases)]
        res: object = self.client.call("config.set", **{"render.mode": mode})
        self.calls.append({"method": "config.set", "params": {"render.mode": mode}, "result": res})
        self.phases.append(_Phase(mode, now))
        return False


def _poll(client: Client, live: Live) -> Reading:
    """Read status, stats and pose back through the API into the live table."""
    from riftd.api.client import RpcError
    from riftd.cli.commands.watch import Reading, build_table

    status: object = client.call("status")
    stats: object = client.call("stats")
    try:
        pose: object | None = client.call("pose")
    except RpcError:
        pose = None
    reading = Reading.parse(status, stats, pose)
    live.update(build_table(reading))
    return reading


@dataclass
class _Firsts:
    """Seconds from the start to the first pose (the renderer ready: a replay that renders starts its
    clock then) and to the first rendered frame; the last pose read."""

    pose_s: float | None = None
    frame_s: float | None = None
    pose: Pose | None = None


def _drive(pipeline: Pipeline, client: Client, live: Live, phases: _Phases) -> _Firsts:
    """Poll until the last phase ended (or the replay did)."""
    firsts = _Firsts()
    while not pipeline.finished:
        reading = _poll(client, live)
        firsts.pose = reading.pose
        now = time.monotonic() - phases.t_open
        if firsts.pose is not None and firsts.pose_s is None:
            firsts.pose_s = now
        if reading.stats.frames > 0 and firsts.frame_s is None:
            firsts.frame_s = now
        if phases.step(reading.stats):
            break
        time.sleep(POLL_S)
    return firsts


def _run(out: Path, seconds: float, render: bool) -> DemoResult:
    from rich.console import Console
    from rich.live import Live

    from riftd.api import shm
    from riftd.api.client import Client
    from riftd.api.server import Server
    from riftd.cli.commands.watch import Reading, build_table
    from riftd.cli.service import renderer_factory
    from riftd.daemon.config import Config
    from riftd.daemon.pipeline import Pipeline
    from riftd.daemon.priority import ThreadPriorities
    from riftd.drivers.dk2.replay import ReplaySource

    config = Config.load(paths.config_file("riftd.toml"))  # the bundled defaults, whatever the user has
    config.set({"render": {"budget_ms": DEMO_BUDGET_MS, "mode": PHASE_MODES[0]}})
    capture = paths.bundled_capture()
    source = ReplaySource(capture, speed=1.0, loop=True)
    pipeline = Pipeline(
        source,
        config,
        renderer_factory=renderer_factory(render),
        realtime=True,
        priorities=ThreadPriorities(config["server.thread_priority"]),  # as `riftd run` asks
    )
    sockdir = Path(tempfile.mkdtemp(prefix="riftd-demo-"))
    sock = sockdir / "riftd.sock"
    server = Server(pipeline, sock, snapshot_dir=out / "frames", pose_channel=shm.attach(pipeline, sock))
    console = Console()
    console.print(
        f"[bold]riftd demo[/]: replaying {capture.name} (real time, looping; rendering "
        f"{'on' if render else 'off'}), then {len(PHASE_MODES)} phases of {seconds / len(PHASE_MODES):g} s "
        f"({', '.join(PHASE_MODES)}), API on {sock}"
    )
    t_open = time.monotonic()
    pipeline.start()
    server.start()
    if server.thread_id is not None and pipeline.priorities is not None:
        pipeline.priorities.raise_thread("server", server.thread_id)
    try:
        with Client(sock, timeout=30) as client, Live(console=console, refresh_per_second=4) as live:
            phases = _Phases(client, render, seconds / len(PHASE_MODES), t_open)
            phases.calls.append({"method": "version", "result": client.call("version")})
            firsts = _drive(pipeline, client, live, phases)
            pipeline.stop()  # the frame thread finishes its frame; the socket keeps serving
            pipeline.wait(60)
            status: object = client.call("status")
            stats: object = client.call("stats")
            frames: object = client.call("frames", last=config["render.ring_frames"])
            final = Reading.parse(status, stats, None)
            live.update(build_table(Reading(final.status, final.stats, firsts.pose)))
    finally:
        server.stop()
        pipeline.stop()
        pipeline.join(30)
        shutil.rmtree(sockdir, ignore_errors=True)
    return DemoResult(
        status=status,
        stats=stats,
        frames=frames,
        calls=phases.calls,
        render=render,
        seconds=seconds,
        capture=str(capture),
        continuity=pipeline.continuity(),
        config={k: v for k, v in config.as_dict().items()},
        first_pose_s=firsts.pose_s,
        phases=_phase_stats(phases.phases, frames),
        first_frame_s=firsts.frame_s,
    )


def _phase_stats(phases: list[_Phase], frames: object) -> list[PhaseStats]:
    """Per phase: frames rendered in its mode, their rate over the phase's wall time, and the
    governor's state after its last frame (budget, chosen settings, headroom, floor)."""
    replies = objects(frames, "frames")
    parsed = [Frame.parse(r) for r in replies]
    out = []
    for ph in phases:
        fs = [k for k, f in enumerate(parsed) if f.mode == ph.mode and f.rendered]
        wall = (ph.t1 if ph.t1 is not None else ph.t0) - ph.t0
        gov = replies[fs[-1]].maybe_obj("governor") if fs else None
        out.append(
            PhaseStats(
                mode=ph.mode,
                fps=len(fs) / wall if wall > 0 else 0.0,
                frames=len(fs),
                seconds=wall,
                governor=None if gov is None else gov.obj,
            )
        )
    return out


if __name__ == "__main__":
    sys.exit(main())
