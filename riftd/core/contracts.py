"""The daemon's seams: what crosses from one part to the next, declared once.

Data flows one way (docs/daemon.md): a :class:`SensorSource` delivers ``SampleBatch`` es, a
:class:`Tracker` turns them into orientation, the pipeline latches a predicted pose per frame slot and
hands it to a :class:`Renderer`; each frame leaves a :class:`FrameRecord`. Anything that wants to watch
the stream (pose outputs, the presentation stage, recorders) is a :class:`PipelineObserver`.

Trackers and renderers are Protocols (structural), so test fakes need no base class. Sources keep
their abstract base class in the driver layer (it carries shared behaviour); it is re-exported here.
"""

from __future__ import annotations

import concurrent.futures
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from riftd.core.sensor import SampleBatch, SensorSource, SourceCapabilities

__all__ = [
    "ConfigChange",
    "FrameRecord",
    "JsonObject",
    "PipelineObserver",
    "PipelineView",
    "PoseLike",
    "PoseSnapshot",
    "RenderStats",
    "Renderer",
    "SampleBatch",
    "SensorSource",
    "SourceCapabilities",
    "Tracker",
    "pose_json",
]


#: A JSON object as the socket API serves it (values are JSON types; readers check what they use).
JsonObject = dict[str, object]


class PoseLike(Protocol):
    """A pose as a tracker returns it (``riftd.tracking.PoseSample``)."""

    @property
    def t(self) -> float: ...
    @property
    def q(self) -> Any: ...
    @property
    def angular_velocity(self) -> Any: ...
    @property
    def predicted(self) -> bool: ...


class Tracker(Protocol):
    """Orientation from samples. Thread-safe: the reader thread calls ``update`` while the frame and
    socket threads read; each call sees the state between two batches (the tracker's own lock)."""

    @property
    def t(self) -> float: ...  # device time of the newest sample fused
    @property
    def orientation(self) -> Any: ...  # (w, x, y, z)
    @property
    def angular_velocity(self) -> Any: ...  # rad/s, head frame

    def update(self, samples: np.ndarray) -> None: ...
    def predict(self, t_display: float, method: str = ..., speed_scaled: bool = ...) -> PoseLike: ...
    def pose_at(self, t: float) -> PoseLike: ...
    def recenter(self) -> None: ...
    def eye_positions(self, q: np.ndarray, ipd_m: float) -> Any: ...


class RenderStats(Protocol):
    """What a renderer reports per frame (``riftd.render.raycaster.FrameStats`` or the render process's)."""

    @property
    def rays(self) -> Mapping[str, Any]: ...
    @property
    def pixels_reconstructed(self) -> int: ...
    @property
    def gpu_ms(self) -> float: ...
    @property
    def wall_ms(self) -> float: ...


class Renderer(Protocol):
    """Lives on the pipeline's frame thread (a GL context is bound to one thread)."""

    def render(self, q: Any, eye_positions: Any = ..., gaze: Any = ..., index: int = ...) -> RenderStats: ...
    def read_image(self) -> Any: ...
    def apply(self, config: Any) -> None: ...
    def close(self) -> None: ...


@runtime_checkable
class PipelineObserver(Protocol):
    """Watches the pipeline. Every method is optional: the pipeline calls those an observer has.

    Each is called on the thread that produced the item (``on_batch`` / ``on_pose`` on the reader,
    ``on_frame`` on the frame thread) and must not block: slow work goes through the observer's own
    queue or thread. ``close`` is called once when the pipeline is joined, before the source closes.
    """

    def on_batch(self, batch: SampleBatch) -> None: ...
    def on_pose(self, pose: PoseSnapshot) -> None: ...
    def on_frame(self, record: FrameRecord) -> None: ...
    def close(self) -> None: ...


def pose_json(t: float, q: Any, angular_velocity: Any, predicted: bool) -> dict[str, Any]:
    """The socket API's pose object (``pose``, the ``pose`` subscription): ``t`` in device seconds."""
    return {
        "t": float(t),
        "q": [float(x) for x in q],
        "angular_velocity": [float(x) for x in angular_velocity],
        "predicted": bool(predicted),
    }


@dataclass(frozen=True)
class PoseSnapshot:
    """The newest fused pose, published after each batch the tracker consumed (swapped whole, so any
    thread may read it without a lock)."""

    t: float  # source clock (capture clock in replay) when the newest sample arrived, s
    t_device_s: float  # device time of the newest sample fused
    q: tuple[float, float, float, float]  # (w, x, y, z) head -> world, recentered
    angular_velocity: tuple[float, float, float]  # rad/s, head frame
    sample_count: int  # unwrapped sample counter of the newest sample fused
    status: str  # the source's link state when published ("connected", ...)

    def to_json(self) -> dict[str, Any]:
        return pose_json(self.t_device_s, self.q, self.angular_velocity, False)


#: FrameRecord fields left out of ``to_json`` while None: they exist only for rendered / presented
#: frames, as the socket API has always shown them.
_OPTIONAL_KEYS = frozenset(
    {
        "t_latch_host",
        "t_dispatch_host",
        "t_present",
        "frame_id",
        "pose_to_dispatch_ms",
        "dispatch_to_present_ms",
        "first_pixel_green",
        "governor",
    }
)


