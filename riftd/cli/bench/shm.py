"""`riftd bench shm`: the shared-memory pose channel under load, while replaying with rendering on.

The daemon side (replay pipeline, renderer, pose writer) runs in this process; ``--readers`` reader
processes (32 by default) call ``PoseReader.latest()`` back to back for ``--seconds``. Reports the read
time p50/p99 over all readers, the reads, the retries (slot being written), the torn reads (a copy
that passed the seqlock but not its slot checksum: the target is 0), and the writer's cost per pose
and per sample (time in ``publish`` on the reader thread). ``--json`` prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import sys
import time
from dataclasses import dataclass
from multiprocessing.queues import Queue
from multiprocessing.synchronize import Event
from typing import TYPE_CHECKING, Any

from riftd.cli.args import Subparsers
from riftd.cli.bench.daemon import bench_daemon
from riftd.cli.bench.hist import Histogram
from riftd.core.contracts import PoseSnapshot
from riftd.core.errors import UserError

if TYPE_CHECKING:
    from riftd.api.shm import PoseShmWriter
    from riftd.daemon.pipeline import Pipeline


def add_parser(bsub: Subparsers) -> None:
    p = bsub.add_parser("shm", help="shared-memory pose channel: read time and torn reads under load")
    p.add_argument("--seconds", type=float, default=5.0, help="read duration (default 5)")
    p.add_argument("--readers", type=int, default=32, help="reader processes (default 32)")
    p.add_argument("--no-render", action="store_true", help="replay without the raycaster")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.set_defaults(func=run)


@dataclass(frozen=True)
class ShmArgs:
    seconds: float
    readers: int
    render: bool
    json: bool

    @classmethod
    def read(cls, ns: argparse.Namespace) -> ShmArgs:
        args = cls(ns.seconds, ns.readers, not ns.no_render, ns.json)
        if args.readers < 1 or args.seconds <= 0:
            raise UserError("need --readers >= 1 and --seconds > 0")
        return args


@dataclass(frozen=True)
class ReaderResult:
    """One reader process's count, sent back through its queue."""

    bins: list[int]
    reads: int
    torn: int
    retries: int
    failures: int


def _reader(path: str, seconds: float, ready: Queue[int], start: Event, q: Queue[ReaderResult]) -> None:
    from riftd.api.pose_reader import PoseChannelError, PoseReader

    hist = Histogram()
    reads = failures = empty = 0
    clock = time.perf_counter
    with PoseReader(path) as r:
        ready.put(os.getpid())
        start.wait(120)
        deadline = clock() + seconds
        while True:
            t0 = clock()
            if t0 >= deadline:
                break
            try:
                p = r.latest()
            except PoseChannelError:
                failures += 1
                continue
            hist.append(clock() - t0)
            if p is None:
                empty += 1
            reads += 1
        q.put(ReaderResult(hist.bins, reads, r.torn, r.retries, failures))


class _TimedWriter:
    """The pose writer, with the time of each publish recorded (the cost the reader thread pays)."""

    def __init__(self, writer: PoseShmWriter):
        self.writer = writer
        self.hist = Histogram()
        self.total_s = 0.0
        self.poses = 0

    def on_pose(self, pose: PoseSnapshot) -> None:
        t0 = time.perf_counter()
        self.writer.on_pose(pose)
        dt = time.perf_counter() - t0
        self.hist.append(dt)
        self.total_s += dt
        self.poses += 1

    def close(self) -> None:
        self.writer.close()


@dataclass(frozen=True)
class _Window:
    """The read window: the readers' results and what the daemon did meanwhile."""

    results: list[ReaderResult]
    wall_s: float
    load: float
    poses: int
    publish_s: float
    samples: int
    frames: int
    lost: int


