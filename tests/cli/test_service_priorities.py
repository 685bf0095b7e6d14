"""`serve` raises the outputs' threads beside the pipeline's: the frame thread and each output thread
at the companion priority, under the reader (riftd/daemon/priority.py), against a fake kernel that
knows the process's real threads."""

from __future__ import annotations

import os
import threading
from pathlib import Path

import pytest

from riftd.cli.service import serve
from riftd.daemon.config import Config
from riftd.daemon.pipeline import Pipeline
from riftd.daemon.priority import COMPANION_RT_PRIORITY, RT_PRIORITY, ThreadPriorities
from tests.support.daemon import FakeRenderer, FakeSource, fake_tracker
from tests.support.priority_fakes import FakeKernel, calls_for


class ProcessKernel(FakeKernel):
    """Root's answers, for the threads this process really has (/proc/self/task): an unknown TID is
    ESRCH as on Linux."""

    def sched_setscheduler(self, tid: int, policy: int, param: os.sched_param) -> None:
        if tid not in self.threads and Path(f"/proc/self/task/{tid}").exists():
            self.spawn(tid)
        super().sched_setscheduler(tid, policy, param)


class Output:
    """An output with one thread of its own (riftd.outputs.OutputSink's ``thread_ids``)."""

    name = "udp:test"

    def __init__(self) -> None:
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.stop.wait, daemon=True)
        self.thread.start()

    def thread_ids(self) -> list[int]:
        tid = self.thread.native_id
        return [] if tid is None else [tid]


@pytest.mark.realtime
def test_outputs_and_the_frame_thread_ask_under_the_tracking_threads(config: Config) -> None:
    kernel = ProcessKernel(euid=0)
    priorities = ThreadPriorities("auto", calls_for(kernel, None))
    pipeline = Pipeline(
        FakeSource(seconds=0.3, speed=1.0),
        config,
        renderer_factory=FakeRenderer,
        tracker_factory=fake_tracker,
        realtime=True,
    )
    pipeline.use_priorities(priorities)
    out = Output()
    try:
        assert serve(pipeline, serve_socket=False, socket=None, companions=[out]) == 0
    finally:
        out.stop.set()
    [tid] = out.thread_ids()
    assert kernel.threads[tid] == (os.SCHED_FIFO, COMPANION_RT_PRIORITY)
    assert priorities.obtained["output udp:test"].startswith(f"SCHED_FIFO {COMPANION_RT_PRIORITY} ")
    assert priorities.obtained["frames"].startswith(f"SCHED_FIFO {COMPANION_RT_PRIORITY} ")
    assert priorities.obtained["reader"].startswith(f"SCHED_FIFO {RT_PRIORITY} ")
    assert pipeline.priority()["frames"] == priorities.obtained["frames"]
    assert pipeline.priority()["outputs"] == {"udp:test": priorities.obtained["output udp:test"]}
