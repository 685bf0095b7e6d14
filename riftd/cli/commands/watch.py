"""`riftd watch`: a live table of pose, frame rate and ray counts from a running riftd.

On a terminal the table redraws in place; when stdout is not one (a pipe, a log file) a redrawn table would
be unreadable escape codes, so it prints one plain line per second instead.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable

from riftd.core.errors import UserError


def add_parser(sub):
    p = sub.add_parser(
        "watch",
        help="live table of pose, fps and ray counts",
        description="Poll a running riftd over its socket and show pose, fps and rays.",
    )
    p.add_argument("--socket", metavar="PATH", help="socket path (default $XDG_RUNTIME_DIR/riftd/riftd.sock)")
    p.add_argument(
        "--rate", type=float, default=10.0, help="table refreshes per second (default 10; plain lines: 1)"
    )
    p.add_argument("--once", action="store_true", help="print one table and exit")
    p.set_defaults(func=run)


def euler_deg(q: list[float]) -> tuple[float, float, float]:
    """Yaw (about +Y), pitch (about +X), roll (about +Z) in degrees from (w, x, y, z), world +Y up."""
    w, x, y, z = q
    yaw = math.degrees(math.atan2(2 * (w * y + x * z), 1 - 2 * (x * x + y * y)))
    s = max(-1.0, min(1.0, 2 * (w * x - y * z)))
    pitch = math.degrees(math.asin(s))
    roll = math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (x * x + z * z)))
    return yaw, pitch, roll


def _ms(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.2f} ms"  # None: not measurable here (no GPU timer on llvmpipe)


def build_table(status: dict, stats: dict, pose: dict | None):
    from rich.table import Table

    t = Table(title=f"riftd  {status.get('source')}  {status.get('state')}", show_header=False, expand=False)
    t.add_column("what", style="bold")
    t.add_column("value")
    t.add_row(
        "samples",
        f"{status['samples']}  (dropped {status['dropped_samples']}, malformed "
        f"{status['malformed_reports']})",
    )
    t.add_row(
        "frames",
        f"{stats['frames']}  ({stats['fps']:.1f} fps, target {stats['target_fps']}, "
        f"skipped {stats.get('skipped_frames', 0)})",
    )
    if pose:
        yaw, pitch, roll = euler_deg(pose["q"])
        t.add_row(
            "pose", f"yaw {yaw:+7.2f}  pitch {pitch:+7.2f}  roll {roll:+7.2f} deg  (t {pose['t']:.3f} s)"
        )
        w = pose["angular_velocity"]
        t.add_row("angular velocity", "  ".join(f"{math.degrees(v):+8.2f}" for v in w) + " deg/s")
    else:
        t.add_row("pose", "no samples yet")
    f = stats.get("last_frame")
    if f:
        r = f["rays"]
        t.add_row("mode", f"{f['mode']}  chroma {f['chroma']}")
        t.add_row(
            "primary rays",
            f"{r['primary']:,}  (left {r['primary_by_eye'][0]:,}, right {r['primary_by_eye'][1]:,})",
        )
        if r.get("primary_by_tier"):
            t.add_row("by tier", "  ".join(f"{k}: {v:,}" for k, v in r["primary_by_tier"].items()))
        t.add_row("shadow / reflection", f"{r['shadow']:,} / {r['reflection']:,}")
        t.add_row("reconstructed px", f"{f['pixels_reconstructed']:,}")
        t.add_row("gpu / wall", f"{_ms(f['gpu_ms'])} / {_ms(f['wall_ms'])}")
        t.add_row("prediction", f"{f['prediction_s'] * 1e3:.1f} ms")
    t.add_row("rays total", f"{stats['rays_total']:,}")
    if stats.get("governor"):
        t.add_row("governor", format_governor(stats["governor"]))
    if stats.get("latency"):
        from riftd.latency import format_latency

        t.add_row("latency", format_latency(stats["latency"]))
    return t


def plain_line(status: dict, stats: dict, pose: dict | None) -> str:
    """One line of what the table shows (for a stdout that is not a terminal)."""
    parts = [
        f"{status.get('source')} {status.get('state')}",
        f"samples {status['samples']} (dropped {status['dropped_samples']}, malformed "
        f"{status['malformed_reports']})",
        f"frames {stats['frames']} ({stats['fps']:.1f} fps, skipped {stats.get('skipped_frames', 0)})",
    ]
    if pose:
        yaw, pitch, roll = euler_deg(pose["q"])
        parts.append(f"t {pose['t']:.3f} s yaw {yaw:+.2f} pitch {pitch:+.2f} roll {roll:+.2f} deg")
    else:
        parts.append("no pose yet")
    parts.append(f"rays {stats['rays_total']:,}")
    return "  |  ".join(parts)


def watch_lines(poll: Callable[[], tuple], out=None, sleep: Callable[[float], None] = time.sleep) -> int:
    """Print ``plain_line`` once per second until riftd goes away (1) or Ctrl-C (0)."""
    out = out or sys.stdout
    try:
        while True:
            print(plain_line(*poll()), file=out, flush=True)
            sleep(1.0)
    except ConnectionError:
        print("riftd went away", file=out, flush=True)
        return 1
    except KeyboardInterrupt:
        return 0


def format_governor(g: dict) -> str:
    """The frame-time governor's state (stats["governor"]): budget, rung, what it chose, headroom."""
    c = g.get("choice", {})
    parts = [
        f"{k} {c[k]}"
        for k in ("chroma", "min_spacing", "density", "tiers", "fovea_deg")
        if c.get(k) is not None
    ]
    if c.get("scale", 1) > 1:
        parts.append(f"scale {c['scale']} (half-resolution grid)")
    head = g.get("headroom_ms")
    room = "n/a" if head is None else f"{head:+.1f} ms"
    floor = "  AT FLOOR" if g.get("at_floor") else ""
    return f"budget {g['budget_ms']:.1f} ms, rung {g['level']}/{g['levels'] - 1} ({', '.join(parts)}), headroom {room}{floor}"


def _poll(client):
    from riftd.api.client import RpcError

    status = client.call("status")
    stats = client.call("stats")
    try:
        pose = client.call("pose")
    except RpcError:
        pose = None
    return status, stats, pose


def run(args) -> int:
    from rich.console import Console
    from rich.live import Live

    from riftd.api.client import Client

    try:
        client = Client(args.socket)
    except ConnectionError as exc:
        raise UserError(str(exc)) from None
    console = Console()
    with client:
        if args.once:
            console.print(build_table(*_poll(client)))
            return 0
        if not console.is_terminal:
            return watch_lines(lambda: _poll(client))
        period = 1.0 / max(0.5, min(args.rate, 60.0))
        try:
            with Live(
                build_table(*_poll(client)), console=console, refresh_per_second=max(1, int(1 / period))
            ) as live:
                while True:
                    time.sleep(period)
                    live.update(build_table(*_poll(client)))
        except ConnectionError:
            console.print("riftd went away")
            return 1
        except KeyboardInterrupt:
            return 0
