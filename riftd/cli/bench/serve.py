"""`riftd bench serve`: the socket API under load while replaying with rendering on.

What it measures is kept apart from what it costs. The daemon (replay pipeline, renderer in its own
process, server) runs in this process; the load runs in ONE other process, an asyncio loop with
``--clients`` connections looping ``pose`` and ``--subscribers`` connections subscribed to the pose
topic (32 connections by default), and that process reports its own CPU time, so a reader can see
how much of the machine the load itself took.

Reported: the client-side ``pose`` round trip (p50/p99/max) next to the server-side handling time
(parse, answer, hand to the socket; measured inside the server), the tracker lag (age of the newest
fused sample on the source clock, sampled at ``LAG_HZ`` on the server's event loop), samples lost in
the pipeline, each subscriber's delivered rate against what it asked for (its shortfall: the pose topic sends only
new poses, so the most it can get is the pose publication rate), frames rendered meanwhile, and the
daemon's memory. ``--json`` prints one JSON object; results.json and report.md go to ``--out``. The load itself:
riftd.cli.bench.serve_load; the daemon: riftd.cli.bench.daemon.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import multiprocessing as mp
import os
import platform
import resource
import sys
import threading
import time
from dataclasses import dataclass
from multiprocessing.queues import Queue
from pathlib import Path
from typing import TYPE_CHECKING, Any

from riftd.cli.args import Subparsers
from riftd.cli.bench.background import cpu_bound
from riftd.cli.bench.daemon import BenchDaemon, bench_daemon
from riftd.cli.bench.hist import Histogram
from riftd.cli.bench.serve_load import LoadResult, LoadSpec, load_process
from riftd.core.contracts import JsonObject, PoseSnapshot
from riftd.core.errors import UserError

if TYPE_CHECKING:
    from riftd.daemon.pipeline import Pipeline

LAG_HZ = 500  # tracker-lag sampling rate in the daemon


def add_parser(bsub: Subparsers) -> None:
    p = bsub.add_parser("serve", help="socket API latency and fan-out under load while replaying")
    p.add_argument("--seconds", type=float, default=10.0, help="load duration (default 10)")
    p.add_argument("--clients", type=int, default=24, help="connections looping pose calls (default 24)")
    p.add_argument("--subscribers", type=int, default=8, help="pose subscriber connections (default 8)")
    p.add_argument("--rate", type=float, default=1000.0, help="subscription rate in Hz (default 1000)")
    p.add_argument(
        "--pose-hz",
        type=float,
        default=100.0,
        help="each client's pose call rate (default 100, a client polling once a frame); 0 = back to back, "
        "the next as soon as the answer is in: a throughput test, whose round trip is the wait behind the "
        "other clients (Little's law)",
    )
    p.add_argument("--no-render", action="store_true", help="replay without the raycaster")
    p.add_argument("--capture", help="capture to replay in a loop (default: the bundled demo)")
    p.add_argument("--out", default="reports/bench-serve", help="report folder (default reports/bench-serve)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument(
        "--background",
        type=int,
        default=0,
        metavar="N",
        help="N other CPU-bound processes run throughout, daemon start included (default 0)",
    )
    p.add_argument(
        "--load-priority",
        choices=("default", "daemon"),
        default="default",
        help="the load process's priority: default, or daemon (it asks for what the daemon's server thread "
        "asks for, as a compositor asks for its frame threads: the round trip is then the daemon's, not the "
        "load's wait for a CPU beside the background processes)",
    )
    p.set_defaults(func=run)


@dataclass(frozen=True)
class ServeArgs:
    seconds: float
    clients: int
    subscribers: int
    rate: float
    pose_hz: float
    render: bool
    capture: Path | None
    out: Path
    json: bool
    background: int = 0
    load_priority: str = "default"

    @classmethod
    def read(cls, ns: argparse.Namespace) -> ServeArgs:
        args = cls(
            seconds=ns.seconds,
            clients=ns.clients,
            subscribers=ns.subscribers,
            rate=ns.rate,
            pose_hz=ns.pose_hz,
            render=not ns.no_render,
            capture=Path(ns.capture) if ns.capture else None,
            out=Path(ns.out),
            json=ns.json,
            background=ns.background,
            load_priority=ns.load_priority,
        )
        if (
            args.background < 0
            or args.clients < 0
            or args.subscribers < 0
            or not args.seconds > 0
            or not 0 < args.rate <= 1000
            or not 0 <= args.pose_hz <= 1e5
        ):
            raise UserError(
                "need --background/--clients/--subscribers >= 0, --seconds > 0, 0 < --rate <= 1000, 0 <= --pose-hz <= 1e5"
            )
        return args


def _rss_kib() -> dict[str, int]:
    out = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(("VmRSS:", "VmHWM:")):
            k, v = line.split(":")
            out[k] = int(v.split()[0])
    return out


class _LagSampler:
    """Tracker lag: the source clock minus the arrival time of the newest sample the tracker has fused,
    sampled at LAG_HZ by a timer on the server's own event loop: the age a pose request would see, and
    no extra thread contending for the daemon's interpreter (a sampling thread's 500 wake-ups a second
    would add to the very waits it measures)."""

    def __init__(self, pipeline: Pipeline, loop: asyncio.AbstractEventLoop):
        self.pipeline = pipeline
        self.loop = loop
        self.hist = Histogram()
        #: how late each tick fired: the server loop's own wait for a CPU and the interpreter, which
        #: every request it reads shares
        self.late = Histogram()
        self._due: float | None = None
        self._stopped = threading.Event()

    def start(self) -> None:
        self.loop.call_soon_threadsafe(self._tick)

    def _tick(self) -> None:
        if self._stopped.is_set():
            return
        now = self.loop.time()
        if self._due is not None:
            self.late.append(max(0.0, now - self._due))
        last = self.pipeline.accounting.t_host_last
        if last is not None:
            self.hist.append(max(0.0, self.pipeline.source.clock() - last))
        self._due = max((self._due or now) + 1.0 / LAG_HZ, now)
        self.loop.call_at(self._due, self._tick)

    def stop(self) -> None:
        self._stopped.set()  # the next tick ends the chain (the loop may already have stopped)


class _HandleTimes(collections.deque[float]):
    """``Server.handle_times`` that keeps a fixed-memory histogram instead of every value (a deque
    of length 0: nothing is stored), so recording never grows the memory being measured."""

    def __init__(self) -> None:
        super().__init__(maxlen=0)
        self.hist = Histogram()

    def append(self, seconds: float) -> None:
        self.hist.append(seconds)


class _PoseCounter:
    """Counts poses published (the most a pose subscriber can be sent)."""

    def __init__(self) -> None:
        self.n = 0

    def on_pose(self, pose: PoseSnapshot) -> None:
        self.n += 1


@dataclass(frozen=True)
class _Window:
    """What the daemon did while the load ran: its wall time, samples, frames, poses, CPU and memory."""

    wall_s: float
    load: LoadResult
    load_before: float
    samples: int
    lost: int
    frames: int
    pose_rate: float
    governor: object
    daemon_cpu_s: float
    mem_before: dict[str, int]
    mem_after: dict[str, int]
    handled: Histogram
    lag: Histogram
    server_late: Histogram


def _run_load(args: ServeArgs, sock: Path) -> LoadResult:
    ctx = mp.get_context("spawn")
    q: Queue[LoadResult] = ctx.Queue()
    spec = LoadSpec(
        str(sock), args.clients, args.subscribers, args.seconds, args.pose_hz, args.rate, args.load_priority
    )
    proc = ctx.Process(target=load_process, args=(spec, q))
    proc.start()
    load = q.get(timeout=args.seconds + 120)
    proc.join(30)
    return load


def _measure(args: ServeArgs, d: BenchDaemon, poses: _PoseCounter) -> tuple[_Window, int]:
    """Run the load against ``d``; the window's figures and the pipeline's lost count at its start."""
    pipeline, server = d.pipeline, d.server
    assert server is not None
    lag = _LagSampler(pipeline, server.loop)
    mem_before = _rss_kib()
    load_before = os.getloadavg()[0]  # other work on the machine competes for the same CPUs
    samples0, frames0, poses0 = pipeline.samples_fed, pipeline.frames, poses.n
    lost0 = pipeline.continuity()["lost_in_pipeline"]
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    handled = _HandleTimes()
    server.handle_times = handled
    lag.start()
    t0 = time.monotonic()
    load = _run_load(args, d.socket)
    wall = time.monotonic() - t0
    lag.stop()
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    window = _Window(
        wall_s=wall,
        load=load,
        load_before=load_before,
        samples=pipeline.samples_fed - samples0,
        lost=0,
        frames=pipeline.frames - frames0,
        pose_rate=(poses.n - poses0) / wall if wall else 0.0,
        governor=pipeline.stats().get("governor"),
        daemon_cpu_s=(cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime),
        mem_before=mem_before,
        mem_after=_rss_kib(),
        handled=handled.hist,
        lag=lag.hist,
        server_late=lag.late,
    )
    return window, lost0


def run(ns: argparse.Namespace) -> int:
    import dataclasses

    args = ServeArgs.read(ns)
    poses = _PoseCounter()
    capture = args.capture or _bundled()
    print(
        f"bench serve: replaying {capture.name} in a loop, rendering {'on' if args.render else 'off'}; one load "
        f"process: {args.clients} pose clients + {args.subscribers} subscribers at {args.rate:g} Hz for "
        f"{args.seconds:g} s; {args.background} other CPU-bound processes",
        file=sys.stderr,
    )
    with (
        cpu_bound(args.background) as bg,
        bench_daemon(render=args.render, capture=capture, observers=[poses]) as d,
    ):
        window, lost0 = _measure(args, d, poses)
        priority = d.pipeline.status()["priority"]
    # counted once the pipeline stopped: every sample read by then is accounted for
    window = dataclasses.replace(window, lost=d.pipeline.continuity()["lost_in_pipeline"] - lost0)
    report = _report(args, capture, window)
    report["background"] = bg.as_dict()
    report["priority"] = priority
    return publish(
        report, _markdown(report), args.out, args.json, ok=window.lost == 0 and not report["pose_errors"]
    )


def _bundled() -> Path:
    from riftd.core import paths

    return paths.bundled_capture()


def _subscriptions(args: ServeArgs, w: _Window) -> list[dict[str, Any]]:
    subs = []
    for s in w.load.subscribers:
        got = s.received / s.seconds if s.seconds else 0.0
        expected = min(args.rate, w.pose_rate)  # only new poses are sent
        subs.append(
            {
                "requested_hz": args.rate,
                "delivered_hz": got,
                "new_poses_hz": w.pose_rate,
                "shortfall_hz": max(0.0, expected - got),
                "dropped": s.dropped,
                "out_of_order": s.non_increasing,
                "error": s.error,
            }
        )
    return subs


def _report(args: ServeArgs, capture: Path, w: _Window) -> dict[str, Any]:
    load = w.load
    pose_hist = Histogram()
    pose_hist.merge(load.pose_bins)
    load_late = Histogram()
    load_late.merge(load.loop_late_bins)
    subs = _subscriptions(args, w)
    wall = w.wall_s
    report: dict[str, Any] = {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "load_average_1m_before": w.load_before,
        "rendering": args.render,
        "capture": capture.name,
        "seconds": load.wall_s,
        "clients": args.clients,
        "subscribers": args.subscribers,
        "rate_hz": args.rate,
        "pose_hz_per_client": args.pose_hz,
        "pose_requests": pose_hist.n,
        "pose_requests_per_s": pose_hist.n / load.wall_s if load.wall_s else 0.0,
        "pose_errors": load.n_errors,
        "pose_ms": {**_ms(pose_hist), "max": load.pose_max_s * 1e3},
        "server_ms": _ms(w.handled),
        "tracker_lag_ms": _ms(w.lag),
        "server_loop_late_ms": _ms(w.server_late),
        "load_loop_late_ms": _ms(load_late),
        "load_priority": load.priority,
        "lost_samples": w.lost,
        "samples": w.samples,
        "sample_rate_hz": w.samples / wall if wall else 0.0,
        "new_poses_hz": w.pose_rate,
        "subscriptions": subs,
        "frames": w.frames,
        "fps": w.frames / wall if wall else 0.0,
        "governor": w.governor,
        "load_process_cpu_s": load.cpu_s,
        "load_process_cpu_share": load.cpu_s / load.wall_s if load.wall_s else 0.0,
        "daemon_cpu_s": w.daemon_cpu_s,
        "rss_kib": {
            "before": w.mem_before.get("VmRSS"),
            "after": w.mem_after.get("VmRSS"),
            "peak": w.mem_after.get("VmHWM"),
        },
    }
    report["targets"] = {
        "pose_p99_ms<=2": bool(pose_hist.n) and report["pose_ms"]["p99"] <= 2.0,
        "lost_samples==0": w.lost == 0,
        "tracker_lag_p99_ms<=2": bool(w.lag.n) and report["tracker_lag_ms"]["p99"] <= 2.0,
        "subscriptions_at_rate": all(s["shortfall_hz"] <= 0.05 * s["requested_hz"] for s in subs),
    }
    return report


def publish(report: JsonObject, md: str, out: Path, as_json: bool, ok: bool = True) -> int:
    """Write results.json and report.md into ``out``, then print the report; the exit status.

    Each file is written atomically: a full disk leaves the previous file (or none), never a
    truncated one, and gives status 1 with the message naming the file that could not be written.
    report.md goes second, so a failure there leaves no report.md that disagrees with results.json
    (the new results.json is then removed as well)."""
    from riftd.core import paths

    results = out / "results.json"
    try:
        out.mkdir(parents=True, exist_ok=True)
        paths.write_atomic(results, json.dumps(report, indent=2).encode())
    except OSError as exc:
        print(f"bench serve: {exc.strerror or exc}", file=sys.stderr)
        return 1
    try:
        paths.write_atomic(out / "report.md", md.encode())
    except OSError as exc:
        results.unlink(missing_ok=True)
        print(f"bench serve: {exc.strerror or exc} (results.json removed with it)", file=sys.stderr)
        return 1
    if as_json:
        print(json.dumps(report))
    else:
        print(md)
        print(f"bench serve: wrote {out}/results.json and {out}/report.md", file=sys.stderr)
    return 0 if ok else 1


def _ms(h: Histogram) -> dict[str, float]:
    return {"p50": h.percentile(50) * 1e3, "p99": h.percentile(99) * 1e3}


def _met(ok: bool) -> str:
    return "met" if ok else "NOT met"


def _background(r: dict[str, Any]) -> str:
    bg = r.get("background") or {}
    n = bg.get("processes", 0)
    if not n:
        return "none started by the benchmark"
    shares = ", ".join(f"{s:.0%}" for s in bg.get("cpu_share", []) if s is not None)
    return f"{n} CPU-bound processes (nice 0) throughout, each got {shares} of a core"


def _priorities(r: dict[str, Any]) -> str:
    p = r.get("priority") or {}
    render = p.get("render") or {}
    return (
        f"reader: {p.get('reader')}; server: {p.get('server')}; render process: "
        f"nice {render.get('nice', '-')}, {render.get('sched', '-')}"
    )


def _markdown(r: dict[str, Any]) -> str:
    t = r["targets"]
    pace = f"{r['pose_hz_per_client']:g} Hz each" if r["pose_hz_per_client"] > 0 else "back to back"
    gov = r["governor"] or {}
    subs = r["subscriptions"]
    worst = max(subs, key=lambda s: s["shortfall_hz"]) if subs else {"shortfall_hz": 0.0}
    rows = [
        ("machine", f"{r['machine']}; load average {r['load_average_1m_before']:.1f} at the start"),
        ("replay", f"{r['capture']} (loop, real time), rendering {'on' if r['rendering'] else 'off'}"),
        ("other load", _background(r)),
        ("priorities obtained", _priorities(r)),
        (
            "load (one process)",
            f"{r['clients']} clients looping pose ({pace}) + {r['subscribers']} pose subscribers at "
            f"{r['rate_hz']:g} Hz, {r['seconds']:.1f} s; its CPU {r['load_process_cpu_s']:.1f} s "
            f"({r['load_process_cpu_share']:.0%} of a core); daemon CPU {r['daemon_cpu_s']:.1f} s",
        ),
        (
            "pose requests",
            f"{r['pose_requests']:,} ({r['pose_requests_per_s']:,.0f}/s), errors {r['pose_errors']}",
        ),
        (
            "pose round trip p50 / p99 / max",
            f"{r['pose_ms']['p50']:.3f} / {r['pose_ms']['p99']:.3f} / {r['pose_ms']['max']:.1f} ms "
            f"(target p99 <= 2 ms: {_met(t['pose_p99_ms<=2'])})",
        ),
        ("server handling p50 / p99", f"{r['server_ms']['p50']:.3f} / {r['server_ms']['p99']:.3f} ms"),
        (
            "timer lateness p50 / p99: server loop, load loop",
            f"{r['server_loop_late_ms']['p50']:.3f} / {r['server_loop_late_ms']['p99']:.3f} ms, "
            f"{r['load_loop_late_ms']['p50']:.3f} / {r['load_loop_late_ms']['p99']:.3f} ms "
            f"(load process: {r['load_priority']})",
        ),
        (
            "tracker lag p50 / p99",
            f"{r['tracker_lag_ms']['p50']:.2f} / {r['tracker_lag_ms']['p99']:.2f} ms "
            f"(target p99 <= 2 ms: {_met(t['tracker_lag_p99_ms<=2'])})",
        ),
        (
            "samples",
            f"{r['samples']:,} ({r['sample_rate_hz']:,.0f}/s), lost {r['lost_samples']} "
            f"(target 0: {_met(t['lost_samples==0'])}); new poses {r['new_poses_hz']:.0f}/s",
        ),
        (
            "subscriptions",
            "none"
            if not subs
            else f"delivered {min(s['delivered_hz'] for s in subs):.0f}-{max(s['delivered_hz'] for s in subs):.0f}/s "
            f"each of {r['rate_hz']:g} asked; worst shortfall {worst['shortfall_hz']:.0f}/s against the "
            f"{min(r['rate_hz'], r['new_poses_hz']):.0f}/s it could get ({_met(t['subscriptions_at_rate'])})",
        ),
        (
            "frames",
            f"{r['frames']} ({r['fps']:.2f} fps); governor "
            + (f"rung {gov.get('level')}/{gov.get('levels')}, traced {gov.get('traced')}" if gov else "off"),
        ),
        (
            "memory (RSS)",
            f"{r['rss_kib']['before'] / 1024:.1f} MiB before, {r['rss_kib']['after'] / 1024:.1f} MiB after",
        ),
    ]
    return (
        "# riftd bench serve\n\n| what | measured |\n|---|---|\n"
        + "\n".join(f"| {a} | {b} |" for a, b in rows)
        + "\n"
    )