def _read_window(args: ShmArgs, pipeline: Pipeline, timed: _TimedWriter, path: str) -> _Window:
    """Start the readers, let them all map the segment, then read for ``seconds`` together."""
    ctx = mp.get_context("spawn")
    q: Queue[ReaderResult] = ctx.Queue()
    start = ctx.Event()
    ready: Queue[int] = ctx.Queue()
    procs = [
        ctx.Process(target=_reader, args=(path, args.seconds, ready, start, q), daemon=True)
        for _ in range(args.readers)
    ]
    try:
        for p in procs:
            p.start()
        for _ in procs:  # every reader has mapped the segment
            ready.get(timeout=120)
        load = os.getloadavg()[0]
        poses0, t_pub0 = timed.poses, timed.total_s
        samples0, frames0 = pipeline.samples_fed, pipeline.frames
        t0 = time.monotonic()
        start.set()
        results = [q.get(timeout=args.seconds + 120) for _ in procs]
        wall = time.monotonic() - t0
        return _Window(
            results=results,
            wall_s=wall,
            load=load,
            poses=timed.poses - poses0,
            publish_s=timed.total_s - t_pub0,
            samples=pipeline.samples_fed - samples0,
            frames=pipeline.frames - frames0,
            lost=pipeline.continuity()["lost_in_pipeline"],
        )
    finally:
        for p in procs:
            p.join(10)


def run(ns: argparse.Namespace) -> int:
    from riftd.api import shm

    args = ShmArgs.read(ns)
    print(
        f"bench shm: {args.readers} readers for {args.seconds:g} s, replaying in a loop, rendering "
        f"{'on' if args.render else 'off'}",
        file=sys.stderr,
    )
    # The writer's segment sits in a folder of its own, removed with the daemon's.
    with bench_daemon(render=args.render, serve=False, warm_frames=1, prefix="riftd-bench-shm-") as d:
        timed = _TimedWriter(shm.PoseShmWriter(shm.segment_path(d.socket)))
        d.pipeline.add_observer(timed)
        window = _read_window(args, d.pipeline, timed, str(timed.writer.path))
    report = _report(args, window, timed)
    if args.json:
        print(json.dumps(report))
    else:
        _print(report)
    return 0 if report["torn_reads"] == 0 else 1


def _report(args: ShmArgs, w: _Window, timed: _TimedWriter) -> dict[str, Any]:
    hist = Histogram()
    for r in w.results:
        hist.merge(r.bins)
    reads = sum(r.reads for r in w.results)
    wall, poses, samples = w.wall_s, w.poses, w.samples
    report: dict[str, Any] = {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "load_average_1m": w.load,
        "rendering": args.render,
        "readers": args.readers,
        "seconds": wall,
        "reads": reads,
        "reads_per_s": reads / wall if wall else 0.0,
        "read_us": {"p50": hist.percentile(50) * 1e6, "p99": hist.percentile(99) * 1e6},
        "torn_reads": sum(r.torn for r in w.results),
        "retries": sum(r.retries for r in w.results),
        "failed_reads": sum(r.failures for r in w.results),
        "poses_published": poses,
        "writer_us_per_pose": w.publish_s / poses * 1e6 if poses else None,
        "writer_us_per_sample": w.publish_s / samples * 1e6 if samples else None,
        "writer_publish_us": {"p50": timed.hist.percentile(50) * 1e6, "p99": timed.hist.percentile(99) * 1e6},
        "samples": samples,
        "lost_samples": w.lost,
        "frames": w.frames,
        "fps": w.frames / wall if wall else 0.0,
    }
    report["targets"] = {
        "read_p99_us<=20": report["read_us"]["p99"] <= 20.0,
        "torn_reads==0": report["torn_reads"] == 0,
    }
    return report


def _print(r: dict[str, Any]) -> None:
    ok = r["targets"]
    print(
        f"riftd bench shm ({r['machine']}, load {r['load_average_1m']:.1f}, rendering "
        f"{'on' if r['rendering'] else 'off'}, {r['fps']:.1f} fps)\n"
        f"  {r['readers']} readers, {r['reads']:,} reads in {r['seconds']:.1f} s ({r['reads_per_s']:,.0f}/s)\n"
        f"  read p50 {r['read_us']['p50']:.2f} us, p99 {r['read_us']['p99']:.2f} us "
        f"(target <= 20 us: {'met' if ok['read_p99_us<=20'] else 'NOT met'})\n"
        f"  torn reads {r['torn_reads']} (target 0: {'met' if ok['torn_reads==0'] else 'NOT met'}), "
        f"retries {r['retries']}, failed {r['failed_reads']}\n"
        f"  writer: {r['poses_published']:,} poses, mean {_us(r['writer_us_per_pose'])} per pose, "
        f"{_us(r['writer_us_per_sample'])} per sample (publish p50 {r['writer_publish_us']['p50']:.1f} us, "
        f"p99 {r['writer_publish_us']['p99']:.1f} us: thread switches included); "
        f"samples lost {r['lost_samples']}"
    )


def _us(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.2f} us"
