"""A requested stop is a clean exit: no traceback or error line when the daemon stops while the renderer
starts or renders; snapshot before the first frame answers at once; a dead render process is named by
how it ended. Waits are for events, each with a hang guard."""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import threading
from pathlib import Path

import pytest

from riftd.core.contracts import FrameRecord
from riftd.daemon.config import Config
from riftd.daemon.pipeline import Pipeline
from riftd.daemon.render_process import RenderProcess, RenderStopped, describe_exit
from riftd.daemon.supervisor import SupervisedRenderer, SupervisedRenderers
from tests.support.daemon import FakeRenderer, Fakes, FedSource, StandInProcess, StandInStarts, fake_tracker

HANG_GUARD_S = 30.0


class StartsUntilStopped:
    """A render process start that waits for its ready message until the daemon stops, as
    ``RenderProcess.__init__`` does (``_call_reply``): then RenderStopped("shutting down")."""

    def __init__(self) -> None:
        self.waiting = threading.Event()

    def __call__(self, config: Config, display: str | None, stopping: threading.Event) -> StandInProcess:
        self.waiting.set()
        assert stopping.wait(HANG_GUARD_S), "the daemon never stopped"
        raise RenderStopped("shutting down")


def _errors(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [
        f"{r.name}: {r.getMessage()}" for r in caplog.records if r.levelno >= logging.WARNING or r.exc_info
    ]


def test_a_stop_while_the_renderer_starts_is_clean(
    fakes: Fakes, config: Config, caplog: pytest.LogCaptureFixture
) -> None:
    starts = StartsUntilStopped()
    src = FedSource(seconds=1.0)
    p = Pipeline(
        src, config, renderer_factory=SupervisedRenderers(start=starts), tracker_factory=fake_tracker
    )
    caplog.set_level(logging.INFO)
    p.start()
    try:
        assert starts.waiting.wait(HANG_GUARD_S)
        # the service's stop order: no wait on a render process, then the threads
        p.shutdown_renderer()
        p.stop()
        assert p.join(HANG_GUARD_S)
    finally:
        src.end()
    assert p.error is None and _errors(caplog) == []


def test_a_stop_after_frames_keeps_no_last_image_and_logs_nothing(
    fakes: Fakes, config: Config, caplog: pytest.LogCaptureFixture
) -> None:
    """The frame loop's read-back of the last frame meets a supervisor that is stopping."""
    starts = StandInStarts()
    framed = threading.Event()

    class Watch:
        def on_frame(self, record: FrameRecord) -> None:
            framed.set()

    src = FedSource(seconds=1.0)
    p = Pipeline(
        src,
        config,
        renderer_factory=SupervisedRenderers(start=starts),
        tracker_factory=fake_tracker,
        observers=[Watch()],
    )
    caplog.set_level(logging.INFO)
    p.start()
    try:
        for _ in range(10):
            src.deliver(40)
        assert framed.wait(HANG_GUARD_S), "no frame"
        p.shutdown_renderer()
        starts.procs[0].broken = True  # the next reply fails, as a render process told to go
        p.stop()
        assert p.join(HANG_GUARD_S)
    finally:
        src.end()
    assert p.error is None and _errors(caplog) == []


def test_read_image_while_stopping_is_a_requested_stop_not_an_error(config: Config) -> None:
    stopping = threading.Event()
    sup = SupervisedRenderer(config, start=StandInStarts(), stopping=stopping)
    sup.read_image()  # running: answers
    stopping.set()
    sup._fault(RenderStopped("shutting down"))  # what a reply interrupted by the stop does
    with pytest.raises(RenderStopped):
        sup.read_image()
    assert sup.health["state"] == "stopped"


def test_snapshot_before_the_first_frame_is_answered_at_once(fakes: Fakes, config: Config) -> None:
    gate = threading.Event()

    def slow(cfg: Config) -> FakeRenderer:
        assert gate.wait(HANG_GUARD_S)
        return fakes["renderer"](cfg)

    src = FedSource(seconds=1.0)
    p = Pipeline(src, config, renderer_factory=slow, tracker_factory=fake_tracker)
    p.start()
    try:
        fut = p.request_snapshot(Path("/nonexistent/x.png"))
        assert fut.done(), "a snapshot before any frame must not wait for the frame thread"
        with pytest.raises(RuntimeError, match="no frame has been rendered yet"):
            fut.result(0)
    finally:
        gate.set()
        src.end()
        p.stop()
        assert p.join(HANG_GUARD_S)


def _sleep_forever() -> None:
    threading.Event().wait()


def test_a_killed_render_process_is_named_by_its_signal() -> None:
    """The pipe ends before the kernel has reaped the child: the exit status is waited for, so the
    reason reads "killed by SIGKILL", never "exit code None"."""
    assert describe_exit(-9) == "killed by SIGKILL" and describe_exit(3) == "exit code 3"
    assert describe_exit(None) == "exit status not known"
    child = mp.get_context("spawn").Process(target=_sleep_forever, daemon=True)
    child.start()
    proc = RenderProcess.__new__(RenderProcess)  # only its process handle: no GL, no pipe
    proc._proc = child
    assert child.pid is not None
    os.kill(child.pid, signal.SIGKILL)
    assert proc._died() == "the render process died (killed by SIGKILL)"