def empty_rays() -> dict[str, Any]:
    return {
        "primary": 0,
        "primary_by_eye": [0, 0],
        "primary_by_tier": {},
        "primary_by_channel": {},
        "shadow": 0,
        "reflection": 0,
    }


@dataclass
class FrameRecord:
    """One frame: the slot, the pose latched for it, what the renderer did and what the presentation
    stage saw. Written by the frame thread; ``latency`` is filled in later, when the frame's vsync is
    matched (a single attribute store, safe while another thread serialises the record)."""

    index: int  # frame slot (on the source clock: slot k at t_base + k / fps)
    t: float  # slot time on the source clock
    t_sample: float = math.nan  # device time of the newest sample the pose was built from
    t_display: float = math.nan  # device time the pose was predicted to
    prediction_s: float = 0.0
    q: list[float] = field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0])
    samples: int = 0  # samples fed to the tracker when the slot was latched
    mode: str = ""
    chroma: str = ""
    rendered: bool = False
    t_latch_host: float | None = None  # source clock when latched (rendered frames)
    t_dispatch_host: float | None = None  # source clock when the render was dispatched
    rays: dict[str, Any] = field(default_factory=empty_rays)
    pixels_reconstructed: int = 0
    gpu_ms: float = 0.0
    wall_ms: float = 0.0
    latch_to_dispatch_ms: float = 0.0
    # presentation (None until a presenter ran)
    presented: bool | None = None
    missed_vsync: int | None = None
    present_ms: float | None = None
    latency: dict[str, Any] | None = None
    t_present: float | None = None
    frame_id: int | None = None
    pose_to_dispatch_ms: float | None = None
    dispatch_to_present_ms: float | None = None
    first_pixel_green: int | None = None
    frame_ms: float = 0.0  # frame thread time for this frame, latch to record
    governor: dict[str, Any] | None = (
        None  # the frame-time governor's state after this frame (riftd/daemon/governor.py)
    )

    def update(self, values: Mapping[str, Any]) -> None:
        """Set fields from a mapping (a presenter's output); an unknown key is a bug, so it raises."""
        for key, value in values.items():
            if key not in _FIELD_NAMES:
                raise KeyError(f"FrameRecord has no field {key!r}")
            setattr(self, key, value)

    @property
    def rays_total(self) -> int:
        r = self.rays
        return int(r.get("primary", 0)) + int(r.get("shadow", 0)) + int(r.get("reflection", 0))

    def to_json(self) -> dict[str, Any]:
        """The socket API's frame object (``frames``, ``stats.last_frame``, the ``frames`` subscription)."""
        out: dict[str, Any] = {}
        for name in _FIELD_NAMES:
            value = getattr(self, name)
            if value is None and name in _OPTIONAL_KEYS:
                continue
            out[name] = value
        return out


_FIELD_NAMES = tuple(f.name for f in fields(FrameRecord))


@dataclass
class ConfigChange:
    """An accepted ``config.set``: what changed, and (once rendered) the index of the first frame made
    with it. ``first_frame`` stays pending while no frame is made (no samples yet, run over)."""

    changes: dict[str, dict[str, object]]
    version: int
    first_frame: concurrent.futures.Future[int]


class PipelineView(Protocol):
    """What the API may read and ask of a running pipeline; nothing else of the daemon crosses to it.

    Every member may be called from any thread and returns at once: reads come from snapshots the
    pipeline's threads swap in whole; ``change_config`` validates and may read a scene file (the
    server calls it off its event loop); ``request_snapshot`` hands the work to the frame loop.
    """

    @property
    def pose_snapshot(self) -> JsonObject | None:
        """The newest pose as the API shows it: the same object until the next pose."""

    def pose(self, at: float | None = None) -> JsonObject | None:
        """The newest pose, or the pose at device time ``at`` (history or prediction; raises
        ``riftd.tracking.PoseOutOfWindow`` or ValueError for a time it cannot serve)."""

    def state(self) -> str:
        """The link state (``connected``, ``starting``, ``ended``, ...)."""

    def status(self) -> JsonObject:
        """The ``status`` object: source, state, counters, render process, recording, pose channel."""

    def stats(self) -> JsonObject:
        """The ``stats`` object: frames, fps, rays, the governor, latency."""

    def last_frame(self) -> JsonObject | None: ...

    def recent_frames(self, n: int) -> list[JsonObject]: ...

    def config_get(self, key: str | None = None) -> object:
        """One key's value, a section, or the whole config (raises ConfigError for an unknown key)."""

    def change_config(self, params: Mapping[str, object]) -> ConfigChange:
        """Validate and apply a runtime change (raises ConfigError); it applies from the next slot."""

    def recenter(self) -> None: ...

    def request_snapshot(self, path: Path) -> concurrent.futures.Future[str]:
        """A PNG of the last rendered frame at ``path``; the future gives the path written."""

    def add_observer(self, observer: PipelineObserver) -> None: ...
