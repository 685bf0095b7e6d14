"""riftd's socket replies as the command line reads them (``riftd watch``, the demo).

A reply is input from another process: every value taken from one is checked for the JSON type
docs/api.md gives it, and a reply that does not match raises :class:`ReplyError`, one line naming the
method, the field and what it held. The views below hold only what their readers use.
"""

from __future__ import annotations

from dataclasses import dataclass

from riftd.core.contracts import JsonObject
from riftd.core.errors import UserError

_MISSING = object()


class ReplyError(UserError):
    """A reply from riftd that is not what docs/api.md documents."""


def _show(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


@dataclass(frozen=True)
class Reply:
    """A JSON object from riftd and where it came from (``what``: ``stats.last_frame``)."""

    obj: JsonObject
    what: str

    @classmethod
    def of(cls, value: object, what: str) -> Reply:
        if not isinstance(value, dict):
            raise ReplyError(f"riftd's {what} reply is not a JSON object: {_show(value)}")
        return cls({str(k): v for k, v in value.items()}, what)

    def _bad(self, key: str, want: str, value: object) -> ReplyError:
        return ReplyError(f"riftd's {self.what} reply: {key!r} is not {want}: {_show(value)}")

    def raw(self, key: str, default: object = _MISSING) -> object:
        """The value as it came (for display only); a missing key is an error unless a default is given."""
        if key in self.obj:
            return self.obj[key]
        if default is _MISSING:
            raise ReplyError(f"riftd's {self.what} reply has no {key!r}")
        return default

    def integer(self, key: str, default: int | None = None) -> int:
        value = self.raw(key, _MISSING if default is None else default)
        if not isinstance(value, int) or isinstance(value, bool):
            raise self._bad(key, "an integer", value)
        return value

    def number(self, key: str) -> float:
        value = self.raw(key)
        if not _is_number(value):
            raise self._bad(key, "a number", value)
        assert isinstance(value, int | float)
        return float(value)

    def maybe_number(self, key: str) -> float | None:
        """A number, or None where the key is missing or null (not measurable)."""
        value = self.raw(key, None)
        return None if value is None else self.number(key)

    def text(self, key: str) -> str:
        value = self.raw(key)
        if not isinstance(value, str):
            raise self._bad(key, "a string", value)
        return value

    def flag(self, key: str, default: bool | None = None) -> bool:
        value = self.raw(key, _MISSING if default is None else default)
        if not isinstance(value, bool):
            raise self._bad(key, "true or false", value)
        return value

    def numbers(self, key: str, n: int) -> list[float]:
        value = self.raw(key)
        if not isinstance(value, list) or len(value) != n or not all(_is_number(v) for v in value):
            raise self._bad(key, f"a list of {n} numbers", value)
        return [float(v) for v in value]

    def integers(self, key: str, n: int) -> list[int]:
        value = self.raw(key)
        if not isinstance(value, list) or len(value) != n:
            raise self._bad(key, f"a list of {n} integers", value)
        out = [v for v in value if isinstance(v, int) and not isinstance(v, bool)]
        if len(out) != n:
            raise self._bad(key, f"a list of {n} integers", value)
        return out

    def maybe_obj(self, key: str) -> Reply | None:
        """The object under ``key``, or None where it is missing or null."""
        value = self.raw(key, None)
        return None if value is None else Reply.of(value, f"{self.what}.{key}")

    def obj_of(self, key: str) -> JsonObject:
        """The object under ``key`` as it came (missing or null: empty)."""
        sub = self.maybe_obj(key)
        return {} if sub is None else sub.obj

    def objects(self, key: str) -> list[Reply]:
        value = self.raw(key)
        if not isinstance(value, list):
            raise self._bad(key, "a list", value)
        return [Reply.of(v, f"{self.what}.{key}[{i}]") for i, v in enumerate(value)]


def objects(value: object, what: str) -> list[Reply]:
    """A reply that is a list of objects (``frames``)."""
    if not isinstance(value, list):
        raise ReplyError(f"riftd's {what} reply is not a list: {_show(value)}")
    return [Reply.of(v, f"{what}[{i}]") for i, v in enumerate(value)]


@dataclass(frozen=True)
class Status:
    """The ``status`` reply: the source, its state and the sample counters."""

    source: object
    state: object
    samples: int
    dropped_samples: int
    malformed_reports: int

    @classmethod
    def parse(cls, value: object) -> Status:
        r = Reply.of(value, "status")
        return cls(
            source=r.raw("source", None),
            state=r.raw("state", None),
            samples=r.integer("samples"),
            dropped_samples=r.integer("dropped_samples"),
            malformed_reports=r.integer("malformed_reports"),
        )


@dataclass(frozen=True)
class Governor:
    """The frame-time governor's state (``stats.governor``, a frame's ``governor``)."""

    budget_ms: float
    level: int
    levels: int
    choice: JsonObject
    headroom_ms: float | None
    at_floor: bool
    wall_ms: float | None  # the frame's time (a frame's governor only)

    @classmethod
    def parse(cls, r: Reply) -> Governor:
        return cls(
            budget_ms=r.number("budget_ms"),
            level=r.integer("level"),
            levels=r.integer("levels"),
            choice=r.obj_of("choice"),
            headroom_ms=r.maybe_number("headroom_ms"),
            at_floor=r.flag("at_floor", False),
            wall_ms=r.maybe_number("wall_ms"),
        )

    @classmethod
    def maybe(cls, r: Reply | None) -> Governor | None:
        return None if r is None else cls.parse(r)


@dataclass(frozen=True)
class Temporal:
    """A frame's temporal accumulation state (a frame's ``temporal``; absent: not accumulating)."""

    history_valid: bool
    reset_reason: str
    frames_accumulated: int

    @classmethod
    def maybe(cls, r: Reply | None) -> Temporal | None:
        if r is None:
            return None
        return cls(r.flag("history_valid"), r.text("reset_reason"), r.integer("frames_accumulated"))

    def describe(self) -> str:
        """E.g. "accumulating, 12 frames since the reset (governor)"."""
        n = self.frames_accumulated
        return f"accumulating, {n} frame{'s' if n != 1 else ''} since the reset ({self.reset_reason})"


@dataclass(frozen=True)
class Rays:
    """A frame's ray counts."""

    primary: int
    primary_by_eye: tuple[int, int]
    primary_by_tier: dict[str, int]
    shadow: int
    reflection: int

    @classmethod
    def parse(cls, r: Reply) -> Rays:
        left, right = r.integers("primary_by_eye", 2)
        tiers = r.maybe_obj("primary_by_tier")
        by_tier = {} if tiers is None else {k: tiers.integer(k) for k in tiers.obj}
        return cls(
            primary=r.integer("primary"),
            primary_by_eye=(left, right),
            primary_by_tier=by_tier,
            shadow=r.integer("shadow"),
            reflection=r.integer("reflection"),
        )


@dataclass(frozen=True)
class Frame:
    """A frame object (``frames``, ``stats.last_frame``)."""

    index: int
    t: float
    mode: str
    chroma: str
    rendered: bool
    rays: Rays
    pixels_reconstructed: int
    gpu_ms: float | None  # None: not measurable here (no GPU timer on llvmpipe)
    wall_ms: float
    prediction_s: float
    governor: Governor | None
    temporal: Temporal | None = None

    @classmethod
    def parse(cls, r: Reply) -> Frame:
        rays = r.maybe_obj("rays")
        if rays is None:
            raise ReplyError(f"riftd's {r.what} reply has no 'rays'")
        return cls(
            index=r.integer("index"),
            t=r.number("t"),
            mode=r.text("mode"),
            chroma=r.text("chroma"),
            rendered=r.flag("rendered", False),
            rays=Rays.parse(rays),
            pixels_reconstructed=r.integer("pixels_reconstructed"),
            gpu_ms=r.maybe_number("gpu_ms"),
            wall_ms=r.number("wall_ms"),
            prediction_s=r.number("prediction_s"),
            governor=Governor.maybe(r.maybe_obj("governor")),
            temporal=Temporal.maybe(r.maybe_obj("temporal")),
        )


def frames(value: object) -> list[Frame]:
    """The ``frames`` reply."""
    return [Frame.parse(r) for r in objects(value, "frames")]


@dataclass(frozen=True)
class Stats:
    """The ``stats`` reply: frames, rate, rays, the governor and the latency figures."""

    frames: int
    fps: float
    target_fps: object  # a number of Hz or "max"
    skipped_frames: int
    rays_total: int
    last_frame: Frame | None
    governor: Governor | None
    latency: JsonObject | None

    @classmethod
    def parse(cls, value: object) -> Stats:
        r = Reply.of(value, "stats")
        last = r.maybe_obj("last_frame")
        latency = r.maybe_obj("latency")
        return cls(
            frames=r.integer("frames"),
            fps=r.number("fps"),
            target_fps=r.raw("target_fps"),
            skipped_frames=r.integer("skipped_frames", 0),
            rays_total=r.integer("rays_total"),
            last_frame=None if last is None else Frame.parse(last),
            governor=Governor.maybe(r.maybe_obj("governor")),
            latency=None if latency is None else latency.obj,
        )


@dataclass(frozen=True)
class Pose:
    """The ``pose`` reply: device time, orientation (w, x, y, z), angular velocity (rad/s)."""

    t: float
    q: tuple[float, float, float, float]
    angular_velocity: tuple[float, float, float]

    @classmethod
    def parse(cls, value: object) -> Pose:
        r = Reply.of(value, "pose")
        w, x, y, z = r.numbers("q", 4)
        wx, wy, wz = r.numbers("angular_velocity", 3)
        return cls(t=r.number("t"), q=(w, x, y, z), angular_velocity=(wx, wy, wz))
