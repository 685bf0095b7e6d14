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
daemon's memory. ``--json`` prints one JSON object; results.json and report.md go to ``--out``.
"""

from __future__ import annotations

import asyncio
import json
import multiprocessing as mp
import os
import platform
import re
import resource
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from riftd.cli.bench.hist import Histogram

LAG_HZ = 500  # tracker-lag sampling rate in the daemon


def add_parser(bsub: Any) -> None:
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
    p.set_defaults(func=run)


# ----------------------------------------------------------------------------- the load process


class _Lines(asyncio.Protocol):
    """A connection that hands each complete line to ``line``. Protocols, not streams: a stream's
    ``readline`` under ``wait_for`` costs a task and a timer per message, and at 10,000 messages a
    second that cost would be the load's, on the CPUs the daemon is measured on."""

    def __init__(self) -> None:
        self.transport: asyncio.Transport | None = None
        self.buf = b""
        self.done: asyncio.Future[None] = asyncio.get_running_loop().create_future()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self.start()

    def data_received(self, data: bytes) -> None:
        if not self.buf and data.endswith(b"\n") and data.count(b"\n") == 1:
            self.line(data[:-1])  # the usual read: one whole message
            return
        self.buf += data
        if b"\n" not in self.buf:
            return
        *lines, self.buf = self.buf.split(b"\n")
        for line in lines:
            self.line(line)

    def connection_lost(self, exc: Exception | None) -> None:
        self.finish("connection closed")

    def finish(self, error: str | None = None) -> None:
        if not self.done.done():
            if error is not None:
                self.failed(error)
            self.done.set_result(None)
            if self.transport is not None:
                self.transport.close()

    def start(self) -> None:
        """Connected: send the first request."""

    def line(self, line: bytes) -> None:
        """One reply or notification, without its newline."""

    def failed(self, error: str) -> None:
        """The connection ended before ``finish``: record why."""


class _PoseClient(_Lines):
    """Calls ``pose`` in a loop: back to back, or at ``hz`` from ``phase`` (0..1 of a period) into it.
    Independent programs polling at the same rate are not in step, and clients in lock-step would
    measure a burst of all of them at once."""

    def __init__(self, deadline: float, hz: float, phase: float, hist: Histogram, out: dict[str, Any]):
        super().__init__()
        self.deadline, self.hist, self.out = deadline, hist, out
        self.period = 1.0 / hz if hz > 0 else 0.0
        self.next_t = time.perf_counter() + phase * self.period
        self.i, self.t0 = 0, 0.0
        self.loop = asyncio.get_running_loop()

    def start(self) -> None:
        self._schedule()

    def _schedule(self) -> None:
        if not self.period:
            self._send()
            return
        now = time.perf_counter()
        self.loop.call_later(max(0.0, self.next_t - now), self._send)
        self.next_t += self.period

    def _send(self) -> None:
        if self.done.done() or self.transport is None:
            return
        if time.perf_counter() >= self.deadline:
            self.finish()
            return
        self.i += 1
        self.t0 = time.perf_counter()
        self.transport.write(b'{"jsonrpc":"2.0","id":%d,"method":"pose"}\n' % self.i)

    def line(self, line: bytes) -> None:
        dt = time.perf_counter() - self.t0
        self.hist.append(dt)
        self.out["max"] = max(self.out["max"], dt)
        if b'"error"' in line:
            self.out["errors"].append(line[:200].decode(errors="replace"))
        self._schedule()

    def failed(self, error: str) -> None:
        self.out["errors"].append(error)


#: The server's pose notification (riftd.api.server: the method, then the pose object, ``t`` first).
_POSE_T = re.compile(
    rb'\{"jsonrpc":"2\.0","method":"pose","params":\{"t":(-?[0-9]+(?:\.[0-9]+)?(?:[eE][-+]?[0-9]+)?),'
)


