"""`riftd bench serve`: the socket API under load while replaying with rendering on.

The daemon (replay pipeline + server) runs in this process; the load runs in two other processes
(so client-side work does not share this interpreter's lock): N clients looping `pose` requests back
to back, and M subscribers to the pose topic at a given rate. Reports request latency p50/p99/max,
notifications delivered per second, samples lost in the pipeline (sample-counter continuity from the
source to the tracker), frames, and this process's memory before and after. Writes JSON + Markdown.
"""

from __future__ import annotations

import asyncio
import json
import math
import multiprocessing as mp
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def add_parser(bsub):
    p = bsub.add_parser("serve", help="socket API latency and fan-out under load while replaying")
    p.add_argument("--seconds", type=float, default=10.0, help="load duration (default 10)")
    p.add_argument("--clients", type=int, default=32, help="clients looping pose calls (default 32)")
    p.add_argument("--subscribers", type=int, default=8, help="pose subscribers (default 8)")
    p.add_argument("--rate", type=float, default=1000.0, help="subscription rate in Hz (default 1000)")
    p.add_argument(
        "--pose-hz",
        type=float,
        default=0.0,
        help="each client's pose call rate; 0 = back to back, the next as soon as the answer is in (default)",
    )
    p.add_argument("--no-render", action="store_true", help="replay without the raycaster")
    p.add_argument("--capture", help="capture to replay in a loop (default: the bundled demo)")
    p.add_argument("--out", default="reports/bench-serve", help="report folder (default reports/bench-serve)")
    p.set_defaults(func=run)


# ----------------------------------------------------------------------------- load processes


async def _pose_client(path: str, deadline: float, hz: float, lat: list[float], errors: list[str]) -> None:
    reader, writer = await asyncio.open_unix_connection(path, limit=1 << 20)
    i = 0
    period = 1.0 / hz if hz > 0 else 0.0
    next_t = time.perf_counter()
    try:
        while time.perf_counter() < deadline:
            if period:
                next_t += period
                await asyncio.sleep(max(0.0, next_t - time.perf_counter()))
            i += 1
            t0 = time.perf_counter()
            writer.write(b'{"jsonrpc":"2.0","id":%d,"method":"pose"}\n' % i)
            line = await reader.readline()
            lat.append(time.perf_counter() - t0)
            if not line:
                errors.append("connection closed")
                return
            if b'"error"' in line:
                errors.append(line[:200].decode(errors="replace"))
    finally:
        writer.close()


async def _subscriber(path: str, rate: float, deadline: float, out: dict[str, Any]) -> None:
    reader, writer = await asyncio.open_unix_connection(path, limit=1 << 20)
    writer.write(
        json.dumps(
            {"jsonrpc": "2.0", "id": 1, "method": "subscribe", "params": {"topic": "pose", "rate_hz": rate}}
        ).encode()
        + b"\n"
    )
    first = json.loads(await reader.readline())
    if "error" in first:
        out["error"] = first["error"]
        return
    n, t_first, t_last, last_t = 0, None, None, None
    stale = 0
    while time.perf_counter() < deadline:
        try:
            line = await asyncio.wait_for(reader.readline(), max(0.01, deadline - time.perf_counter()))
        except TimeoutError:
            break
        msg = json.loads(line)
        if msg.get("method") == "pose":
            n += 1
            now = time.perf_counter()
            t_first = t_first or now
            t_last = now
            if last_t is not None and msg["params"]["t"] <= last_t:
                stale += 1
            last_t = msg["params"]["t"]
    writer.write(b'{"jsonrpc":"2.0","id":2,"method":"unsubscribe","params":{"topic":"pose"}}\n')
    while True:
        msg = json.loads(await reader.readline())
        if msg.get("id") == 2:
            out.update(msg.get("result", {}))
            break
    out.update(
        received=n,
        non_increasing=stale,
        seconds=(t_last - t_first) if t_first and t_last and t_last > t_first else 0.0,
    )
    writer.close()


def _load_process(kind: str, path: str, n: int, seconds: float, rate: float, q: Any) -> None:
    """``rate``: the subscription rate for subscribers, the per-client call rate for pose clients."""

    async def main() -> dict[str, Any]:
        deadline = time.perf_counter() + seconds
        if kind == "pose":
            lat: list[float] = []
            errors: list[str] = []
            t0 = time.perf_counter()
            await asyncio.gather(*(_pose_client(path, deadline, rate, lat, errors) for _ in range(n)))
            # Summarised here: shipping every latency back would grow the daemon's memory being measured.
            return {
                "n": len(lat),
                "p50": _percentile(lat, 50),
                "p99": _percentile(lat, 99),
                "max": max(lat) if lat else float("nan"),
                "errors": errors[:10],
                "n_errors": len(errors),
                "seconds": time.perf_counter() - t0,
            }
        outs: list[dict[str, Any]] = [{} for _ in range(n)]
        await asyncio.gather(*(_subscriber(path, rate, deadline, o) for o in outs))
        return {"subscribers": outs}

    q.put((kind, asyncio.run(main())))


