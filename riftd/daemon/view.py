"""The pipeline as the API and the command line see it: reads from the shared state, and the few
requests a client may make (a config change, a recenter, a snapshot).

:class:`View` implements :class:`riftd.core.contracts.PipelineView`. Every member may be called from
any thread and returns at once: reads come from snapshots the pipeline's threads swap in whole.
"""

from __future__ import annotations

import concurrent.futures
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

from riftd.core.contracts import (
    ConfigChange,
    FrameRecord,
    GovernorReport,
    JsonObject,
    PipelineObserver,
    PoseSnapshot,
    pose_json,
)
from riftd.core.sensor import LinkState, SensorSource
from riftd.daemon.accounting import SampleAccounting
from riftd.daemon.config import Config
from riftd.daemon.frames import FrameStage, RendererFactory
from riftd.daemon.state import PipelineState
from riftd.daemon.supervisor import RenderSupervision
from riftd.daemon.traced import describe

#: The pipeline's state while the source is connected but the renderer is still starting.
STARTING = "starting"


@runtime_checkable
class ChecksScenes(Protocol):
    """A renderer factory that can tell whether a scene loads (before ``config.set`` accepts it)."""

    def check_scene(self, name: str, config: Config) -> None: ...


@runtime_checkable
class Supervises(Protocol):
    """A renderer factory whose renderers are supervised render processes."""

    @property
    def supervision(self) -> RenderSupervision: ...


def _recording_status(source: SensorSource) -> tuple[bool, JsonObject | None]:
    """(whether the source records, its recorder's report): a live link's ``recording_status()``,
    looked up by name on any source."""
    report = getattr(source, "recording_status", None)
    if not callable(report):
        return False, None
    value = report()
    return True, value if isinstance(value, dict) else None


