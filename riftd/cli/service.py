"""What `riftd run` and `riftd replay` share: building the pipeline from the config, serving it,
signals and a clean stop.

Stop order on SIGINT/SIGTERM: the server stops accepting and closes clients, the pipeline threads
finish (a recording is flushed by closing its writer), then the socket and its lock are removed.
A second signal exits at once (after a best-effort removal of the socket file).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Protocol

from riftd.core.errors import ConfigError, UserError
from riftd.daemon.config import Config
from riftd.daemon.priority import ThreadPriorities

if TYPE_CHECKING:
    from riftd.api.server import Server
    from riftd.daemon.pipeline import Pipeline
    from riftd.daemon.supervisor import SupervisedRenderers

log = logging.getLogger("riftd.service")

DISPLAY_CHOICES = "auto|NAME|none|window"


class ThreadOwner(Protocol):
    """Something that runs threads of its own beside the pipeline's (an output: riftd.outputs.OutputSink)."""

    name: str

    def thread_ids(self) -> list[int]: ...


def add_display_flag(p: argparse.ArgumentParser) -> None:
    """``--display`` for run and replay."""
    p.add_argument(
        "--display",
        default=None,
        metavar=DISPLAY_CHOICES,
        help="present frames: auto = the DK2's monitor if found (default for run), NAME = that monitor, "
        "window = a desktop mirror window, none = headless",
    )


def add_config_flags(p: argparse.ArgumentParser) -> None:
    """Flags shared by run and replay; each maps onto one config key (CLI beats the files)."""
    p.add_argument(
        "--config", metavar="FILE", help="config file instead of $XDG_CONFIG_HOME/riftd/riftd.toml"
    )
    p.add_argument(
        "--socket", metavar="PATH", help="Unix socket path (default $XDG_RUNTIME_DIR/riftd/riftd.sock)"
    )
    p.add_argument(
        "--insecure-socket-dir",
        action="store_true",
        default=None,
        help="serve even if the socket's directory is writable by other users (they could replace the socket)",
    )
    p.add_argument("--fps", metavar="N|max", help="target frame rate (default 75, the DK2 panel's refresh)")
    p.add_argument("--mode", help="sampling mode: full, adaptive, foveated, matched, conventional")
    p.add_argument("--chroma", help="chromatic aberration correction: resample, rgb, off")
    p.add_argument(
        "--temporal",
        help="temporal accumulation (full mode at one ray per pixel; the sampled modes fill their gaps from "
        "the history): accumulate, off (render.temporal)",
    )
    p.add_argument("--scene", help="bundled scene name or scene TOML path")
    p.add_argument("--tracking", metavar="MODE", help="fusion mode: 6d or 9d")


def load_config(args: argparse.Namespace) -> Config:
    fps: int | str | None = args.fps
    if fps is not None and fps != "max":
        try:
            fps = int(fps)
        except ValueError:
            raise UserError(f"--fps: expected a number of Hz or 'max', got {fps!r}") from None
    overrides = {
        "render.fps": fps,
        "render.mode": args.mode,
        "render.chroma": args.chroma,
        "render.temporal": getattr(args, "temporal", None),
        "render.scene": args.scene,
        "tracking.mode": args.tracking,
        "server.socket": args.socket,
        "server.insecure_socket_dir": getattr(args, "insecure_socket_dir", None),
    }
    try:
        return Config.load(args.config, overrides)
    except ConfigError as exc:
        raise UserError(f"configuration refused: {exc}") from None


def socket_path(config: Config) -> Path:
    from riftd.core import paths

    return Path(config["server.socket"]).expanduser() if config["server.socket"] else paths.default_socket()


def renderer_factory(enabled: bool, display: str | None = None) -> SupervisedRenderers | None:
    """The pipeline's renderer factory: the raycaster in its own process, presenting on ``display``,
    under a watchdog that restarts it with backoff. The factory holds this daemon's supervision
    (``Pipeline.shutdown_renderer``, ``status.render_process``)."""
    if not enabled:
        return None
    from riftd.daemon.supervisor import SupervisedRenderers

    return SupervisedRenderers(display)


class StopSignals:
    """First SIGINT/SIGTERM sets ``event``; a second one exits at once."""

    def __init__(self, on_second: Callable[[], None] | None = None):
        self.event = threading.Event()
        self._on_second = on_second
        self.signum: int | None = None
        self._old: dict[int, Callable[[int, FrameType | None], object] | int | None] = {}

    def __enter__(self) -> StopSignals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.event.is_set():
            if self._on_second:
                with contextlib.suppress(Exception):
                    self._on_second()
            os._exit(128 + signum)
        self.signum = signum
        self.event.set()
        print(f"riftd: {signal.Signals(signum).name}: stopping (again to exit at once)", file=sys.stderr)

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


@contextlib.contextmanager
def _sigxcpu(priorities: ThreadPriorities) -> Iterator[None]:
    """While serving, SIGXCPU (a real-time thread used its soft RT budget) demotes the real-time
    threads instead of killing the daemon; the previous handler comes back afterwards."""
    old = signal.getsignal(signal.SIGXCPU) if hasattr(signal, "SIGXCPU") else None
    installed = priorities.install_sigxcpu(log.warning)
    try:
        yield
    finally:
        if installed and old is not None:
            signal.signal(signal.SIGXCPU, old)


