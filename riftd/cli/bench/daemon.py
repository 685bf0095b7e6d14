"""The daemon the load benchmarks measure (``bench serve``, ``shm``, ``chaos``), built one way: the bundled
config, a capture replayed in a loop in real time, the raycaster in its own process unless rendering is
off, and the socket server on a socket in a private folder."""

from __future__ import annotations

import contextlib
import shutil
import tempfile
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from riftd.api.server import Server
    from riftd.core.contracts import PipelineObserver
    from riftd.daemon.pipeline import Pipeline

#: How long the first frames may take: the render process's start (process, context, shader compiles).
WARM_UP_S = 120.0


@dataclass(frozen=True)
class BenchDaemon:
    """A running pipeline (and its server), and the private folder its socket and files live in."""

    pipeline: Pipeline
    server: Server | None
    workdir: Path

    @property
    def socket(self) -> Path:
        return self.workdir / "riftd.sock"


def wait_for_frames(pipeline: Pipeline, n: int, timeout_s: float = WARM_UP_S) -> None:
    """Until the pipeline has rendered ``n`` frames (the renderer is warm), at most ``timeout_s``."""
    t0 = time.monotonic()
    while pipeline.frames < n and time.monotonic() - t0 < timeout_s:
        time.sleep(0.05)


@contextlib.contextmanager
def bench_daemon(
    *,
    render: bool,
    capture: Path | None = None,
    serve: bool = True,
    snapshots: bool = False,
    observers: Iterable[PipelineObserver] = (),
    warm_frames: int = 2,
    prefix: str = "riftd-bench-",
) -> Iterator[BenchDaemon]:
    """Start the daemon, wait until ``warm_frames`` frames are rendered (when rendering), and stop it
    all on the way out (server, pipeline, render process), the private folder removed.

    ``capture``: the capture replayed (default the bundled demo); ``serve``: start the socket server;
    ``snapshots``: the server writes ``snapshot`` PNGs into the folder's ``snaps``; ``observers``: added
    to the pipeline before it starts."""
    from riftd.api.server import Server
    from riftd.cli.service import renderer_factory
    from riftd.core import paths
    from riftd.daemon.config import Config
    from riftd.daemon.pipeline import Pipeline
    from riftd.daemon.priority import ThreadPriorities
    from riftd.drivers.dk2.replay import ReplaySource

    config = Config.load(paths.config_file("riftd.toml"))
    source = ReplaySource(capture or paths.bundled_capture(), speed=1.0, loop=True)
    priorities = ThreadPriorities(config["server.thread_priority"])  # as `riftd run` asks
    pipeline = Pipeline(
        source, config, renderer_factory=renderer_factory(render), realtime=True, priorities=priorities
    )
    for observer in observers:
        pipeline.add_observer(observer)
    workdir = Path(tempfile.mkdtemp(prefix=prefix))  # mode 0700: nobody else reaches the socket
    server = None
    if serve:
        snaps = workdir / "snaps" if snapshots else None
        server = Server(pipeline, workdir / "riftd.sock", snapshot_dir=snaps)
    pipeline.start()
    try:
        if server is not None:
            server.start()
            if server.thread_id is not None:
                priorities.raise_thread("server", server.thread_id)
        if render:
            wait_for_frames(pipeline, warm_frames)
        yield BenchDaemon(pipeline, server, workdir)
    finally:
        if server is not None:
            server.stop()
        pipeline.stop()
        pipeline.join(30)
        priorities.close()
        shutil.rmtree(workdir, ignore_errors=True)