# ----------------------------------------------------------------------------- daemon side


def _rss_kib() -> dict[str, int]:
    out = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(("VmRSS:", "VmHWM:")):
            k, v = line.split(":")
            out[k] = int(v.split()[0])
    return out


class _Histogram:
    """Fixed memory (log-spaced bins, 2% wide, 100 ns .. 10 s): recording every request's time in
    the daemon must not grow the memory this benchmark reports."""

    LO, STEP = 1e-7, 1.02

    def __init__(self) -> None:
        self.bins = [0] * (int(math.log(1e8) / math.log(self.STEP)) + 2)
        self.n = 0

    def append(self, seconds: float) -> None:
        k = 0 if seconds <= self.LO else int(math.log(seconds / self.LO) / math.log(self.STEP)) + 1
        self.bins[min(k, len(self.bins) - 1)] += 1
        self.n += 1

    def percentile(self, p: float) -> float:
        """Upper edge of the bin holding the p-th percentile (within 2%), NaN when empty."""
        if not self.n:
            return float("nan")
        want, seen = p / 100 * self.n, 0
        for k, c in enumerate(self.bins):
            seen += c
            if seen >= want and c:
                return self.LO * self.STEP**k
        return float("nan")


def _percentile(xs: list[float], p: float) -> float:
    if not xs:
        return float("nan")
    s = sorted(xs)
    k = min(len(s) - 1, max(0, round(p / 100 * (len(s) - 1))))
    return s[k]


def run(args) -> int:
    from riftd import paths
    from riftd.config import Config
    from riftd.drivers.replay import ReplaySource
    from riftd.errors import UserError
    from riftd.pipeline import Pipeline
    from riftd.server import Server
    from riftd.service import renderer_factory

    if args.clients < 0 or args.subscribers < 0 or args.seconds <= 0 or not 0 < args.rate <= 1000:
        raise UserError("need --clients/--subscribers >= 0, --seconds > 0, 0 < --rate <= 1000")
    config = Config.load(paths.config_file("riftd.toml"))
    render = not args.no_render
    capture = Path(args.capture) if args.capture else paths.bundled_capture()
    source = ReplaySource(capture, speed=1.0, loop=True)
    pipeline = Pipeline(source, config, renderer_factory=renderer_factory(render), realtime=True)
    sockdir = Path(tempfile.mkdtemp(prefix="riftd-bench-"))
    sock = sockdir / "riftd.sock"
    server = Server(pipeline, sock)
    server.handle_times = _Histogram()
    print(
        f"bench serve: replaying {capture.name} in a loop, rendering {'on' if render else 'off'}; "
        f"{args.clients} pose clients + {args.subscribers} subscribers at {args.rate:g} Hz for {args.seconds:g} s",
        file=sys.stderr,
    )
    pipeline.start()
    server.start()
    try:
        t_warm = time.monotonic()
        while pipeline.frames < 2 and time.monotonic() - t_warm < 120:  # shader compile, first frames
            time.sleep(0.05)
        mem_before = _rss_kib()
        load_before = os.getloadavg()[0]  # other work on the machine competes for the same CPUs
        status_before = pipeline.status()
        frames_before = pipeline.frames
        server.handle_times = _Histogram()
        t0 = time.monotonic()
        ctx = mp.get_context("spawn")
        q = ctx.Queue()
        procs = []
        if args.clients:
            procs.append(
                ctx.Process(
                    target=_load_process,
                    args=("pose", str(sock), args.clients, args.seconds, args.pose_hz, q),
                )
            )
        if args.subscribers:
            procs.append(
                ctx.Process(
                    target=_load_process,
                    args=("sub", str(sock), args.subscribers, args.seconds, args.rate, q),
                )
            )
        for p in procs:
            p.start()
        results = {}
        for _ in procs:
            kind, res = q.get(timeout=args.seconds + 120)
            results[kind] = res
            print(f"  {kind} load finished", file=sys.stderr)
        for p in procs:
            p.join(30)
        wall = time.monotonic() - t0
        handled = server.handle_times
        mem_after = _rss_kib()
        status_after = pipeline.status()
        frames = pipeline.frames - frames_before
        cont = pipeline.continuity()
    finally:
        server.stop()
        pipeline.stop()
        pipeline.join(30)
        shutil.rmtree(sockdir, ignore_errors=True)
    cont_final = pipeline.continuity()
    pose = results.get("pose", {"n": 0, "p50": float("nan"), "p99": float("nan"), "max": float("nan")})
    subs = results.get("sub", {}).get("subscribers", [])
    sub_rates = [s["received"] / s["seconds"] for s in subs if s.get("seconds")]
    report = {
        "machine": f"{platform.node()} {platform.machine()}, {mp.cpu_count()} CPUs, Python {platform.python_version()}",
        "load_average_1m_before": load_before,
        "render": render,
        "capture": capture.name,
        "load_seconds": wall,
        "clients": args.clients,
        "subscribers": args.subscribers,
        "rate_hz": args.rate,
        "pose_hz_per_client": args.pose_hz,
        "pose_requests": pose["n"],
        "pose_requests_per_s": pose["n"] / wall if wall else 0.0,
        "pose_latency_ms": {"p50": pose["p50"] * 1e3, "p99": pose["p99"] * 1e3, "max": pose["max"] * 1e3},
        "pose_errors": results.get("pose", {}).get("n_errors", 0),
        "server_handling_ms": {
            "p50": handled.percentile(50) * 1e3,
            "p99": handled.percentile(99) * 1e3,
            "n": handled.n,
        },
        "notifications_per_s_total": sum(sub_rates),
        "notifications_per_s_per_subscriber": (sum(sub_rates) / len(sub_rates)) if sub_rates else 0.0,
        "notifications_dropped": sum(s.get("dropped", 0) for s in subs),
        "notifications_out_of_order": sum(s.get("non_increasing", 0) for s in subs),
        "samples_during_load": status_after["samples"] - status_before["samples"],
        "sample_rate_hz": (status_after["samples"] - status_before["samples"]) / wall if wall else 0.0,
        "samples_lost_in_pipeline": cont_final["lost_in_pipeline"],
        "sample_counter_gaps": cont["sample_gaps"],
        "frames_during_load": frames,
        "fps_during_load": frames / wall if wall else 0.0,
        "frames_skipped_total": pipeline.skipped_frames,
        "rss_kib_before": mem_before.get("VmRSS"),
        "rss_kib_after": mem_after.get("VmRSS"),
        "rss_kib_peak": mem_after.get("VmHWM"),
        "targets": {"pose_p99_ms<=2": None, "lost_samples==0": cont_final["lost_in_pipeline"] == 0},
    }
    report["targets"]["pose_p99_ms<=2"] = bool(pose["n"]) and report["pose_latency_ms"]["p99"] <= 2.0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(report, indent=2))
    md = _markdown(report)
    (out / "report.md").write_text(md)
    print(md)
    print(f"bench serve: wrote {out}/results.json and {out}/report.md", file=sys.stderr)
    return 0 if report["samples_lost_in_pipeline"] == 0 and not report["pose_errors"] else 1


