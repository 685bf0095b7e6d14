"""The sensor-link interface: what every driver (live HID link, capture replay) gives the daemon.

Data flows one way: IN reports -> per-sample records (``SAMPLE_DTYPE``) plus per-report display and
tracking fields (``REPORT_DTYPE``), delivered in ``SampleBatch`` objects by ``SensorSource.read``.
All units are SI: m/s^2, rad/s, gauss, degC, seconds.

Besides reading, a source may call hooks after each (re)connect (``add_connect_hook``) and record what
it reads (``RecordableSource``: the live DK2 link records to a usbmon capture).
"""

from __future__ import annotations

import abc
import enum
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Protocol, TypeAlias, runtime_checkable

import numpy as np
from numpy.typing import NDArray

# re-exported: part of the SensorSource interface
from riftd.core.device_info import DeviceInfo

__all__ = [
    "REPORT_DTYPE",
    "SAMPLE_DTYPE",
    "STANDARD_GRAVITY",
    "CaptureSink",
    "ConnectHook",
    "EndOfStream",
    "LinkState",
    "RecordableSource",
    "Records",
    "SampleBatch",
    "SensorError",
    "SensorSource",
    "SourceCapabilities",
    "StreamStats",
]

#: Standard gravity, m/s^2 (3rd CGPM, 1901): the g of accelerometer ranges (the DK2's Range report
#: and the clip limits) and of the specific force at rest.
STANDARD_GRAVITY = 9.80665

#: One IMU sample. Device times are unwrapped and counted from the stream's first sample.
SAMPLE_DTYPE = np.dtype(
    [
        ("t_device_s", "f8"),  # device clock, seconds since the first sample of the stream
        ("t_host_s", "f8"),  # host arrival time of the carrying report (the capture's clock in replay)
        ("sample_count", "i8"),  # unwrapped 16-bit sample counter
        ("accel", "f8", (3,)),  # m/s^2, IMU frame (+X right, +Y up, +Z toward the wearer)
        ("gyro", "f8", (3,)),  # rad/s
        ("mag", "f8", (3,)),  # gauss
        ("temperature_c", "f8"),
        ("averaged", "?"),  # True for the averaged slot of a NumSamples > 2 report
    ]
)

#: One IN report's non-IMU fields: panel vsync, latency-tester pixel, camera sync.
REPORT_DTYPE = np.dtype(
    [
        ("t_host_s", "f8"),
        ("t_device_s", "f8"),  # SampleTimestamp (newest sample), same timeline as SAMPLE_DTYPE
        ("sample_count", "i8"),  # unwrapped counter of the report's first sample
        ("num_samples", "u1"),
        ("last_command_id", "u2"),
        ("frame_count", "i8"),  # unwrapped vsync counter
        ("frame_t_device_s", "f8"),  # last vsync, device timeline
        ("frame_id", "u1"),  # green value of the top-left pixel of the last scanned-out frame
        ("tracking_pattern", "u1"),
        ("tracking_count", "i8"),
        ("tracking_t_device_s", "f8"),
    ]
)


#: A structured array of ``SAMPLE_DTYPE`` or ``REPORT_DTYPE`` records, shape (N,).
Records: TypeAlias = NDArray[np.void]


class LinkState(enum.StrEnum):
    CONNECTED = "connected"
    DISCONNECTED = "disconnected"
    RECONNECTING = "reconnecting"
    ENDED = "ended"


class EndOfStream(Exception):
    """Raised by ``SensorSource.read`` when a replay has played its whole capture (state ENDED)."""


class SensorError(Exception):
    """A link or capture problem the user can act on (permissions, corrupt file): the message says what."""


@dataclass(frozen=True)
class SourceCapabilities:
    """What a source can do, so that code asks for a capability instead of testing what kind it is.

    ``virtual_clock``: ``clock()`` is the capture's own clock, and frames latch on it (replay).
    ``feature_reports``: ``get_feature``/``set_feature`` work (a replay answers from its capture).
    ``latency_tester``: the device echoes the FrameID of the presented frame, so motion-to-photon
    latency can be measured (the DK2's ReadPixel mode).
    ``reconnects``: a live device that may drop out and come back; ``read`` never ends on its own.
    ``finite``: the stream ends: ``read`` raises ``EndOfStream``.
    """

    virtual_clock: bool = False
    feature_reports: bool = False
    latency_tester: bool = False
    reconnects: bool = False
    finite: bool = False


@dataclass
class SampleBatch:
    """``samples``: (N,) ``SAMPLE_DTYPE`` in time order; ``reports``: (M,) ``REPORT_DTYPE``, one row per
    accepted IN report."""

    samples: Records
    reports: Records

    @classmethod
    def empty(cls) -> SampleBatch:
        return cls(np.zeros(0, SAMPLE_DTYPE), np.zeros(0, REPORT_DTYPE))

    def __len__(self) -> int:
        return len(self.samples)