class _Subscriber(_Lines):
    """Subscribes to the pose topic at ``rate``, counts what arrives until ``deadline``, and checks
    that each pose is newer than the one before; then unsubscribes for the server's own counts."""

    def __init__(self, rate: float, deadline: float, out: dict[str, Any]):
        super().__init__()
        self.rate, self.out = rate, out
        self.n, self.stale = 0, 0
        self.t_first: float | None = None
        self.t_last: float | None = None
        self.last_t: float | None = None
        self.unsubscribed = False
        asyncio.get_running_loop().call_later(max(0.0, deadline - time.perf_counter()), self._unsubscribe)

    def start(self) -> None:
        assert self.transport is not None
        req = {
            "jsonrpc": "2.0",
            "id": 1,
            "method": "subscribe",
            "params": {"topic": "pose", "rate_hz": self.rate},
        }
        self.transport.write(json.dumps(req).encode() + b"\n")

    def _unsubscribe(self) -> None:
        if self.done.done() or self.transport is None:
            return
        self.unsubscribed = True
        self.transport.write(b'{"jsonrpc":"2.0","id":2,"method":"unsubscribe","params":{"topic":"pose"}}\n')

    def line(self, line: bytes) -> None:
        m = _POSE_T.match(line)  # a pose notification: its time is all this counts (json.loads is dearer)
        if m is not None:
            self._pose(float(m.group(1)))
            return
        msg = json.loads(line)
        if msg.get("method") == "pose":
            self._pose(msg["params"].get("t"))
        elif msg.get("id") == 1 and "error" in msg:
            self.out["error"] = msg["error"]
            self.finish()
        elif msg.get("id") == 2:
            self.out.update(msg.get("result", {}))
            self.finish()

    def _pose(self, t: float | None) -> None:
        if self.unsubscribed:
            return  # sent before the server had the unsubscribe: not counted in its window
        now = time.perf_counter()
        self.n += 1
        self.t_first = self.t_first or now
        self.t_last = now
        if t is None or (self.last_t is not None and t <= self.last_t):
            self.stale += 1  # not newer than the last (or no time at all)
        else:
            self.last_t = t

    def failed(self, error: str) -> None:
        self.out.setdefault("error", error)

    def finish(self, error: str | None = None) -> None:
        first, last = self.t_first, self.t_last
        self.out.update(
            received=self.n,
            non_increasing=self.stale,
            seconds=(last - first) if first and last and last > first else 0.0,
        )
        super().finish(error)


def _load_process(
    path: str, clients: int, subscribers: int, seconds: float, pose_hz: float, rate: float, q: Any
) -> None:
    """All the load in one process, one event loop: its CPU time is the load's cost."""

    async def main() -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        deadline = time.perf_counter() + seconds
        hist = Histogram()
        pose_out: dict[str, Any] = {"errors": [], "max": 0.0}
        subs: list[dict[str, Any]] = [{"rate_hz": rate} for _ in range(subscribers)]
        conns: list[_Lines] = []
        for k in range(clients):
            _, c = await loop.create_unix_connection(
                lambda k=k: _PoseClient(deadline, pose_hz, k / clients, hist, pose_out), path
            )
            conns.append(c)
        for s in subs:
            _, c = await loop.create_unix_connection(lambda s=s: _Subscriber(rate, deadline, s), path)
            conns.append(c)
        await asyncio.wait_for(asyncio.gather(*(c.done for c in conns)), seconds + 30)
        return {
            "pose_bins": hist.bins,
            "pose_max_s": pose_out["max"],
            "pose_errors": pose_out["errors"][:10],
            "n_errors": len(pose_out["errors"]),
            "subscribers": subs,
        }

    wall0, cpu0 = time.perf_counter(), time.process_time()
    out = asyncio.run(main())
    out["wall_s"] = time.perf_counter() - wall0
    out["cpu_s"] = time.process_time() - cpu0
    q.put(out)


