"""Motion profiles (``configs/hil/*.toml``): what the rig does during ``riftd hil``, validated with
file:line:key errors and checked against the rig's limits before anything moves.

    [profile]
    name = "sweep-60s"
    accel_dps2 = 2000          # the acceleration the profile was designed for (checked against the rig)
    [rig]                      # the rig's own limits and wiring (soft limits riftd enforces itself)
    range_deg = { yaw = [-90, 90], pitch = [-45, 45], roll = [-45, 45] }
    axes = { yaw = "X", pitch = "Y", roll = "Z" }
    signs = { yaw = 1, pitch = 1, roll = 1 }
    poll_hz = 20
    start = "zero"             # "zero": where the rig stands is 0; "keep": its work origin; "home": $H first
    max_rate_dps = 600         # optional caps below the firmware's (a servo rig has no other source)
    max_accel_dps2 = 2000
    [latency]
    trigger = "motion"          # "motion": the patch turns white when |rate| crosses threshold_dps; "timer"
    threshold_dps = 60
    period_s = 0.5              # for "timer"
    [[step]]                    # kinds: rest, move, sweep, sine, flick
    kind = "sine"
    axis = "pitch"
    amplitude_deg = 20
    freq_hz = 0.5
    cycles = 3

A step becomes legs: (target (yaw, pitch, roll), rate deg/s, duration s) sent in order; a sine is cut
into ``SINE_DT_S`` legs whose rates follow the derivative.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from riftd.drivers.rig import AXES, STALL_S, AxisLimits

SINE_DT_S = 0.04  # leg length of a streamed sinusoid: 25 legs per second keep Grbl's planner fed
#: Bounds on a profile, checked before it is parsed or expanded (nothing is allocated per step first):
MAX_PROFILE_BYTES = 1 << 20  # the bundled one is 3 kB
MAX_STEPS = 1000
MAX_LEGS = 100_000  # 40 ms sine legs: over an hour of streaming
MAX_DURATION_S = 4 * 3600.0
KINDS = {
    "rest": {"seconds"},
    "move": {"to", "rate_dps"},
    "sweep": {"axis", "from", "to", "rate_dps"},
    "sine": {"axis", "amplitude_deg", "freq_hz", "cycles"},
    "flick": {"axis", "amplitude_deg", "rate_dps"},
}
OPTIONAL = {"name", "center_deg", "repeat"}


class ProfileError(ValueError):
    """A refused profile: ``str()`` is 'file:line: key: reason'."""


@dataclass(frozen=True)
class Leg:
    target: tuple[float, float, float]
    rate_dps: float  # commanded path rate
    duration_s: float  # planned time (constant rate; the rig's acceleration makes it a little longer)


@dataclass
class Step:
    index: int
    kind: str
    name: str
    line: int | None
    params: dict[str, Any]
    legs: list[Leg] = field(default_factory=list)
    rest_s: float = 0.0


@dataclass(frozen=True)
class LatencyTrigger:
    """``[latency]``: when the probe patch turns white, for how many frames."""

    trigger: str = "motion"  # "motion": |rate| crosses threshold_dps (re-armed below half); "timer"
    threshold_dps: float = 60.0
    period_s: float = 0.5  # for "timer"
    white_frames: float = 8.0

    def as_dict(self) -> dict[str, object]:
        return {
            "trigger": self.trigger,
            "threshold_dps": self.threshold_dps,
            "period_s": self.period_s,
            "white_frames": self.white_frames,
        }


@dataclass
class Profile:
    path: str
    name: str
    steps: list[Step]
    range_deg: tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
    axes: tuple[str, str, str]
    signs: tuple[float, float, float]
    poll_hz: float
    accel_dps2: float | None
    latency: LatencyTrigger
    max_rate_dps: float | None = None  # caps from the rig config (a servo rig's only source)
    max_accel_dps2: float | None = None
    start: str = "zero"  # before the first step: zero the rig where it is, keep its origin, or home it
    stall_s: float = STALL_S  # a wait for the rig gives up after this long without progress

    @property
    def duration_s(self) -> float:
        return sum(s.rest_s + sum(leg.duration_s for leg in s.legs) for s in self.steps)


def _lines(text: str) -> tuple[dict[str, int], list[int]]:
    """Line numbers of [section] headers and of each [[step]] table."""
    sections, steps = {}, []
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if line.startswith("[[step]]"):
            steps.append(n)
        elif m := re.match(r"^\[([\w.]+)\]", line):
            sections[m.group(1)] = n
    return sections, steps


def _key_line(text: str, start: int | None, key: str) -> int | None:
    """Line of ``key =`` in the table whose header is on line ``start`` (1-based); the header's line if
    the key is not written there (a missing key)."""
    if start is None:
        return None
    lines = text.splitlines()
    for n in range(start, len(lines)):
        s = lines[n].strip()
        if s.startswith("["):
            break
        if re.match(rf"^{re.escape(key)}\s*=", s):
            return n + 1
    return start


def _num(v: Any, where: str, lo: float = -math.inf, hi: float = math.inf, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"{where}: expected a finite number, got {v!r}")
    if positive and not v > 0:
        raise ValueError(f"{where}: must be > 0, got {v!r}")
    if not lo <= v <= hi:
        raise ValueError(f"{where}: must be within [{lo:g}, {hi:g}], got {v!r}")
    return float(v)


class _Source:
    """The profile's text, for errors that name file:line: key."""

    def __init__(self, path: Path, text: str):
        self.path, self.text = path, text
        self.sections, self.step_lines = _lines(text)

    def err(self, section: str | None, key: str, reason: str, line: int | None = None) -> ProfileError:
        parts = key.split(".")
        name = parts[1] if len(parts) > 1 else parts[0]
        ln = line if line is not None else _key_line(self.text, self.sections.get(section or ""), name)
        return ProfileError(f"{self.path}:{ln if ln else '?'}: {key}: {reason}")

    def step_err(self, i: int, key: str, reason: str) -> ProfileError:
        line = self.step_lines[i] if i < len(self.step_lines) else None
        return ProfileError(
            f"{self.path}:{_key_line(self.text, line, key) or '?'}: step[{i + 1}].{key}: {reason}"
        )

    def number(
        self,
        section: str,
        key: str,
        v: object,
        lo: float = -math.inf,
        hi: float = math.inf,
        positive: bool = False,
    ) -> float:
        """``_num`` with its error as file:line: section.key: reason."""
        try:
            return _num(v, f"{section}.{key}", lo, hi, positive)
        except ValueError as exc:
            raise self.err(section, f"{section}.{key}", str(exc).split(": ", 1)[1]) from None