@dataclass
class StreamStats:
    """Counters for everything the stream accepted, skipped or repaired. Nothing is dropped uncounted."""

    reports: int = 0
    samples: int = 0
    # samples that reached the host neither individually nor inside an averaged slot (counter gaps,
    # including the firmware's 254 cap)
    dropped_samples: int = 0
    averaged_samples: int = 0  # samples folded into an averaged slot (NumSamples > 2): delivered, not dropped
    duplicate_reports: int = 0
    out_of_order_reports: int = 0
    malformed_reports: int = 0
    foreign_format_reports: int = 0  # well-formed reports of the other format (DK1 id 1 in a DK2 stream)
    malformed_by_kind: dict[str, int] = field(default_factory=dict)
    gaps: int = 0  # discontinuities in the sample counter
    # a live link's own counters (keep-alives, silence, another program on the device): status.link
    link: dict[str, object] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


class LatencyTester(Protocol):
    """Turns a device's motion-to-photon tester on for a run and puts the device back afterwards.
    Failures are reported in ``error`` and logged, never raised: without it riftd only cannot measure."""

    error: str | None

    def enable(self) -> bool: ...
    def restore(self) -> None: ...


class CaptureSink(Protocol):
    """Where a recording source writes what crosses the link, each with its host time (seconds on the
    source's clock): IN reports, a failed IN transfer (``status`` a negative errno: -19 is an unplug),
    feature report GETs (the answer) and SETs. ``riftd.drivers.usbmon.CaptureWriter`` is one."""

    def write_in(self, t: float, data: bytes) -> None: ...
    def write_in_error(self, t: float, status: int) -> None: ...
    def write_get(self, t: float, report_id: int, data: bytes) -> None: ...
    def write_set(self, t: float, data: bytes) -> None: ...


@runtime_checkable
class RecordableSource(Protocol):
    """A source that can record what it reads (``riftd run --record``, ``riftd record``, HIL runs)."""

    def record_to(self, writer: CaptureSink | None) -> None:
        """Write everything from now on to ``writer``; None stops recording."""
        ...

    def recording_status(self) -> dict[str, object] | None:
        """The recorder's own report (``status.recording``), None when it keeps none."""
        ...


#: Called with the source after it (re)connected; see :meth:`SensorSource.add_connect_hook`.
ConnectHook: TypeAlias = "Callable[[SensorSource], None]"


class SensorSource(abc.ABC):
    """A stream of IMU samples from a headset or from a capture.

    ``read`` is called from one reader thread; ``state``, ``stats``, ``device`` and ``clock`` may be read
    from any thread.
    """

    #: What this source can do; subclasses (or instances, where it depends on options) replace it.
    capabilities: SourceCapabilities = SourceCapabilities()
    #: A name for status output and logs ("hid", "replay", ...); decide behaviour on ``capabilities``.
    kind: str = "abstract"

    @abc.abstractmethod
    def open(self) -> None:
        """Connect (or open the capture) and read the device's feature reports into ``device``."""

    @abc.abstractmethod
    def read(self, timeout_s: float = 0.1) -> SampleBatch | None:
        """Next batch of samples, or None if none arrived within ``timeout_s``.

        Raises ``EndOfStream`` once a replay is over. A live link never raises on unplug: it reports
        ``state`` DISCONNECTED/RECONNECTING and returns None until the headset is back.
        """

    @abc.abstractmethod
    def close(self) -> None: ...

    @property
    @abc.abstractmethod
    def state(self) -> LinkState: ...

    @property
    @abc.abstractmethod
    def stats(self) -> StreamStats: ...

    @property
    @abc.abstractmethod
    def device(self) -> DeviceInfo: ...

    @abc.abstractmethod
    def clock(self) -> float:
        """Current host time in seconds on this source's clock: wall clock live, the capture's own
        (virtual) clock in replay, so that everything timed from it replays deterministically."""

    def add_connect_hook(self, hook: ConnectHook) -> bool:
        """Call ``hook(source)`` after every successful open and reconnect (a replugged headset comes
        back with its power-on settings), outside the source's locks; a hook's exception is logged, not
        raised. False when this source has no connects of its own (a replay opens once): the hook is
        not kept, and the caller does once after ``open`` what the hook would do."""
        return False

    def latency_tester(self) -> LatencyTester | None:
        """The switch for the device's latency tester (``capabilities.latency_tester``), else None."""
        return None

    def get_feature(self, report_id: int) -> bytes:
        """GET a feature report (replay answers from the capture or DK2 defaults)."""
        raise NotImplementedError

    def set_feature(self, data: bytes) -> None:
        """SET a feature report; data[0] is the report id. Replay records it and ignores it."""
        raise NotImplementedError

    def __enter__(self) -> SensorSource:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