class View:
    """Reads and requests over one pipeline's shared state (see the module docstring)."""

    def __init__(
        self, state: PipelineState, renderer_factory: RendererFactory | None, stages: Sequence[FrameStage]
    ):
        self._state = state
        self._renderer_factory = renderer_factory
        self._stages = stages

    # ---- what the pipeline is made of, and its counters

    @property
    def source(self) -> SensorSource:
        return self._state.source

    @property
    def config(self) -> Config:
        """The live settings (``config.get``); frames use snapshots of them."""
        return self._state.config

    @property
    def accounting(self) -> SampleAccounting:
        return self._state.accounting

    @property
    def realtime(self) -> bool:
        return self._state.realtime

    @property
    def error(self) -> str | None:
        """Why there is no data (no headset), or why the run failed; None otherwise."""
        return self._state.error

    @property
    def started_wall(self) -> float | None:
        return self._state.started_wall

    @property
    def reader_priority(self) -> str | None:
        """What the reader thread's priority request got (riftd/daemon/priority.py)."""
        return self._state.reader_priority

    @property
    def host_clock_jumps(self) -> int:
        """Host-time discontinuities seen while latching slots."""
        return self._state.host_clock_jumps

    @property
    def frames(self) -> int:
        """Frames made."""
        return self._state.frames.count

    @property
    def rays_total(self) -> int:
        return self._state.frames.rays_total

    @property
    def skipped_frames(self) -> int:
        """Slots never rendered: passed over catching up, dropped from a full queue, or missed live."""
        latches = self._state.latches
        return latches.skipped + latches.dropped + self._state.frames.live_skipped

    @property
    def samples_read(self) -> int:
        return self._state.accounting.read

    @property
    def samples_fed(self) -> int:
        return self._state.accounting.fed

    @property
    def sample_gaps(self) -> int:
        return self._state.accounting.source_gaps.gaps

    @property
    def gap_samples(self) -> int:
        return self._state.accounting.source_gaps.missing

    def continuity(self) -> dict[str, int]:
        """Sample accounting (:class:`riftd.daemon.accounting.SampleAccounting`)."""
        return self._state.accounting.continuity(reader_done=self._state.latches.closed)

    # ---- poses

    @property
    def latest_pose(self) -> PoseSnapshot | None:
        """The newest pose (lock-free: swapped whole after each batch)."""
        pose = self._state.pose
        return None if pose is None else pose[0]

    @property
    def pose_snapshot(self) -> JsonObject | None:
        """The newest pose as the socket API shows it; the same dict object until the next pose."""
        pose = self._state.pose
        return None if pose is None else pose[1]

    def pose(self, at: float | None = None) -> JsonObject | None:
        """Latest pose (lock-free snapshot), or the pose at device time ``at`` (history or prediction)."""
        if at is None:
            return self.pose_snapshot
        tracker = self._state.tracker
        if self._state.pose is None or tracker is None:
            return None
        p = tracker.pose_at(float(at))
        return pose_json(p.t, p.q, p.angular_velocity, p.predicted)

    # ---- state and status

    def state(self) -> str:
        """The source's link state, ``ended`` once a finite source is done, and ``starting`` while the
        source is connected but the renderer is still starting (samples and poses already flow in real
        time; ``state_reason`` in ``status`` says so)."""
        s = self._state
        if s.done.is_set() and s.source.capabilities.finite:
            return LinkState.ENDED.value
        value = s.source.state.value
        if value == LinkState.CONNECTED.value and self._renderer_starting():
            return STARTING
        return value

    def _renderer_starting(self) -> bool:
        s = self._state
        return (
            s.started_wall is not None
            and self._renderer_factory is not None
            and not s.renderer_ready.is_set()
            and not s.done.is_set()
        )

    def state_reason(self) -> str | None:
        """Why the state is what it is, where that is not obvious (``starting``), else None."""
        if self.state() != STARTING:
            return None
        s = self._state
        if s.source.capabilities.virtual_clock:
            flowing = "the replay's clock starts when it is ready"
        else:
            flowing = "samples and poses are served meanwhile"
        return f"the renderer is starting (GL context, shaders); {flowing}"

    def render_process(self) -> JsonObject | None:
        """The render process's health (None without a supervised renderer)."""
        factory: object = self._renderer_factory
        health = factory.supervision.status() if isinstance(factory, Supervises) else None
        return None if health is None else dict(health)

    def priority(self) -> JsonObject:
        """What each thread's priority request got (riftd/daemon/priority.py), and the render process's."""
        s = self._state
        factory: object = self._renderer_factory
        render = factory.supervision.priority() if isinstance(factory, Supervises) else None
        obtained = dict(s.priorities.obtained) if s.priorities is not None else {}
        server = obtained.get("server")
        return {
            "reader": s.reader_priority,
            "server": server if server is not None else "default priority (not requested)",
            "frames": s.frames_priority or "default priority (not requested)",
            "outputs": {k.removeprefix("output "): v for k, v in obtained.items() if k.startswith("output ")},
            "render": None if render is None else dict(render),
        }

    def status(self) -> JsonObject:
        s = self._state
        st = s.source.stats
        try:
            device = s.source.device.as_dict()
        except Exception:
            device = {}
        out: JsonObject = {
            "source": s.source.kind,
            "state": self.state(),
            "state_reason": self.state_reason(),
            "device": device,
            "uptime_s": 0.0 if s.started_wall is None else s.clock() - s.started_wall,
            "samples": s.accounting.fed,
            "dropped_samples": int(st.dropped_samples),
            "malformed_reports": int(st.malformed_reports),
            "frames": self.frames,
            "skipped_frames": self.skipped_frames,
            "host_clock_jumps": s.host_clock_jumps,
            "png_write_errors": s.snapshots.out_failures,
            "t_device": s.accounting.t_device_last,
            "error": s.error,
            "render_process": self.render_process(),
            "priority": self.priority(),
        }
        if st.link:  # a live link's keep-alive, silence and other-program counters
            out["link"] = dict(st.link)
        records, recording = _recording_status(s.source)
        if records:
            out["recording"] = recording
        return out

    # ---- frames and stats

    def fps(self) -> float:
        return self._state.frames.fps()

    def last_record(self) -> FrameRecord | None:
        return self._state.frames.last()

    def last_frame(self) -> JsonObject | None:
        rec = self.last_record()
        return None if rec is None else rec.to_json()

    def recent_records(self, n: int) -> list[FrameRecord]:
        return self._state.frames.recent(n)

    def recent_frames(self, n: int) -> list[JsonObject]:
        return [r.to_json() for r in self.recent_records(n)]

    def _governor_state(self) -> GovernorReport | None:
        """The frame-time governor's state after the newest rendered frame (None: off or no frame)."""
        rec = self.last_record()
        return None if rec is None else rec.governor

    def _traced(self) -> str | None:
        """What the newest rendered frame traced, in words (the governor's choice; the configured
        mode and chroma without a governor), with its temporal accumulation state; None before a frame."""
        rec = self.last_record()
        if rec is None or not rec.rendered:
            return None
        g = rec.governor
        t = rec.temporal
        label = (
            g.get("traced", describe(g["choice"], g["level"]))
            if g is not None
            else f"{rec.mode}, chroma {rec.chroma}{', temporal accumulation' if t is not None else ''}"
        )
        if t is not None:  # the history's state: how far it has converged, and what last reset it
            label += f"; {t['frames_accumulated']} frames accumulated since the reset ({t['reset_reason']})"
        return label

    def stats(self) -> JsonObject:
        out: JsonObject = {
            "frames": self.frames,
            "fps": self.fps(),
            "target_fps": self.config["render.fps"],
            "skipped_frames": self.skipped_frames,
            "rays_total": self.rays_total,
            "last_frame": self.last_frame(),
            "governor": self._governor_state(),
            "traced": self._traced(),
        }
        for stage in self._stages:
            out.update(stage.stats())  # "display", "latency"
        return out

    # ---- requests

    def config_get(self, key: str | None = None) -> object:
        """One key's value, a section, or the whole config (raises ConfigError for an unknown key)."""
        return self.config.get(key)

    def change_config(self, params: Mapping[str, object]) -> ConfigChange:
        """Validate and apply a runtime change (raises ConfigError). It takes effect from the next slot
        latched; ``first_frame`` resolves to that frame's index once it is made."""
        factory: object = self._renderer_factory
        check_scene = factory.check_scene if isinstance(factory, ChecksScenes) else None
        change = self._state.settings.change(params, check_scene)
        self._state.latches.wake()
        return change

    def set_config(self, params: Mapping[str, object]) -> dict[str, dict[str, object]]:
        """``change_config`` for callers that need only what changed."""
        return self.change_config(params).changes

    def recenter(self) -> None:
        tracker = self._state.tracker
        if tracker is None:
            raise RuntimeError("tracker not started")
        tracker.recenter()
        self._state.publish_pose(tracker)

    def request_snapshot(self, path: Path) -> concurrent.futures.Future[str]:
        """PNG of the last rendered frame, written by the writer thread; the future gives the path."""
        s = self._state
        if self._renderer_factory is None or not self.config["render.enabled"]:
            return s.snapshots.fail("rendering is off (--no-render): there is no frame to snapshot")
        if s.frames.count == 0 and s.snapshots.last_image is None:
            # answered at once: the frame thread may be busy starting the renderer for a long time
            return s.snapshots.fail("no frame has been rendered yet")
        fut = s.snapshots.request(Path(path))
        s.latches.wake()
        return fut

    def add_observer(self, observer: PipelineObserver) -> None:
        """Add a :class:`riftd.core.contracts.PipelineObserver` (any thread, any time)."""
        self._state.observers.add(observer)