def _start_server(server: Server | None, priorities: ThreadPriorities) -> None:
    """Start the socket server (if any) and raise its thread's priority."""
    from riftd.api.unix_socket import ServerError

    if server is None:
        return
    try:
        server.start()
    except ServerError as exc:
        raise UserError(str(exc)) from None
    print(f"riftd: serving on {server.socket_path or 'the systemd socket'}", file=sys.stderr)
    if server.thread_id is not None:
        priorities.raise_thread("server", server.thread_id)


def _raise_companions(priorities: ThreadPriorities, companions: Sequence[ThreadOwner]) -> None:
    """Each output's threads at the companion priority (riftd/daemon/priority.py), named by the output."""
    for owner in companions:
        for k, tid in enumerate(owner.thread_ids()):
            priorities.raise_thread(f"output {owner.name}" + (f" {k}" if k else ""), tid, companion=True)


def serve(
    pipeline: Pipeline,
    *,
    serve_socket: bool,
    socket: Path | None,
    hold: bool = False,
    on_tick: Callable[[], None] | None = None,
    cleanup: Callable[[], None] | None = None,
    notify_systemd: bool = False,
    companions: Sequence[ThreadOwner] = (),
) -> int:
    """Start the pipeline (and the server), wait for its end or a signal, stop everything cleanly.

    ``hold`` keeps serving after the pipeline finished (an ended replay) until a signal. ``companions``
    (the outputs): their threads ask for priority under the tracking threads, as the frame thread does.
    Returns the exit code: 0 after a stop by signal or a clean end, 1 if the pipeline ended on an error.
    """
    from riftd.api import shm
    from riftd.api.server import Server
    from riftd.api.unix_socket import sd_notify, systemd_listen_socket
    from riftd.core import paths
    from riftd.core.sensor import SensorError

    log.info(
        "effective configuration",
        extra={
            "fields": {"sources": " < ".join(pipeline.config.sources), "config": pipeline.config.as_dict()}
        },
    )
    server = None
    listen = systemd_listen_socket() if serve_socket else None
    if serve_socket:
        channel = shm.attach(pipeline, socket or paths.default_socket())  # the pose channel beside the socket
        server = Server(pipeline, None if listen else socket, listen_sock=listen, pose_channel=channel)

    def remove_socket() -> None:
        if socket and not listen:
            socket.unlink(missing_ok=True)

    priorities = pipeline.priorities
    if priorities is None:
        priorities = ThreadPriorities(pipeline.config["server.thread_priority"])
        pipeline.use_priorities(priorities)
    with StopSignals(on_second=remove_socket) as stop, _sigxcpu(priorities):
        try:
            pipeline.start()
        except SensorError as exc:
            raise UserError(str(exc)) from None
        try:
            _start_server(server, priorities)
            if pipeline.realtime:
                _raise_companions(priorities, companions)
            if notify_systemd:
                sd_notify("READY=1\nSTATUS=tracking")
            while not stop.event.is_set():
                if pipeline.finished and not hold:
                    break
                if on_tick:
                    on_tick()
                stop.event.wait(0.1)
        finally:
            if notify_systemd:
                sd_notify("STOPPING=1")
            t0 = time.monotonic()
            if server is not None:
                server.stop()
            pipeline.shutdown_renderer()  # no frame may wait on a stopped or hung render process now
            pipeline.stop()
            pipeline.join(10)
            priorities.close()
            if cleanup:
                cleanup()
            log.info("stopped", extra={"fields": {"seconds": round(time.monotonic() - t0, 3)}})
    if stop.signum is not None:  # asked to stop: a clean stop, whatever state the headset was in
        log.info("stopped by signal", extra={"fields": {"signal": signal.Signals(stop.signum).name}})
        return 0
    return 1 if pipeline.error else 0


def neck_position(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """The centre eye's displacement (m, world frame) from its place when looking straight ahead, by the
    tracker's neck model (``riftd.tracking.NeckModel``, LibOVR's defaults): for ``--output vrpn?neck=1``."""
    import numpy as np

    from riftd.tracking import NeckModel

    neck = NeckModel()
    left, right = neck.eye_positions(np.asarray(q, dtype=np.float64))
    rest_l, rest_r = neck.eye_positions(np.array([1.0, 0.0, 0.0, 0.0]))
    d = 0.5 * (left + right - rest_l - rest_r)
    return float(d[0]), float(d[1]), float(d[2])


def summary(pipeline: Pipeline) -> str:
    st, stats, cont = pipeline.status(), pipeline.stats(), pipeline.continuity()
    return (
        f"samples {st['samples']} (dropped by the device link {st['dropped_samples']}, malformed reports "
        f"{st['malformed_reports']}, lost in the pipeline {cont['lost_in_pipeline']}), frames {stats['frames']} "
        f"(skipped {stats['skipped_frames']}), rays {stats['rays_total']}, {stats['fps']:.1f} fps wall"
    )
