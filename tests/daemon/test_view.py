"""The view the API reads: state while the renderer starts, the status object (the render process's
health, the recording), config reads and requests. Waits are for events, each with a hang guard."""

from __future__ import annotations

import threading
from collections.abc import Callable

import pytest

from riftd.core.contracts import FrameRecord, PipelineView, PoseSnapshot
from riftd.core.errors import ConfigError
from riftd.core.sensor import SourceCapabilities
from riftd.daemon.config import Config
from riftd.daemon.pipeline import Pipeline
from riftd.daemon.supervisor import SupervisedRenderers
from riftd.daemon.view import STARTING
from tests.support.daemon import FakeRenderer, Fakes, FedSource, RecordingSource, StandInStarts, fake_tracker

HANG_GUARD_S = 30.0


class Events:
    """Observer: an event per thing the test waits for."""

    def __init__(self) -> None:
        self.posed = threading.Event()
        self.framed = threading.Event()

    def on_pose(self, pose: PoseSnapshot) -> None:
        self.posed.set()

    def on_frame(self, record: FrameRecord) -> None:
        self.framed.set()


class LiveFedSource(FedSource):
    """The fed capture behind a live source's capabilities (no virtual clock): as a headset is read."""

    capabilities = SourceCapabilities(virtual_clock=False, finite=True)


def _slow_start(fakes: Fakes, gate: threading.Event) -> Callable[[Config], FakeRenderer]:
    def slow_renderer(cfg: Config) -> FakeRenderer:  # its start (GL context, shaders) lasts until the gate
        assert gate.wait(HANG_GUARD_S), "test never released the renderer"
        return fakes["renderer"](cfg)

    return slow_renderer


def test_live_status_says_starting_while_the_renderer_starts_and_samples_flow_meanwhile(
    fakes: Fakes, config: Config
) -> None:
    gate = threading.Event()
    src = LiveFedSource(seconds=1.0)
    events = Events()
    p = Pipeline(
        src,
        config,
        renderer_factory=_slow_start(fakes, gate),
        tracker_factory=fake_tracker,
        realtime=True,
        observers=[events],
    )
    p.start()
    try:
        for _ in range(5):
            src.deliver(40)
        assert events.posed.wait(HANG_GUARD_S), "no pose while the renderer starts"
        st = p.status()
        assert st["state"] == STARTING and "served meanwhile" in str(st["state_reason"])
        assert st["samples"] == p.samples_fed > 0
        assert p.pose(None) is not None and p.frames == 0
        gate.set()
        assert events.framed.wait(HANG_GUARD_S), "no frame after the renderer started"
        st = p.status()
        assert st["state"] == "connected" and st["state_reason"] is None
    finally:
        gate.set()
        src.end()
        p.stop()
        assert p.join(10)


def test_a_replay_that_renders_starts_its_clock_once_the_renderer_is_ready(
    fakes: Fakes, config: Config
) -> None:
    """Its slots are rendered, not skipped while the renderer starts: nothing is read before ready."""
    gate = threading.Event()
    src = FedSource(seconds=1.0)
    events = Events()
    p = Pipeline(
        src,
        config,
        renderer_factory=_slow_start(fakes, gate),
        tracker_factory=fake_tracker,
        realtime=True,
        observers=[events],
    )
    p.start()
    try:
        for _ in range(5):
            src.deliver(40)
        st = p.status()
        assert st["state"] == STARTING and "clock starts when it is ready" in str(st["state_reason"])
        assert not events.posed.is_set() and p.samples_read == 0  # nothing read: the clock has not started
        gate.set()
        assert events.framed.wait(HANG_GUARD_S), "no frame after the renderer started"
        assert p.samples_read > 0
    finally:
        gate.set()
        src.end()
        p.stop()
        assert p.join(10)


def test_status_names_the_render_processs_health(fakes: Fakes, config: Config) -> None:
    starts = StandInStarts()
    factory = SupervisedRenderers(start=starts)
    seen: list[object] = []

    class Watch:
        def on_frame(self, record: FrameRecord) -> None:
            if not seen:
                seen.append(p.status()["render_process"])

    p = Pipeline(
        fakes["source"](seconds=0.5),
        config,
        renderer_factory=factory,
        tracker_factory=fake_tracker,
        realtime=False,
        observers=[Watch()],
    )
    assert p.status()["render_process"] is None  # no supervised renderer built yet
    p.start()
    assert p.wait(60) and p.join(10)
    assert seen == [{"state": "running", "pid": 1001, "restarts": 0, "reason": None}]
    assert p.frames > 0 and starts.procs[0].rendered == p.frames
    after = p.status()["render_process"]
    assert isinstance(after, dict) and after["state"] == "closed" and after["pid"] is None
    assert starts.procs[0].closed


def test_status_without_a_supervised_renderer_and_with_a_recording(fakes: Fakes, config: Config) -> None:
    plain = Pipeline(fakes["source"](seconds=0.1), config, renderer_factory=fakes["renderer"])
    st = plain.status()
    assert st["render_process"] is None and "recording" not in st  # a capture records nothing
    assert "pose_channel" not in st  # the API composes the pose channel's part

    st = Pipeline(RecordingSource(seconds=0.1), config).status()
    recording = st["recording"]
    assert isinstance(recording, dict) and recording["written"] == 3


def test_config_reads_and_requests(fakes: Fakes, config: Config) -> None:
    p = Pipeline(fakes["source"](seconds=0.1), config, tracker_factory=fake_tracker)
    view: PipelineView = p  # what the API is given
    assert view.config_get("render.fps") == 75
    section = view.config_get("render")
    assert isinstance(section, dict) and section["fps"] == 75
    everything = view.config_get()
    assert isinstance(everything, dict) and set(everything) >= {"render", "tracking", "server"}
    with pytest.raises(ConfigError, match="unknown key"):
        view.config_get("render.nope")
    assert p.set_config({"render.fps": 30}) == {"render": {"fps": 30}}
    assert view.config_get("render.fps") == 30
    with pytest.raises(RuntimeError, match="tracker not started"):
        view.recenter()
    assert view.pose() is None and view.pose_snapshot is None and view.last_frame() is None
    assert view.recent_frames(5) == [] and view.state() == "disconnected"
