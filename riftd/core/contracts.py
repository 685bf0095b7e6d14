"""The daemon's seams: what crosses from one part to the next, declared once.

Data flows one way (docs/daemon.md): a :class:`SensorSource` delivers ``SampleBatch`` es, a
:class:`Tracker` turns them into orientation, the pipeline latches a predicted pose per frame slot and
hands it to a :class:`Renderer`; each frame leaves a :class:`FrameRecord`. Anything that wants to watch
the stream (pose outputs, the presentation stage, recorders) is a :class:`PipelineObserver`.

Trackers and renderers are Protocols (structural), so test fakes need no base class. Sources keep
their abstract base class in the driver layer (it carries shared behaviour); it is re-exported here.
Arrays are float64 unless said otherwise; their shapes are given where they are declared.
"""

from __future__ import annotations

import concurrent.futures
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import NamedTuple, NotRequired, Protocol, Required, TypedDict, TypeVar, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from riftd.core.sensor import SampleBatch

__all__ = [
    "BatchObserver",
    "ClosingObserver",
    "ConfigChange",
    "EyePositions",
    "FrameObserver",
    "FrameRecord",
    "FusionState",
    "Gaze",
    "GovernorChoice",
    "GovernorReport",
    "JsonObject",
    "LatencyReport",
    "PipelineObserver",
    "PipelineView",
    "PoseLike",
    "PoseObserver",
    "PoseSnapshot",
    "PresentReport",
    "RayCounts",
    "RenderResult",
    "RenderStats",
    "Renderer",
    "TemporalReport",
    "Tracker",
    "empty_rays",
    "pose_json",
    "ray_counts",
]


#: A JSON object as the socket API serves it (values are JSON types; readers check what they use).
JsonObject = dict[str, object]

#: The eyes' positions in the head frame, metres: (left, right), each of shape (3,).
EyePositions = tuple[NDArray[np.float64], NDArray[np.float64]]

#: Per-eye gaze tan-angles ((left x, left y), (right x, right y)), y up.
Gaze = tuple[tuple[float, float], tuple[float, float]]


class PoseLike(Protocol):
    """A pose as a tracker returns it (``riftd.tracking.PoseSample``)."""

    @property
    def t(self) -> float: ...  # device seconds
    @property
    def q(self) -> NDArray[np.float64]: ...  # shape (4,): (w, x, y, z) head -> world
    @property
    def angular_velocity(self) -> NDArray[np.float64]: ...  # shape (3,): rad/s, head frame
    @property
    def predicted(self) -> bool: ...


class FusionState(NamedTuple):
    """The orientation filter's state after the newest sample fused (per batch, with the pose). A
    NamedTuple: immutable like the snapshot that carries it, and built in a third of a frozen
    dataclass's time on the reader's per-batch path."""

    bias: tuple[float, float, float]  # gyro bias estimate, rad/s, IMU frame (VQF's getBiasEstimate)
    rest: bool  # VQF's rest detection (the bias is then learnt fast)
    mag_disturbed: bool  # VQF's magnetic disturbance detection (always False in 6D)
    gyro_saturated: bool  # a gyro axis is at its range: bias learning frozen (riftd.tracking.recovery)
    accel_clipped: bool  # an accelerometer clipping episode is open (its peak is rebuilt when it ends)

    def to_json(self) -> JsonObject:
        return {
            "bias": list(self.bias),
            "rest": self.rest,
            "mag_disturbed": self.mag_disturbed,
            "gyro_saturated": self.gyro_saturated,
            "accel_clipped": self.accel_clipped,
        }


class Tracker(Protocol):
    """Orientation from samples. Thread-safe: the reader thread calls ``update`` while the frame and
    socket threads read; each call sees the state between two batches (the tracker's own lock)."""

    @property
    def t(self) -> float: ...  # device time of the newest sample fused
    @property
    def orientation(self) -> NDArray[np.float64]: ...  # shape (4,): (w, x, y, z)
    @property
    def angular_velocity(self) -> NDArray[np.float64]: ...  # shape (3,): rad/s, head frame

    def update(self, samples: NDArray[np.void]) -> None: ...  # SAMPLE_DTYPE records, shape (n,)
    def process(self, samples: NDArray[np.void]) -> NDArray[np.float64]:
        """``update``, returning the orientation after each sample, shape (n, 4) (``--trace``)."""
        ...

    def predict(self, t_display: float, method: str = ..., speed_scaled: bool = ...) -> PoseLike: ...
    def pose_at(self, t: float) -> PoseLike: ...
    def recenter(self) -> None: ...
    def eye_positions(self, q: NDArray[np.float64], ipd_m: float) -> EyePositions: ...
    def fusion_state(self) -> FusionState: ...  # after the newest sample fused


class RayCounts(TypedDict):
    """Rays traced for one frame (GPU-counted): primary rays in all, by eye (left, right), by tier
    ("1x1", "2x2", "4x4") and by colour channel, then secondary rays."""

    primary: int
    primary_by_eye: list[int]
    primary_by_tier: dict[str, int]
    primary_by_channel: dict[str, int]
    shadow: int
    reflection: int


