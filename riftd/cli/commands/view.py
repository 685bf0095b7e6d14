"""`riftd view`: watch a running daemon in the Rerun viewer, or save what it serves as a recording.

``riftd view`` connects to the daemon's socket (``--socket``, default the user's) and pose channel;
``riftd view --replay [CAPTURE]`` first starts ``riftd replay CAPTURE --serve`` on a private socket
and follows it to its end. With ``--save F.rrd`` the recording goes to a file (headless machines: no
window); without, a Rerun viewer window is spawned. Needs the ``view`` extra (rerun-sdk). What is
logged: riftd/cli/viewer.py and docs/viewer.md.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from riftd.cli.args import Subparsers
from riftd.core.errors import UserError


def add_parser(sub: Subparsers) -> None:
    p = sub.add_parser(
        "view",
        help="show a running daemon (or a replay) in the Rerun viewer, or --save F.rrd",
        description="A client of the socket API and the pose channel that logs the head pose, the "
        "IMU channels, the fusion's bias and flags, frames (rays, timings, latency) and status to "
        "Rerun (pip install 'riftd[view]').",
    )
    p.add_argument(
        "--socket", metavar="PATH", help="the daemon's socket (default $XDG_RUNTIME_DIR/riftd/riftd.sock)"
    )
    p.add_argument("--save", metavar="F.rrd", help="write the recording to F.rrd instead of opening a window")
    p.add_argument(
        "--replay",
        nargs="?",
        const="",
        metavar="CAPTURE",
        help="start `riftd replay CAPTURE --serve` (default: the bundled capture) and view it to its end",
    )
    p.add_argument(
        "--speed", type=float, default=1.0, help="with --replay: its --speed (default 1, real time)"
    )
    p.add_argument(
        "--seconds", type=float, metavar="S", help="stop after S seconds (with --replay: replay S s)"
    )
    p.add_argument(
        "--no-render", action="store_true", help="with --replay: track only (frames carry no rays)"
    )
    p.add_argument(
        "--pose-rate", type=float, default=60.0, metavar="HZ", help="poses per second (default 60)"
    )
    p.add_argument(
        "--images-every", type=float, default=1.0, metavar="S", help="a rendered frame every S s (0: none)"
    )
    p.set_defaults(func=run)


@dataclass(frozen=True)
class ViewArgs:
    socket: str | None
    save: str | None
    replay: str | None
    speed: float
    seconds: float | None
    no_render: bool
    pose_rate: float
    images_every: float

    @classmethod
    def read(cls, ns: argparse.Namespace) -> ViewArgs:
        a = cls(
            ns.socket, ns.save, ns.replay, ns.speed, ns.seconds, ns.no_render, ns.pose_rate, ns.images_every
        )
        if not 0 < a.pose_rate <= 1000:
            raise UserError(f"--pose-rate must be in (0, 1000] Hz, got {a.pose_rate:g}")
        if a.seconds is not None and not a.seconds > 0:
            raise UserError(f"--seconds must be positive, got {a.seconds:g}")
        if a.save is None and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise UserError(
                "no display for the Rerun viewer: use --save F.rrd (open it later with `rerun F.rrd`)"
            )
        return a


def _start_replay(args: ViewArgs, sock: Path) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "riftd", "replay", *([args.replay] if args.replay else [])]
    cmd += ["--serve", "--hold", "--socket", str(sock), "--speed", str(args.speed)]
    if args.seconds is not None:
        cmd += ["--seconds", str(args.seconds)]
    if args.no_render:
        cmd.append("--no-render")
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _connect(sock: Path, child: subprocess.Popen[bytes] | None) -> object:
    """A Client once the daemon serves (a started replay may take a few seconds to)."""
    from riftd.api.client import Client

    deadline = time.monotonic() + 60.0
    while True:
        try:
            return Client(sock, timeout=10.0)
        except (ConnectionError, OSError) as exc:
            if child is None or time.monotonic() > deadline:
                raise UserError(f"cannot reach riftd at {sock}: {exc}") from None
            if child.poll() is not None:
                err = child.stderr.read().decode(errors="replace") if child.stderr else ""
                raise UserError(f"riftd replay exited ({child.returncode}): {err.strip()[-400:]}") from None
            time.sleep(0.1)  # the child is starting: poll its socket


def run(ns: argparse.Namespace) -> int:
    args = ViewArgs.read(ns)
    try:
        from riftd.cli.viewer import open_recording, view
    except ImportError as exc:
        raise UserError(f"riftd view needs the view extra: pip install 'riftd[view]' ({exc})") from None
    tmp = tempfile.TemporaryDirectory(prefix="riftd-view-") if args.replay is not None else None
    sock = Path(tmp.name) / "riftd.sock" if tmp else Path(args.socket) if args.socket else None
    child = _start_replay(args, sock) if tmp and sock else None
    try:
        from riftd.api.client import Client
        from riftd.core import paths

        client = _connect(sock or paths.default_socket(), child)
        assert isinstance(client, Client)
        rec = open_recording(args.save)
        with client:
            counts = view(rec, client, args.pose_rate, args.images_every, None if child else args.seconds)
        rec.flush()
    finally:
        if child is not None:
            child.terminate()
            child.wait(30)
        if tmp is not None:
            tmp.cleanup()
    where = f"saved to {args.save}" if args.save else "sent to the viewer"
    print(
        f"riftd view: {counts.poses} poses, {counts.frames} frames ({counts.dropped_frames} superseded), "
        f"{counts.images} images, {counts.latency} latency matches, {counts.statuses} status, "
        f"{counts.imu_samples} imu samples ({counts.imu_missed} missed of {counts.imu_offered}), "
        f"{counts.fusion} fusion states; {where}"
    )
    return 0