def _pace(hz: float) -> str:
    return f"{hz:g} Hz each" if hz > 0 else "back to back"


def _markdown(r: dict[str, Any]) -> str:
    lat = r["pose_latency_ms"]
    rows = [
        ("machine", f"{r['machine']}; load average {r['load_average_1m_before']:.1f} at the start"),
        ("replay", f"{r['capture']} (loop, real time), rendering {'on' if r['render'] else 'off'}"),
        (
            "load",
            f"{r['clients']} clients looping pose ({_pace(r['pose_hz_per_client'])}), {r['subscribers']} pose "
            f"subscribers at {r['rate_hz']:g} Hz, "
            f"{r['load_seconds']:.1f} s",
        ),
        (
            "pose requests",
            f"{r['pose_requests']:,} ({r['pose_requests_per_s']:,.0f}/s), errors {r['pose_errors']}",
        ),
        (
            "pose latency p50 / p99 / max",
            f"{lat['p50']:.3f} / {lat['p99']:.3f} / {lat['max']:.3f} ms "
            f"(target p99 <= 2 ms: {'met' if r['targets']['pose_p99_ms<=2'] else 'NOT met'})",
        ),
        (
            "server handling p50 / p99",
            f"{r['server_handling_ms']['p50']:.3f} / {r['server_handling_ms']['p99']:.3f} ms "
            "(parse, answer, hand to the socket: the daemon's own share)",
        ),
        (
            "notifications delivered",
            f"{r['notifications_per_s_total']:,.0f}/s in total, "
            f"{r['notifications_per_s_per_subscriber']:,.0f}/s per subscriber; dropped (latest-only) "
            f"{r['notifications_dropped']}, out of order {r['notifications_out_of_order']}",
        ),
        (
            "samples",
            f"{r['samples_during_load']:,} during the load ({r['sample_rate_hz']:,.0f}/s); lost in the pipeline "
            f"{r['samples_lost_in_pipeline']} (target 0: {'met' if r['targets']['lost_samples==0'] else 'NOT met'}), "
            f"counter gaps {r['sample_counter_gaps']}",
        ),
        ("frames", f"{r['frames_during_load']} during the load ({r['fps_during_load']:.2f} fps)"),
        (
            "memory (RSS)",
            f"{r['rss_kib_before'] / 1024:.1f} MiB before, {r['rss_kib_after'] / 1024:.1f} MiB after, "
            f"peak {r['rss_kib_peak'] / 1024:.1f} MiB",
        ),
    ]
    return (
        "# riftd bench serve\n\n| what | measured |\n|---|---|\n"
        + "\n".join(f"| {a} | {b} |" for a, b in rows)
        + "\n"
    )