# ----------------------------------------------------------------------------- daemon side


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

    def __init__(self, pipeline: Any, loop: asyncio.AbstractEventLoop):
        self.pipeline = pipeline
        self.loop = loop
        self.hist = Histogram()
        self._stopped = threading.Event()

    def start(self) -> None:
        self.loop.call_soon_threadsafe(self._tick)

    def _tick(self) -> None:
        if self._stopped.is_set():
            return
        last = self.pipeline.accounting.t_host_last
        if last is not None:
            self.hist.append(max(0.0, self.pipeline.source.clock() - last))
        self.loop.call_later(1.0 / LAG_HZ, self._tick)

    def stop(self) -> None:
        self._stopped.set()  # the next tick ends the chain (the loop may already have stopped)


def run(args: Any) -> int:
    from riftd.api.server import Server
    from riftd.cli.service import renderer_factory
    from riftd.core import paths
    from riftd.core.errors import UserError
    from riftd.daemon.config import Config
    from riftd.daemon.pipeline import Pipeline
    from riftd.drivers.dk2.replay import ReplaySource

    if (
        args.clients < 0
        or args.subscribers < 0
        or not args.seconds > 0
        or not 0 < args.rate <= 1000
        or not 0 <= args.pose_hz <= 1e5
    ):
        raise UserError(
            "need --clients/--subscribers >= 0, --seconds > 0, 0 < --rate <= 1000, 0 <= --pose-hz <= 1e5"
        )
    config = Config.load(paths.config_file("riftd.toml"))
    render = not args.no_render
    capture = Path(args.capture) if args.capture else paths.bundled_capture()
    source = ReplaySource(capture, speed=1.0, loop=True)
    pipeline = Pipeline(source, config, renderer_factory=renderer_factory(render), realtime=True)
    poses = _PoseCounter()
    pipeline.add_observer(poses)
    sockdir = Path(tempfile.mkdtemp(prefix="riftd-bench-"))
    sock = sockdir / "riftd.sock"
    server = Server(pipeline, sock)
    print(
        f"bench serve: replaying {capture.name} in a loop, rendering {'on' if render else 'off'}; one load "
        f"process: {args.clients} pose clients + {args.subscribers} subscribers at {args.rate:g} Hz for "
        f"{args.seconds:g} s",
        file=sys.stderr,
    )
    pipeline.start()
    server.start()
    lag = _LagSampler(pipeline, server.loop)
    try:
        t_warm = time.monotonic()
        while render and pipeline.frames < 2 and time.monotonic() - t_warm < 120:  # shader compile
            time.sleep(0.05)
        mem_before = _rss_kib()
        load_before = os.getloadavg()[0]  # other work on the machine competes for the same CPUs
        samples0, frames0, poses0 = pipeline.samples_fed, pipeline.frames, poses.n
        lost0 = pipeline.continuity()["lost_in_pipeline"]
        cpu0 = resource.getrusage(resource.RUSAGE_SELF)
        handled = Histogram()
        server.handle_times = handled  # type: ignore[assignment]  # anything with append(seconds)
        lag.start()
        t0 = time.monotonic()
        ctx = mp.get_context("spawn")
        q: Any = ctx.Queue()
        proc = ctx.Process(
            target=_load_process,
            args=(str(sock), args.clients, args.subscribers, args.seconds, args.pose_hz, args.rate, q),
        )
        proc.start()
        load = q.get(timeout=args.seconds + 120)
        proc.join(30)
        wall = time.monotonic() - t0
        lag.stop()
        cpu1 = resource.getrusage(resource.RUSAGE_SELF)
        mem_after = _rss_kib()
        samples = pipeline.samples_fed - samples0
        frames = pipeline.frames - frames0
        pose_rate = (poses.n - poses0) / wall if wall else 0.0
        governor = pipeline.stats().get("governor")
    finally:
        server.stop()
        pipeline.stop()
        pipeline.join(30)
        shutil.rmtree(sockdir, ignore_errors=True)
    lost = pipeline.continuity()["lost_in_pipeline"] - lost0
    pose_hist = Histogram()
    pose_hist.merge(load["pose_bins"])
    subs = []
    for s in load["subscribers"]:
        got = s.get("received", 0) / s["seconds"] if s.get("seconds") else 0.0
        expected = min(args.rate, pose_rate)  # only new poses are sent
        subs.append(
            {
                "requested_hz": args.rate,
                "delivered_hz": got,
                "new_poses_hz": pose_rate,
                "shortfall_hz": max(0.0, expected - got),
                "dropped": s.get("dropped", 0),
                "out_of_order": s.get("non_increasing", 0),
                "error": s.get("error"),
            }
        )
    report = {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "load_average_1m_before": load_before,
        "rendering": render,
        "capture": capture.name,
        "seconds": load["wall_s"],
        "clients": args.clients,
        "subscribers": args.subscribers,
        "rate_hz": args.rate,
        "pose_hz_per_client": args.pose_hz,
        "pose_requests": pose_hist.n,
        "pose_requests_per_s": pose_hist.n / load["wall_s"] if load["wall_s"] else 0.0,
        "pose_errors": load["n_errors"],
        "pose_ms": {**_ms(pose_hist), "max": load["pose_max_s"] * 1e3},
        "server_ms": _ms(handled),
        "tracker_lag_ms": _ms(lag.hist),
        "lost_samples": lost,
        "samples": samples,
        "sample_rate_hz": samples / wall if wall else 0.0,
        "new_poses_hz": pose_rate,
        "subscriptions": subs,
        "frames": frames,
        "fps": frames / wall if wall else 0.0,
        "governor": governor,
        "load_process_cpu_s": load["cpu_s"],
        "load_process_cpu_share": load["cpu_s"] / load["wall_s"] if load["wall_s"] else 0.0,
        "daemon_cpu_s": (cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime),
        "rss_kib": {
            "before": mem_before.get("VmRSS"),
            "after": mem_after.get("VmRSS"),
            "peak": mem_after.get("VmHWM"),
        },
    }
    report["targets"] = {
        "pose_p99_ms<=2": bool(pose_hist.n) and report["pose_ms"]["p99"] <= 2.0,
        "lost_samples==0": lost == 0,
        "tracker_lag_p99_ms<=2": bool(lag.hist.n) and report["tracker_lag_ms"]["p99"] <= 2.0,
        "subscriptions_at_rate": all(s["shortfall_hz"] <= 0.05 * s["requested_hz"] for s in subs),
    }
    return publish(
        report, _markdown(report), Path(args.out), args.json, ok=lost == 0 and not report["pose_errors"]
    )