@dataclass(frozen=True)
class _RigTable:
    range_deg: tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
    axes: tuple[str, str, str]
    signs: tuple[float, float, float]
    poll_hz: float
    max_rate_dps: float | None
    max_accel_dps2: float | None
    start: str
    stall_s: float


def _table(src: _Source, doc: dict[str, object], name: str) -> dict[str, object]:
    t = doc.get(name, {})
    if not isinstance(t, dict):
        raise src.err(None, name, f"expected a table [{name}], got {t!r}", 1)
    return t


def _read_bounded(path: Path) -> str:
    """The profile's text, refused past ``MAX_PROFILE_BYTES`` before it is read whole."""
    try:
        with path.open("rb") as f:
            data = f.read(MAX_PROFILE_BYTES + 1)
    except OSError as exc:
        raise ProfileError(f"{path}: cannot read profile: {exc.strerror or exc}") from None
    if len(data) > MAX_PROFILE_BYTES:
        raise ProfileError(
            f"{path}:1: profile is over {MAX_PROFILE_BYTES >> 10} KiB (the limit); "
            f"a profile holds at most {MAX_STEPS} steps"
        )
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProfileError(f"{path}: not UTF-8 text: {exc}") from None


def load_profile(path: str | Path) -> Profile:
    path = Path(path)
    text = _read_bounded(path)
    src = _Source(path, text)
    if len(src.step_lines) > MAX_STEPS:  # counted on the text, before TOML builds a table per step
        raise ProfileError(
            f"{path}:{src.step_lines[MAX_STEPS]}: step[{MAX_STEPS + 1}]: a profile holds at most "
            f"{MAX_STEPS} steps (this one has {len(src.step_lines)})"
        )
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{path}: not valid TOML: {exc}") from None
    _check_keys(src, doc)
    prof = _table(src, doc, "profile")
    name = str(prof.get("name", path.stem))
    accel = (
        None
        if "accel_dps2" not in prof
        else src.number("profile", "accel_dps2", prof["accel_dps2"], positive=True)
    )
    rig = _rig_table(src, _table(src, doc, "rig"))
    latency = _latency(src, _table(src, doc, "latency"))
    profile = Profile(
        str(path),
        name,
        _steps(src, doc.get("step", [])),
        rig.range_deg,
        rig.axes,
        rig.signs,
        rig.poll_hz,
        accel,
        latency,
        max_rate_dps=rig.max_rate_dps,
        max_accel_dps2=rig.max_accel_dps2,
        start=rig.start,
        stall_s=rig.stall_s,
    )
    _check_range(profile)
    return profile