def empty_rays() -> RayCounts:
    return {
        "primary": 0,
        "primary_by_eye": [0, 0],
        "primary_by_tier": {},
        "primary_by_channel": {},
        "shadow": 0,
        "reflection": 0,
    }


def _count(value: object, what: str) -> int:
    if isinstance(value, int | np.integer) and not isinstance(value, bool):
        return int(value)
    raise TypeError(f"ray counts: {what} is {value!r}, not an integer")


def _counts_by(value: object, what: str) -> dict[str, int]:
    if not isinstance(value, Mapping):
        raise TypeError(f"ray counts: {what} is {value!r}, not a table")
    return {str(k): _count(v, f"{what}[{k!r}]") for k, v in value.items()}


def ray_counts(rays: Mapping[str, object]) -> RayCounts:
    """A renderer's ray counts as plain ints (numpy integers included); keys it leaves out are 0 or
    empty. Raises TypeError naming the entry that is not a count."""
    out = empty_rays()
    if "primary" in rays:
        out["primary"] = _count(rays["primary"], "primary")
    if "primary_by_eye" in rays:
        by_eye = rays["primary_by_eye"]
        if not isinstance(by_eye, Iterable):
            raise TypeError(f"ray counts: primary_by_eye is {by_eye!r}, not a list")
        out["primary_by_eye"] = [_count(v, "primary_by_eye") for v in by_eye]
    if "primary_by_tier" in rays:
        out["primary_by_tier"] = _counts_by(rays["primary_by_tier"], "primary_by_tier")
    if "primary_by_channel" in rays:
        out["primary_by_channel"] = _counts_by(rays["primary_by_channel"], "primary_by_channel")
    if "shadow" in rays:
        out["shadow"] = _count(rays["shadow"], "shadow")
    if "reflection" in rays:
        out["reflection"] = _count(rays["reflection"], "reflection")
    return out


class GovernorChoice(TypedDict):
    """The settings the frame-time governor chose (riftd/daemon/governor.py): its rung, and what that
    means for the sampling mode (``tiers`` in adaptive mode, ``fovea_deg``/``falloff_deg`` foveated)."""

    tier_scale: float
    density: float
    chroma: str
    scale: int
    mode: str
    min_spacing: int | None  # None in conventional mode (no lattice)
    tiers: NotRequired[list[float]]
    fovea_deg: NotRequired[float | None]
    falloff_deg: NotRequired[float | None]
    temporal: NotRequired[str]  # "accumulate" on a rung that accumulates (render.temporal), else "off"


class GovernorReport(TypedDict):
    """The frame-time governor's state. In a frame record: the rung the frame was rendered on
    (``level``, ``choice``), the one chosen for the next frame (``next_level``) and the frame's time."""

    budget_ms: float
    level: int
    levels: int
    choice: GovernorChoice
    frame_ms: float | None  # smoothed measured frame time
    headroom_ms: float | None  # budget - frame_ms (negative: over budget)
    at_floor: bool
    changes: int
    ignored: int
    next_level: NotRequired[int]
    wall_ms: NotRequired[float]
    traced: NotRequired[str]  # the choice in words (riftd.daemon.traced): what the frame traced


class TemporalReport(TypedDict):
    """Temporal accumulation's state after a frame (``riftd.render.temporal``): whether a history was
    reprojected into it, why it was last reset ("start": a new renderer; "settings": a settings change;
    in the daemon "config": a ``config.set``, "governor": a rung change), frames accumulated since."""

    history_valid: bool
    reset_reason: str
    frames_accumulated: int


class PresentReport(TypedDict, total=False):
    """One present as the render side timed it (host times in seconds on the presenter's clock,
    durations in ms); plain values, so it crosses the render process's pipe. Only ``presented`` is
    always there: a headless renderer reports ``{"presented": False}``."""

    presented: Required[bool]
    dispatch_to_present_ms: float | None
    first_pixel: list[int] | None  # RGB of the framebuffer's top-left pixel as drawn
    index: int
    frame_id: int
    t_start: float
    t_swap: float
    t_present: float
    present_ms: float
    interval_ms: float
    missed_vsync: int
    missed_total: int
    rotation: str
    window_closed: bool
    display: JsonObject  # the presenter's counters (``riftd.render.present.Presenter.stats``)


#: A matched frame's latency (``riftd.latency.row_ms``): each stage of ``riftd.latency.STAGES`` in ms
#: (None where unknown), ``motion_to_photon_ms``, ``vsyncs_shown`` and ``frame_count``.
LatencyReport = dict[str, float | int | None]


class RenderStats(Protocol):
    """What a renderer reports per frame."""

    @property
    def rays(self) -> Mapping[str, object]: ...  # the keys of RayCounts
    @property
    def pixels_reconstructed(self) -> int: ...
    @property
    def gpu_ms(self) -> float: ...
    @property
    def wall_ms(self) -> float: ...
    @property
    def governor(self) -> GovernorReport | None: ...  # None: no frame-time governor
    @property
    def present(self) -> PresentReport | None: ...  # None: the renderer did not present the frame


