"""`riftd bench shm`: the shared-memory pose channel under load, while replaying with rendering on.

The daemon side (replay pipeline, renderer, pose writer) runs in this process; ``--readers`` reader
processes (32 by default) call ``PoseReader.latest()`` back to back for ``--seconds``. Reports the read
time p50/p99 over all readers, the reads, the retries (slot being written), the torn reads (a copy
that passed the seqlock but not its slot checksum: the target is 0), and the writer's cost per pose
and per sample (time in ``publish`` on the reader thread). ``--json`` prints one JSON object.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from riftd.cli.bench.hist import Histogram


def add_parser(bsub: Any) -> None:
    p = bsub.add_parser("shm", help="shared-memory pose channel: read time and torn reads under load")
    p.add_argument("--seconds", type=float, default=5.0, help="read duration (default 5)")
    p.add_argument("--readers", type=int, default=32, help="reader processes (default 32)")
    p.add_argument("--no-render", action="store_true", help="replay without the raycaster")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.set_defaults(func=run)


def _reader(path: str, seconds: float, ready: Any, start: Any, q: Any) -> None:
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
        q.put({"bins": hist.bins, "reads": reads, "torn": r.torn, "retries": r.retries, "failures": failures})


class _TimedWriter:
    """The pose writer, with the time of each publish recorded (the cost the reader thread pays)."""

    def __init__(self, writer: Any):
        self.writer = writer
        self.hist = Histogram()
        self.total_s = 0.0
        self.poses = 0

    def on_pose(self, pose: Any) -> None:
        t0 = time.perf_counter()
        self.writer.on_pose(pose)
        dt = time.perf_counter() - t0
        self.hist.append(dt)
        self.total_s += dt
        self.poses += 1

    def close(self) -> None:
        self.writer.close()


def run(args: Any) -> int:
    from riftd.api import shm
    from riftd.cli.service import renderer_factory
    from riftd.core import paths
    from riftd.core.errors import UserError
    from riftd.daemon.config import Config
    from riftd.daemon.pipeline import Pipeline
    from riftd.drivers.dk2.replay import ReplaySource

    if args.readers < 1 or args.seconds <= 0:
        raise UserError("need --readers >= 1 and --seconds > 0")
    config = Config.load(paths.config_file("riftd.toml"))
    render = not args.no_render
    source = ReplaySource(paths.bundled_capture(), speed=1.0, loop=True)
    pipeline = Pipeline(source, config, renderer_factory=renderer_factory(render), realtime=True)
    tmp = Path(tempfile.mkdtemp(prefix="riftd-bench-shm-"))
    writer = shm.PoseShmWriter(shm.segment_path(tmp / "riftd.sock"))
    timed = _TimedWriter(writer)
    pipeline.add_observer(timed)
    log = sys.stderr
    print(
        f"bench shm: {args.readers} readers for {args.seconds:g} s, replaying in a loop, rendering "
        f"{'on' if render else 'off'}",
        file=log,
    )
    ctx = mp.get_context("spawn")
    q: Any = ctx.Queue()
    start = ctx.Event()
    ready: Any = ctx.Queue()
    procs = [
        ctx.Process(target=_reader, args=(str(writer.path), args.seconds, ready, start, q), daemon=True)
        for _ in range(args.readers)
    ]
    results: list[dict[str, Any]] = []
    pipeline.start()
    try:
        t_warm = time.monotonic()
        while render and pipeline.frames < 1 and time.monotonic() - t_warm < 120:
            time.sleep(0.05)
        for p in procs:
            p.start()
        for _ in procs:  # every reader has mapped the segment
            ready.get(timeout=120)
        load = os.getloadavg()[0]
        poses0, t_pub0 = timed.poses, timed.total_s
        samples0, frames0 = pipeline.samples_fed, pipeline.frames
        t0 = time.monotonic()
        start.set()
        for _ in procs:
            results.append(q.get(timeout=args.seconds + 120))
        wall = time.monotonic() - t0
        poses, pub_s = timed.poses - poses0, timed.total_s - t_pub0
        samples = pipeline.samples_fed - samples0
        frames = pipeline.frames - frames0
        cont = pipeline.continuity()
    finally:
        for p in procs:
            p.join(10)
        pipeline.stop()
        pipeline.join(30)
        shutil.rmtree(tmp, ignore_errors=True)
    hist = Histogram()
    for r in results:
        hist.merge(r["bins"])
    reads = sum(r["reads"] for r in results)
    report = {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "load_average_1m": load,
        "rendering": render,
        "readers": args.readers,
        "seconds": wall,
        "reads": reads,
        "reads_per_s": reads / wall if wall else 0.0,
        "read_us": {"p50": hist.percentile(50) * 1e6, "p99": hist.percentile(99) * 1e6},
        "torn_reads": sum(r["torn"] for r in results),
        "retries": sum(r["retries"] for r in results),
        "failed_reads": sum(r["failures"] for r in results),
        "poses_published": poses,
        "writer_us_per_pose": pub_s / poses * 1e6 if poses else None,
        "writer_us_per_sample": pub_s / samples * 1e6 if samples else None,
        "writer_publish_us": {"p50": timed.hist.percentile(50) * 1e6, "p99": timed.hist.percentile(99) * 1e6},
        "samples": samples,
        "lost_samples": cont["lost_in_pipeline"],
        "frames": frames,
        "fps": frames / wall if wall else 0.0,
    }
    report["targets"] = {
        "read_p99_us<=20": report["read_us"]["p99"] <= 20.0,
        "torn_reads==0": report["torn_reads"] == 0,
    }
    if args.json:
        print(json.dumps(report))
    else:
        _print(report)
    return 0 if report["torn_reads"] == 0 else 1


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