def _check_keys(src: _Source, doc: dict[str, object]) -> None:
    unknown = set(doc) - {"profile", "rig", "latency", "step"}
    if unknown:
        raise src.err(None, sorted(unknown)[0], "unknown section (known: profile, rig, latency, step)", 1)
    for sec, known in (
        ("profile", {"name", "accel_dps2", "description"}),
        (
            "rig",
            {"range_deg", "axes", "signs", "poll_hz", "start", "max_rate_dps", "max_accel_dps2", "stall_s"},
        ),
        ("latency", {"trigger", "threshold_dps", "period_s", "white_frames"}),
    ):
        for k in _table(src, doc, sec):
            if k not in known:
                raise src.err(sec, f"{sec}.{k}", f"unknown key (known: {', '.join(sorted(known))})")


def _rig_table(src: _Source, rig: dict[str, object]) -> _RigTable:
    rng = []
    raw_rng = rig.get("range_deg", {})
    for a in AXES:
        v = raw_rng.get(a, [-45, 45]) if isinstance(raw_rng, dict) else None
        if not (
            isinstance(v, list) and len(v) == 2 and all(isinstance(x, int | float) for x in v) and v[0] < v[1]
        ):
            raise src.err(
                "rig", f"rig.range_deg.{a}", f"expected [low, high] degrees with low < high, got {v!r}"
            )
        rng.append((float(v[0]), float(v[1])))
    axes_raw, signs_raw = rig.get("axes", {}), rig.get("signs", {})
    for key, table in (("axes", axes_raw), ("signs", signs_raw)):
        if not isinstance(table, dict):
            raise src.err(
                "rig",
                f"rig.{key}",
                f"expected a table {{ yaw = ..., pitch = ..., roll = ... }}, got {table!r}",
            )
    axes_map = axes_raw if isinstance(axes_raw, dict) else {}
    signs_map = signs_raw if isinstance(signs_raw, dict) else {}
    axes = tuple(str(axes_map.get(a, "XYZ"[i])).upper() for i, a in enumerate(AXES))
    if len(set(axes)) != 3 or not all(x in ("X", "Y", "Z", "A", "B", "C") for x in axes):
        raise src.err("rig", "rig.axes", f"three different axis letters expected, got {axes}")
    signs = []
    for a in AXES:
        s = signs_map.get(a, 1)
        if s not in (1, -1):
            raise src.err("rig", f"rig.signs.{a}", f"must be 1 or -1, got {s!r}")
        signs.append(float(s))
    poll_hz = src.number("rig", "poll_hz", rig.get("poll_hz", 20), 10, 200)
    stall_s = src.number("rig", "stall_s", rig.get("stall_s", STALL_S), 0.5, 60)
    caps = {
        k: None if k not in rig else src.number("rig", k, rig[k], positive=True)
        for k in ("max_rate_dps", "max_accel_dps2")
    }
    start = rig.get("start", "zero")
    if start not in ("zero", "keep", "home"):
        raise src.err(
            "rig", "rig.start", f"must be 'zero' (current position is 0), 'keep' or 'home', got {start!r}"
        )
    return _RigTable(
        (rng[0], rng[1], rng[2]),
        (axes[0], axes[1], axes[2]),
        (signs[0], signs[1], signs[2]),
        poll_hz,
        caps["max_rate_dps"],
        caps["max_accel_dps2"],
        str(start),
        stall_s,
    )


def _latency(src: _Source, lat: dict[str, object]) -> LatencyTrigger:
    trigger = lat.get("trigger", "motion")
    if trigger not in ("motion", "timer"):
        raise src.err("latency", "latency.trigger", f"must be 'motion' or 'timer', got {trigger!r}")
    default = LatencyTrigger()
    num = {
        k: src.number("latency", k, lat.get(k, getattr(default, k)), lo, hi)
        for k, lo, hi in (("threshold_dps", 1, 2000), ("period_s", 0.05, 60), ("white_frames", 1, 750))
    }
    return LatencyTrigger(str(trigger), num["threshold_dps"], num["period_s"], num["white_frames"])


