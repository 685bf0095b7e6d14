"""`riftd watch`: a live table of pose, frame rate and ray counts from a running riftd.

On a terminal the table redraws in place; when stdout is not one (a pipe, a log file) a redrawn table would
be unreadable escape codes, so it prints one plain line per second instead.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import IO, TYPE_CHECKING

from riftd.cli.args import Subparsers
from riftd.cli.replies import Frame, Governor, Pose, Status
from riftd.cli.replies import Stats as StatsReply
from riftd.core.errors import UserError
from riftd.daemon.traced import describe

if TYPE_CHECKING:
    from rich.table import Table

    from riftd.api.client import Client


def add_parser(sub: Subparsers) -> None:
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


def euler_deg(q: Sequence[float]) -> tuple[float, float, float]:
    """Yaw (about +Y), pitch (about +X), roll (about +Z) in degrees from (w, x, y, z), world +Y up."""
    w, x, y, z = q
    yaw = math.degrees(math.atan2(2 * (w * y + x * z), 1 - 2 * (x * x + y * y)))
    s = max(-1.0, min(1.0, 2 * (w * x - y * z)))
    pitch = math.degrees(math.asin(s))
    roll = math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (x * x + z * z)))
    return yaw, pitch, roll


def _ms(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.2f} ms"  # None: not measurable here (no GPU timer on llvmpipe)


@dataclass(frozen=True)
class Reading:
    """One poll of riftd: its ``status``, ``stats`` and ``pose`` replies (None: no pose yet), checked."""

    status: Status
    stats: StatsReply
    pose: Pose | None

    @classmethod
    def parse(cls, status: object, stats: object, pose: object | None) -> Reading:
        return cls(Status.parse(status), StatsReply.parse(stats), None if pose is None else Pose.parse(pose))


def _frame_rows(t: Table, f: Frame) -> None:
    r = f.rays
    g = f.governor
    if g is not None and g.level > 0:  # stepped down: what was traced differs from what was asked
        t.add_row("mode", f"{f.mode}  chroma {f.chroma} asked; traced {describe(g.choice, g.level)}")
    else:
        t.add_row("mode", f"{f.mode}  chroma {f.chroma}")
    if f.temporal is not None:
        t.add_row("temporal", f.temporal.describe())
    t.add_row(
        "primary rays",
        f"{r.primary:,}  (left {r.primary_by_eye[0]:,}, right {r.primary_by_eye[1]:,})",
    )
    if r.primary_by_tier:
        t.add_row("by tier", "  ".join(f"{k}: {v:,}" for k, v in r.primary_by_tier.items()))
    t.add_row("shadow / reflection", f"{r.shadow:,} / {r.reflection:,}")
    t.add_row("reconstructed px", f"{f.pixels_reconstructed:,}")
    t.add_row("gpu / wall", f"{_ms(f.gpu_ms)} / {_ms(f.wall_ms)}")
    t.add_row("prediction", f"{f.prediction_s * 1e3:.1f} ms")


def build_table(reading: Reading) -> Table:
    from rich.table import Table

    status, stats, pose = reading.status, reading.stats, reading.pose
    t = Table(title=f"riftd  {status.source}  {status.state}", show_header=False, expand=False)
    t.add_column("what", style="bold")
    t.add_column("value")
    t.add_row(
        "samples",
        f"{status.samples}  (dropped {status.dropped_samples}, malformed {status.malformed_reports})",
    )
    t.add_row(
        "frames",
        f"{stats.frames}  ({stats.fps:.1f} fps, target {stats.target_fps}, skipped {stats.skipped_frames})",
    )
    if pose:
        yaw, pitch, roll = euler_deg(pose.q)
        t.add_row("pose", f"yaw {yaw:+7.2f}  pitch {pitch:+7.2f}  roll {roll:+7.2f} deg  (t {pose.t:.3f} s)")
        t.add_row(
            "angular velocity",
            "  ".join(f"{math.degrees(v):+8.2f}" for v in pose.angular_velocity) + " deg/s",
        )
    else:
        t.add_row("pose", "no samples yet")
    if stats.last_frame:
        _frame_rows(t, stats.last_frame)
    t.add_row("rays total", f"{stats.rays_total:,}")
    if stats.governor:
        t.add_row("governor", format_governor(stats.governor))
    if stats.latency:
        from riftd.latency import format_latency

        t.add_row("latency", format_latency(stats.latency))
    return t


def plain_line(reading: Reading) -> str:
    """One line of what the table shows (for a stdout that is not a terminal)."""
    status, stats, pose = reading.status, reading.stats, reading.pose
    parts = [
        f"{status.source} {status.state}",
        f"samples {status.samples} (dropped {status.dropped_samples}, malformed {status.malformed_reports})",
        f"frames {stats.frames} ({stats.fps:.1f} fps, skipped {stats.skipped_frames})",
    ]
    if pose:
        yaw, pitch, roll = euler_deg(pose.q)
        parts.append(f"t {pose.t:.3f} s yaw {yaw:+.2f} pitch {pitch:+.2f} roll {roll:+.2f} deg")
    else:
        parts.append("no pose yet")
    parts.append(f"rays {stats.rays_total:,}")
    return "  |  ".join(parts)


def watch_lines(
    poll: Callable[[], Reading], out: IO[str] | None = None, sleep: Callable[[float], None] = time.sleep
) -> int:
    """Print ``plain_line`` once per second until riftd goes away (1) or Ctrl-C (0)."""
    stream = out or sys.stdout
    try:
        while True:
            print(plain_line(poll()), file=stream, flush=True)
            sleep(1.0)
    except ConnectionError:
        print("riftd went away", file=stream, flush=True)
        return 1
    except KeyboardInterrupt:
        return 0


def format_governor(g: Governor) -> str:
    """The frame-time governor's state (stats["governor"]): budget, rung, what it chose, headroom."""
    head = g.headroom_ms
    room = "n/a" if head is None else f"{head:+.1f} ms"
    floor = "  AT FLOOR" if g.at_floor else ""
    return (
        f"budget {g.budget_ms:.1f} ms, rung {g.level}/{g.levels - 1} (traced: {describe(g.choice)}), "
        f"headroom {room}{floor}"
    )


def poll(client: Client) -> Reading:
    """``status``, ``stats`` and ``pose`` (None while riftd has none to serve), checked."""
    from riftd.api.client import RpcError

    status: object = client.call("status")
    stats: object = client.call("stats")
    try:
        pose: object | None = client.call("pose")
    except RpcError:
        pose = None
    return Reading.parse(status, stats, pose)


def run(ns: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.live import Live

    from riftd.api.client import Client

    socket: str | None = ns.socket
    rate: float = ns.rate
    once: bool = ns.once
    try:
        client = Client(socket)
    except ConnectionError as exc:
        raise UserError(str(exc)) from None
    console = Console()
    with client:
        if once:
            console.print(build_table(poll(client)))
            return 0
        if not console.is_terminal:
            return watch_lines(lambda: poll(client))
        period = 1.0 / max(0.5, min(rate, 60.0))
        try:
            with Live(
                build_table(poll(client)), console=console, refresh_per_second=max(1, int(1 / period))
            ) as live:
                while True:
                    time.sleep(period)
                    live.update(build_table(poll(client)))
        except ConnectionError:
            console.print("riftd went away")
            return 1
        except KeyboardInterrupt:
            return 0
