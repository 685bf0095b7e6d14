"""Motion rigs: boards that turn the headset through commanded (yaw, pitch, roll) angles.

A rig is ground truth for tracking: riftd commands moves and records the positions the rig reports back.
Every dialect (the firmware's wire protocol) is one small class in its own module of this package, named
in ``DIALECTS`` (a :class:`riftd.core.registry.Registry`); ``open_rig("grbl:/dev/ttyUSB0")`` imports
``riftd.drivers.rig.grbl`` and builds its ``GrblRig``. Adding a dialect is one module and one line there.

Angles are degrees, rates deg/s, accelerations deg/s^2, always in rig terms (yaw, pitch, roll); a dialect
maps them to its axes with ``AxisMap``. Times are host ``time.monotonic()`` seconds.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, TypeGuard

from riftd.core.registry import Registry, is_callable

AXES = ("yaw", "pitch", "roll")
RANGE_TOL_DEG = (
    1e-6  # a limit reached by floating-point arithmetic (a sine peak) is at the limit, not over it
)
#: a reported position this far outside the soft limits cannot be the rig's: the run stops at once
POSITION_MARGIN_DEG = 5.0
#: default of ``[rig] stall_s``: how long a rig may show no progress (no position change, no planner
#: change, no reply) before a wait for it gives up
STALL_S = 5.0


class RigError(Exception):
    """Anything that must stop a run: the message is the one line the user sees."""


class RigTimeout(RigError):
    """The rig did not answer a command or a status query in time."""


class RigAlarm(RigError):
    """The rig reports an alarm (or is in one when a run would start)."""


class RigCommandError(RigError):
    """The rig refused a command (an error reply)."""


class RigLinkError(RigError):
    """The serial link failed (cable pulled, port closed, I/O error)."""


class RigRangeError(RigError):
    """A target outside the rig's limits: refused before anything is sent."""


class RigBadReport(RigError):
    """The rig reported something it cannot have done (a non-finite or out-of-range position)."""


@dataclass(frozen=True)
class RigStatus:
    """One position report: host time it arrived, (yaw, pitch, roll) degrees, the rig's state word."""

    t_host: float
    pos: tuple[float, float, float]
    state: str


@dataclass(frozen=True)
class AxisLimits:
    """What one rig axis can do: max rate (deg/s), acceleration (deg/s^2), travel range (deg), and the
    setting each figure came from (so a refusal can name it, e.g. "$110")."""

    max_rate_dps: float = math.inf
    max_accel_dps2: float = math.inf
    lo_deg: float = -math.inf
    hi_deg: float = math.inf
    rate_source: str = "rig config"
    accel_source: str = "rig config"
    range_source: str = "rig config"


@dataclass(frozen=True)
class AxisMap:
    """Rig angle -> controller axis letter and sign (e.g. yaw on X, pitch on Y reversed)."""

    letters: tuple[str, str, str] = ("X", "Y", "Z")
    signs: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        if len(set(self.letters)) != 3:
            raise ValueError(f"axis letters must be three different letters, got {self.letters}")
        if any(s not in (1.0, -1.0) for s in self.signs):
            raise ValueError(f"axis signs must be +1 or -1, got {self.signs}")

    def to_axes(self, ypr: tuple[float, float, float]) -> dict[str, float]:
        return {letter: s * v for letter, s, v in zip(self.letters, self.signs, ypr, strict=True)}

    def from_axes(self, axes: dict[str, float]) -> tuple[float, float, float]:
        y, p, r = (s * axes.get(letter, 0.0) for letter, s in zip(self.letters, self.signs, strict=True))
        return (y, p, r)


@dataclass
class RigCounters:
    moves: int = 0
    errors: int = 0
    status_reports: int = 0
    missed_status: int = 0
    discarded_lines: int = 0  # over-long lines (garbage) the link dropped
    discarded_bytes: int = 0
    messages: list[str] = field(default_factory=list)

    def discard_note(self) -> str:
        """'' or '; N over-long lines (B bytes) from the rig discarded', for a failure's one line."""
        if not self.discarded_lines:
            return ""
        return (
            f"; {self.discarded_lines} over-long lines ({self.discarded_bytes} bytes) from the rig discarded"
        )