def _steps(src: _Source, raw_steps: object) -> list[Step]:
    if not isinstance(raw_steps, list) or not raw_steps:
        raise src.err(None, "step", "a profile needs at least one [[step]]", 1)
    steps: list[Step] = []
    pos = (0.0, 0.0, 0.0)
    legs = 0
    duration = 0.0
    for i, st in enumerate(raw_steps):
        line = src.step_lines[i] if i < len(src.step_lines) else None
        if not isinstance(st, dict):
            raise src.step_err(i, "kind", f"expected a [[step]] table, got {st!r}")
        kind = st.get("kind")
        if kind not in KINDS:
            raise src.step_err(i, "kind", f"must be one of {', '.join(KINDS)}, got {kind!r}")
        for k in sorted(KINDS[kind]):
            if k not in st:
                raise src.step_err(i, k, f"missing (a {kind} step needs {', '.join(sorted(KINDS[kind]))})")
        for k in st:
            if k not in KINDS[kind] | OPTIONAL | {"kind"}:
                raise src.step_err(i, k, f"unknown key for a {kind} step")
        step = Step(i + 1, kind, str(st.get("name", f"{kind}-{i + 1}")), line, dict(st))
        try:
            pos = _expand(step, pos, MAX_LEGS - legs)
        except ValueError as exc:
            key, _, reason = str(exc).partition(": ")
            raise src.step_err(i, key, reason) from None
        legs += len(step.legs)
        duration += step.rest_s + sum(leg.duration_s for leg in step.legs)
        if duration > MAX_DURATION_S:
            raise src.step_err(
                i, "kind", f"the profile's planned time passes {MAX_DURATION_S / 3600:g} h (the limit) here"
            )
        steps.append(step)
    return steps


def _axis(step: Step) -> int:
    a = step.params["axis"]
    if a not in AXES:
        raise ValueError(f"axis: must be one of {', '.join(AXES)}, got {a!r}")
    return AXES.index(a)


def _with(pos: tuple[float, float, float], i: int, v: float) -> tuple[float, float, float]:
    p = list(pos)
    p[i] = v
    return (p[0], p[1], p[2])


def _leg(frm: tuple[float, float, float], to: tuple[float, float, float], rate: float) -> Leg:
    return Leg(to, rate, math.dist(frm, to) / rate)


def _expand(step: Step, pos: tuple[float, float, float], legs_left: int) -> tuple[float, float, float]:
    """Cut a step into legs; ``legs_left`` of the profile's ``MAX_LEGS`` remain (checked before the
    legs are built)."""
    p = step.params
    repeat = int(_num(p.get("repeat", 1), "repeat", 1, 1000))
    if step.kind in ("sweep", "flick") and 2 * repeat + 1 > legs_left:
        raise ValueError(f"repeat: the profile would pass {MAX_LEGS} moves (the limit)")
    if step.kind == "rest":
        step.rest_s = _num(p["seconds"], "seconds", 0, 3600, positive=True)
        return pos
    if step.kind == "move":
        to = p["to"]
        if not (isinstance(to, list) and len(to) == 3):
            raise ValueError(f"to: expected [yaw, pitch, roll] degrees, got {to!r}")
        tgt = (_num(to[0], "to"), _num(to[1], "to"), _num(to[2], "to"))
        rate = _num(p["rate_dps"], "rate_dps", positive=True)
        step.legs = [_leg(pos, tgt, rate)]
        return tgt
    i = _axis(step)
    if step.kind == "sweep":
        rate = _num(p["rate_dps"], "rate_dps", positive=True)
        a, b = _with(pos, i, _num(p["from"], "from")), _with(pos, i, _num(p["to"], "to"))
        legs = [_leg(pos, a, rate)]
        for _ in range(repeat):
            legs += [_leg(a, b, rate), _leg(b, a, rate)]
        step.legs = legs[:-1] if repeat >= 1 else legs
        return step.legs[-1].target
    if step.kind == "flick":
        rate = _num(p["rate_dps"], "rate_dps", positive=True)
        amp = _num(p["amplitude_deg"], "amplitude_deg")
        out = _with(pos, i, pos[i] + amp)
        step.legs = [leg for _ in range(repeat) for leg in (_leg(pos, out, rate), _leg(out, pos, rate))]
        return pos
    # sine: x(t) = c + A sin(2 pi f t), streamed as legs of SINE_DT_S
    amp = _num(p["amplitude_deg"], "amplitude_deg", positive=True)
    f = _num(p["freq_hz"], "freq_hz", 0.01, 20, positive=True)
    cycles = _num(p["cycles"], "cycles", positive=True)
    c = _num(p.get("center_deg", pos[i]), "center_deg")
    if cycles / f > MAX_DURATION_S:
        raise ValueError(
            f"cycles: {cycles:g} cycles at {f:g} Hz last over the {MAX_DURATION_S / 3600:g} h limit"
        )
    n = max(2, math.ceil(cycles / f / SINE_DT_S))
    if n + 1 > legs_left:
        raise ValueError(f"cycles: the profile would pass {MAX_LEGS} moves (the limit) with {n} sine legs")
    dt = cycles / f / n
    legs, prev = [], pos
    if abs(pos[i] - c) > 1e-9:
        legs.append(_leg(pos, _with(pos, i, c), max(30.0, 2 * math.pi * f * amp)))
        prev = _with(pos, i, c)
    for k in range(1, n + 1):
        tgt = _with(prev, i, c + amp * math.sin(2 * math.pi * f * k * dt))
        d = math.dist(prev, tgt)
        legs.append(Leg(tgt, max(d / dt, 1.0), dt))
        prev = tgt
    step.legs = legs
    step.params["peak_accel_dps2"] = (2 * math.pi * f) ** 2 * amp
    return prev