ConfigT_contra = TypeVar("ConfigT_contra", contravariant=True)


class Renderer(Protocol[ConfigT_contra]):
    """Lives on the pipeline's frame thread (a GL context is bound to one thread). Its settings come
    from the daemon's config type, ``ConfigT_contra`` (``riftd.daemon.config.Config``)."""

    def render(
        self,
        q: NDArray[np.float64],  # shape (4,): the head's orientation (w, x, y, z)
        eye_positions: EyePositions | None = None,
        gaze: Gaze | None = None,
        index: int = 0,  # the frame slot; a presenting renderer tags the frame with it
    ) -> RenderStats: ...
    def read_image(self) -> NDArray[np.uint8]: ...  # the last frame, shape (1080, 1920, 3), row 0 at the top
    def apply(self, config: ConfigT_contra) -> None: ...
    def close(self) -> None: ...


@runtime_checkable
@runtime_checkable
class BatchObserver(Protocol):
    def on_batch(self, batch: SampleBatch) -> None: ...


@runtime_checkable
class PoseObserver(Protocol):
    def on_pose(self, pose: PoseSnapshot) -> None: ...


@runtime_checkable
class FrameObserver(Protocol):
    def on_frame(self, record: FrameRecord) -> None: ...


@runtime_checkable
class ClosingObserver(Protocol):
    def close(self) -> None: ...


#: Watches the pipeline: an object with any of ``on_batch``, ``on_pose``, ``on_frame`` and ``close``;
#: the pipeline calls those it has, and only those (an observer without ``on_batch`` costs the
#: reader nothing per batch). Each is called on the thread that produced the item (``on_batch`` /
#: ``on_pose`` on the reader, ``on_frame`` on the frame thread) and must not block: slow work goes
#: through the observer's own queue or thread. ``close`` is called once when the pipeline is joined,
#: before the source closes.
PipelineObserver = BatchObserver | PoseObserver | FrameObserver | ClosingObserver


def pose_json(t: float, q: Iterable[float], angular_velocity: Iterable[float], predicted: bool) -> JsonObject:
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
    fusion: FusionState | None = None  # the filter's state with this pose (None: not known)

    def to_json(self) -> JsonObject:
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
        "temporal",
    }
)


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
    rays: RayCounts = field(default_factory=empty_rays)
    pixels_reconstructed: int = 0
    gpu_ms: float = 0.0
    wall_ms: float = 0.0
    latch_to_dispatch_ms: float = 0.0
    # presentation (None until a presenter ran)
    presented: bool | None = None
    missed_vsync: int | None = None
    present_ms: float | None = None
    latency: LatencyReport | None = None
    t_present: float | None = None
    frame_id: int | None = None
    pose_to_dispatch_ms: float | None = None
    dispatch_to_present_ms: float | None = None
    first_pixel_green: int | None = None
    frame_ms: float = 0.0  # frame thread time for this frame, latch to record
    governor: GovernorReport | None = None  # the frame-time governor's state after this frame
    temporal: TemporalReport | None = None  # temporal accumulation's state (None: not accumulating)

    def update(self, values: Mapping[str, object]) -> None:
        """Set fields from a mapping (a presenter's output); an unknown key is a bug, so it raises."""
        for key, value in values.items():
            if key not in _FIELD_NAMES:
                raise KeyError(f"FrameRecord has no field {key!r}")
            setattr(self, key, value)

    @property
    def rays_total(self) -> int:
        r = self.rays
        return r["primary"] + r["shadow"] + r["reflection"]

    def to_json(self) -> JsonObject:
        """The socket API's frame object (``frames``, ``stats.last_frame``, the ``frames`` subscription)."""
        out: JsonObject = {}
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
        """The ``status`` object: source, state, counters, the render process, the recording."""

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


@dataclass(frozen=True)
class RenderResult:
    """One frame as the daemon's renderers report it (:class:`riftd.core.contracts.RenderStats`).
    Plain values, so it crosses the render process's pipe as it is."""

    rays: RayCounts
    pixels_reconstructed: int
    gpu_ms: float
    wall_ms: float
    governor: GovernorReport | None = None
    present: PresentReport | None = None
    unrendered: bool = False  # no renderer answered (the render process is down): nothing was traced
    temporal: TemporalReport | None = None  # temporal accumulation's state (None: not accumulating)

    @classmethod
    def of(cls, stats: RenderStats, present: PresentReport | None = None) -> RenderResult:
        return cls(
            ray_counts(stats.rays),
            int(stats.pixels_reconstructed),
            float(stats.gpu_ms),
            float(stats.wall_ms),
            stats.governor,
            present if present is not None else stats.present,
            temporal=stats.temporal if isinstance(stats, RenderResult) else None,
        )