class Rig(Protocol):
    """What the HIL runner needs from a rig. Methods raise ``RigError`` subclasses; ``check()`` raises the
    failure a background thread saw (an alarm push, a dead link, a status timeout)."""

    dialect: str
    url: str
    counters: RigCounters

    def connect(self, unlock: bool = False) -> None: ...
    def zero(self) -> None: ...
    def home(self) -> None: ...
    def limits(self) -> tuple[AxisLimits, AxisLimits, AxisLimits]: ...
    def move_to(self, target_deg: tuple[float, float, float], rate_dps: float) -> None: ...
    @property
    def lead_s(self) -> float:
        """How far ahead of its start time a move should be sent (planner queue depth)."""
        ...

    def status(self) -> RigStatus | None: ...
    def add_listener(self, fn: Callable[[RigStatus], None]) -> None: ...
    def wait_idle(self, timeout_s: float) -> RigStatus: ...
    def check(self) -> None: ...
    def stop(self) -> str:
        """Stop motion at once; returns a short description of what was done."""
        ...

    def close(self) -> None: ...
    def progress(self) -> tuple[float, str]:
        """(host time the rig last showed progress, a short description of what it was last seen doing)."""
        ...


class RigFactory(Protocol):
    """A dialect: builds (does not connect) a rig on a pyserial URL; ``opts`` are the dialect's keyword
    options (poll rate, timeouts, limits from the rig config)."""

    def __call__(self, url: str, /, *, axis_map: AxisMap, **opts: object) -> Rig: ...


def _is_dialect(obj: object) -> TypeGuard[RigFactory]:
    return is_callable(obj)


DIALECTS: Registry[RigFactory] = Registry(
    "rig dialect",
    _is_dialect,
    "a rig class: Dialect(url, axis_map=..., **opts) -> Rig",
    [
        ("grbl", "riftd.drivers.rig.grbl:GrblRig"),  # Grbl 1.1 controllers (jogs, character counting)
        ("servo", "riftd.drivers.rig.servo:ServoRig"),  # the plain servo line protocol
    ],
)


def dialects() -> list[str]:
    """The dialects' names, sorted."""
    return sorted(DIALECTS)


def check_move(
    target_deg: tuple[float, float, float],
    soft_limits_deg: tuple[tuple[float, float], ...] | None,
    rate_dps: float,
) -> None:
    """Every dialect's guard before a move goes on the wire: the target inside the soft limits (when
    the rig has any) and a finite, positive rate; RigRangeError otherwise, naming the axis."""
    if soft_limits_deg is not None:
        for name, v, (lo, hi) in zip(AXES, target_deg, soft_limits_deg, strict=True):
            if not (lo - RANGE_TOL_DEG <= v <= hi + RANGE_TOL_DEG):
                raise RigRangeError(f"target {name} {v:.2f} deg is outside the rig's limits [{lo:g}, {hi:g}]")
    if not (math.isfinite(rate_dps) and rate_dps > 0):
        raise RigRangeError(f"move rate must be > 0 deg/s, got {rate_dps!r}")


def check_position(
    pos: tuple[float, float, float], soft_limits_deg: tuple[tuple[float, float], ...] | None, raw: str
) -> RigBadReport | None:
    """A reported position the rig cannot have: non-finite, or beyond the soft limits by more than
    ``POSITION_MARGIN_DEG``. ``raw`` (the wire text, cut to 80 characters) goes into the reason."""
    shown = raw if len(raw) <= 80 else raw[:77] + "..."
    if not all(math.isfinite(v) for v in pos):
        return RigBadReport(f"rig reported a non-finite position ({shown})")
    if soft_limits_deg is not None:
        for name, v, (lo, hi) in zip(AXES, pos, soft_limits_deg, strict=True):
            if not lo - POSITION_MARGIN_DEG <= v <= hi + POSITION_MARGIN_DEG:
                return RigBadReport(
                    f"rig reported {name} at {v:.6g} deg, outside its range [{lo:g}, {hi:g}] "
                    f"by more than {POSITION_MARGIN_DEG:g} deg ({shown})"
                )
    return None


def fmt_pos(pos: tuple[float, ...]) -> str:
    """A position for a one-line message: '(1.0, -2.5, 0.0)', huge values in short exponent form."""
    return "(" + ", ".join(f"{v:.1f}" if abs(v) < 1e6 else f"{v:.3g}" for v in pos) + ")"


def parse_rig_spec(spec: str) -> tuple[str, str]:
    """``DIALECT:URL`` -> (dialect, pyserial URL). The URL may itself contain colons (socket://h:p)."""
    dialect, sep, url = spec.partition(":")
    if not sep or not dialect or not url:
        raise ValueError(
            f"rig spec {spec!r} must be DIALECT:URL, e.g. grbl:/dev/ttyUSB0 (dialects: {dialects()})"
        )
    return dialect, url


def open_rig(spec: str, axis_map: AxisMap | None = None, **opts: object) -> Rig:
    """Build (not yet connect) the rig named by ``DIALECT:URL``."""
    dialect, url = parse_rig_spec(spec)
    if dialect not in dialects():
        raise ValueError(f"unknown rig dialect {dialect!r} in {spec!r}; known: {', '.join(dialects())}")
    return DIALECTS.get(dialect)(url, axis_map=axis_map or AxisMap(), **opts)