def _check_range(profile: Profile) -> None:
    for step in profile.steps:
        for leg in step.legs:
            for a, v, (lo, hi) in zip(AXES, leg.target, profile.range_deg, strict=True):
                if not lo - 1e-9 <= v <= hi + 1e-9:
                    raise ProfileError(
                        f"{profile.path}:{step.line or '?'}: step[{step.index}] ({step.name}): {a} reaches "
                        f"{v:.1f} deg, outside rig.range_deg.{a} [{lo:g}, {hi:g}]"
                    )


def check_against_rig(
    profile: Profile,
    limits: tuple[AxisLimits, AxisLimits, AxisLimits],
    travel_deg: tuple[float, ...] | None = None,
) -> None:
    """Refuse a profile the rig cannot follow, naming the step and the rig setting."""
    prev = (0.0, 0.0, 0.0)
    for step in profile.steps:
        where = f"{profile.path}:{step.line or '?'}: step[{step.index}] ({step.name})"
        for leg in step.legs:
            d = math.dist(prev, leg.target)
            for i, a in enumerate(AXES):
                axis_rate = leg.rate_dps * abs(leg.target[i] - prev[i]) / d if d > 0 else 0.0
                if axis_rate > limits[i].max_rate_dps * (1 + 1e-6):
                    raise ProfileError(
                        f"{where} needs {axis_rate:.0f} deg/s on {a} but the rig allows "
                        f"{limits[i].max_rate_dps:.0f} deg/s ({limits[i].rate_source})"
                    )
            prev = leg.target
        need_acc = step.params.get("peak_accel_dps2")
        if need_acc is not None:
            i = _axis(step)
            if need_acc > limits[i].max_accel_dps2 * (1 + 1e-6):
                raise ProfileError(
                    f"{where} needs {need_acc:.0f} deg/s^2 on {AXES[i]} but the rig allows "
                    f"{limits[i].max_accel_dps2:.0f} deg/s^2 ({limits[i].accel_source})"
                )
    if profile.accel_dps2 is not None:
        for i, a in enumerate(AXES):
            if profile.accel_dps2 > limits[i].max_accel_dps2 * (1 + 1e-6):
                raise ProfileError(
                    f"{profile.path}: profile.accel_dps2 = {profile.accel_dps2:g} deg/s^2 but the rig allows "
                    f"{limits[i].max_accel_dps2:g} on {a} ({limits[i].accel_source})"
                )
    if travel_deg is not None:
        for i, a in enumerate(AXES):
            lo, hi = profile.range_deg[i]
            if hi - lo > travel_deg[i] + 1e-9:
                raise ProfileError(
                    f"{profile.path}: rig.range_deg.{a} spans {hi - lo:g} deg but the rig's soft limits ($20=1) "
                    f"allow a travel of {travel_deg[i]:g} deg on that axis ($130-$132)"
                )