def publish(report: dict, md: str, out: Path, as_json: bool, ok: bool = True) -> int:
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


class _PoseCounter:
    """Counts poses published (the most a pose subscriber can be sent)."""

    def __init__(self) -> None:
        self.n = 0

    def on_pose(self, pose: Any) -> None:
        self.n += 1


def _ms(h: Histogram) -> dict[str, float]:
    return {"p50": h.percentile(50) * 1e3, "p99": h.percentile(99) * 1e3}


def _met(ok: bool) -> str:
    return "met" if ok else "NOT met"


def _markdown(r: dict[str, Any]) -> str:
    t = r["targets"]
    pace = f"{r['pose_hz_per_client']:g} Hz each" if r["pose_hz_per_client"] > 0 else "back to back"
    gov = r["governor"] or {}
    subs = r["subscriptions"]
    worst = max(subs, key=lambda s: s["shortfall_hz"]) if subs else {"shortfall_hz": 0.0}
    rows = [
        ("machine", f"{r['machine']}; load average {r['load_average_1m_before']:.1f} at the start"),
        ("replay", f"{r['capture']} (loop, real time), rendering {'on' if r['rendering'] else 'off'}"),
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
            + (f"rung {gov.get('level')}/{gov.get('levels')}, {gov.get('choice')}" if gov else "off"),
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
