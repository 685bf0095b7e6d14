"""Frame-time governor: keep each frame inside a time budget by leaving out what the frame needs least.

A VR runtime keeps its frame rate by spending fewer rays, not by dropping frames. The governor walks a
*ladder* of cheaper settings built from the configured ones, in the order that costs the least image
quality first (docs/realtime.md):

1. foveation strength / adaptive tiers: the ring radii shrink, so more of the periphery is traced on
   the coarse 2x2 and 4x4 lattices (adaptive and foveated modes only);
2. density, rays per panel pixel: direct modes trace at most one ray per 2x2 then 4x4 block
   (``RenderSettings.min_spacing``), conventional renders a smaller eye buffer;
3. chroma: rgb (three rays per pixel) -> resample -> off;
4. render scale (direct modes; dynamic resolution): the frame is traced and reconstructed on a
   half-resolution grid and upscaled (``RenderSettings.scale``), first at the same rays per display pixel
   (the per-pixel passes cost a quarter), then with its lattice coarsened again.

Matched mode (render/matched.py) scales its quality knob instead of steps 1 and 2 (MATCHED_QUALITY_SCALES,
each rung costed from the analytic ray count), then chroma, then the same scales at render scale 2.

Temporal accumulation (``render.temporal``; full mode, or the sampled modes' gap filling): rung 0
accumulates, the first step down is the same settings without it, no other rung accumulates, and a
return to rung 0 starts a new history (reset reason "governor").

It never goes below a configured floor (``render.floor_density``, ``render.floor_chroma``,
``render.floor_scale``) and says so (``at_floor``, one log line) when even the floor is over budget.

Hysteresis, so it does not oscillate: it steps down as soon as the smoothed frame time is over budget
(jumping several rungs when far over, estimated from each rung's relative cost), but steps up only after
``settle_frames`` frames, only while the frame time is under ``up_margin`` x budget, and never onto a
rung it measured over budget in the last ``retry_frames`` frames; each failed try of a rung doubles that
wait (up to ``MAX_BACKOFF`` times). It climbs straight to the best rung the estimate says fits (each rung
skipped is a shader variant not compiled), else probes one rung up now and then.

A changed configuration gets a new ladder, started at the rung that the last one's measured cost per
unit of ``rel_cost`` says fits (``prior_ms_per_cost``): a mode switch costs no full-settings frame.

Pure logic, no GL: the render adapter (riftd/daemon/render_process.py) feeds it measured frame times,
applies its choice, and tells it what the raycaster accepts (``RaycasterLimits``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import Field, asdict, dataclass, replace
from typing import ClassVar, Generic, Protocol, TypeVar

from riftd.core.contracts import GovernorChoice, GovernorReport

log = logging.getLogger("riftd.daemon.governor")

CHROMA_ORDER = ("rgb", "resample", "off")  # most to least expensive
#: Tier-radius scale factors, configured rings first (1.0). Not down to 0: rings of radius 0 put every
#: block on the coarsest lattice, which the density steps (min_spacing 2, then 4) reach more gently.
TIER_SCALES = (1.0, 0.75, 0.5, 0.25)
#: Direct modes: finest lattice spacing traced (1 ray per spacing x spacing pixels).
DIRECT_SPACINGS = (1, 2, 4)
#: Conventional mode: each density rung is this fraction of the previous one.
CONVENTIONAL_DENSITY_STEP = 0.8
#: Rays per pixel of each chroma mode relative to one green ray (rgb traces a ray per channel).
CHROMA_RAYS = {"rgb": 3.0, "resample": 1.0, "off": 1.0}
#: Direct modes: share of a one-ray-per-pixel frame spent in the per-display-pixel passes
#: (reconstruction, tonemap, output), which scale with the grid's pixels rather than with the rays; only
#: orders the jumps (measured on llvmpipe: about a third at one ray per 4x4 block).
PIXEL_PASS_SHARE = 0.25
#: Per-display-pixel work of each chroma mode relative to off: resample adds the resolve pass, which
#: reads R and B at their source points (several times a reconstruction pass on llvmpipe).
CHROMA_PIXEL_PASSES = {"rgb": 1.0, "resample": 3.0, "off": 1.0}
#: A rung that failed repeatedly is retried at most every MAX_BACKOFF x retry_frames frames.
MAX_BACKOFF = 16
#: Frame time of a temporal accumulation frame relative to the same frame without it: 897 / 719 ms CPU
#: (direct panel resample, spheres, llvmpipe; docs/performance.md, "Temporal accumulation against the
#: filtered reference"). Only orders the jumps.
TEMPORAL_COST = 1.25
#: The chroma modes temporal accumulation takes (RenderSettings.can_accumulate).
TEMPORAL_CHROMAS = ("off", "resample")
DIRECT_MODES = ("full", "adaptive", "foveated")
SAMPLED_MODES = ("adaptive", "foveated")
#: Modes whose history fills their untraced pixels (RenderSettings.can_fill_gaps; 1.29-1.50x in CPU).
FILLING_MODES = ("adaptive", "foveated", "matched")
#: Matched mode's rungs: scales of its quality knob (the required samples per pixel), configured first.
MATCHED_QUALITY_SCALES = (1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125)
#: matched_rays(quality_scale, render_scale) -> rays per display pixel (analytic, render/matched.py).
MatchedRays = Callable[[float, int], float]


@dataclass(frozen=True)
class Rung:
    """One set of governed settings. ``rel_cost`` is an estimate of its frame time relative to the
    configured settings (ray fraction), used only to decide how far to jump; measurements decide the rest."""

    tier_scale: float  # the configured ring radii's (1 = as configured, 0 = all coarse) or matched quality's
    density: float  # rays per panel pixel (direct) or eye-buffer density (conventional)
    chroma: str
    rel_cost: float
    scale: int = 1  # render scale (direct modes): display pixels per traced grid pixel and axis
    temporal: bool = False  # accumulates (full mode at one ray per pixel or a sampled mode's rung 0, scale 1)

    def as_dict(self) -> dict[str, float | str | int]:
        return asdict(self)


@dataclass(frozen=True)
class RaycasterLimits:
    """What the raycaster accepts (``riftd.render.raycaster``: DENSITY_RANGE, RENDER_SCALES); the render
    adapter passes them in, so that this module stays free of GL."""

    density_range: tuple[float, float]  # conventional eye-buffer density, lowest and highest
    render_scales: tuple[int, ...]  # render scales of the direct modes
    #: matched mode's rays per display pixel from a ``[sampling]`` table (render/matched.py ray_model)
    ray_model: Callable[[Mapping[str, object]], MatchedRays] | None = None


@dataclass(frozen=True)
class Floor:
    """The cheapest settings the governor may choose."""

    density: float = 1.0 / 64.0  # direct: one ray per 4x4 block of the scale-2 grid; conventional: the
    # eye buffer at this density (never below the raycaster's lowest density)
    chroma: str = "off"
    tier_scale: float = 0.25
    scale: int = 2  # the largest render scale (1: never trace below the display's resolution)


def _tier_ray_fraction(scale: float) -> float:
    """Rough ray fraction of the adaptive tiers at a radius scale: the 1x1 disc's share of the panel
    grows with the radius squared; the rest is traced at 1/4 and 1/16. Only orders the jumps."""
    disc = min(1.0, 0.4 * scale * scale)
    ring = min(1.0 - disc, 0.3 * scale * scale)
    return disc + ring / 4.0 + (1.0 - disc - ring) / 16.0


def build_ladder(
    mode: str,
    chroma: str,
    density: float,
    floor: Floor | None = None,
    *,
    limits: RaycasterLimits,
    temporal: bool = False,
    matched_rays: MatchedRays | None = None,
) -> tuple[Rung, ...]:
    """Rungs from the configured settings (rung 0) to the floor, cheapest last; see the module docstring
    for the order. No rung is dearer (by its estimate) than the one before, and none is outside
    ``limits``. ``temporal``: the configured settings accumulate (only where they can: see
    ``with_temporal``). ``matched_rays``: matched mode's analytic rays per display pixel (required there)."""
    floor = floor or Floor()
    if chroma not in CHROMA_ORDER:
        raise ValueError(f"governor: unknown chroma {chroma!r}; expected one of {CHROMA_ORDER}")
    if floor.chroma not in CHROMA_ORDER:
        raise ValueError(f"governor: unknown floor chroma {floor.chroma!r}; expected one of {CHROMA_ORDER}")
    if mode == "matched":
        if matched_rays is None:
            raise ValueError("governor: matched mode needs its ray count (matched_rays)")
        ladder = _matched_ladder(chroma, floor, matched_rays)
        return with_temporal(ladder, mode) if temporal else ladder
    if not (math.isfinite(density) and density > 0):
        raise ValueError(f"governor: density must be a positive number, got {density!r}")
    scales = [s for s in TIER_SCALES if s >= floor.tier_scale] if mode in SAMPLED_MODES else [1.0]
    if floor.scale not in limits.render_scales:
        raise ValueError(f"governor: floor scale must be one of {limits.render_scales}, got {floor.scale!r}")
    if mode in DIRECT_MODES:
        # the configured density of a direct mode is one ray per pixel: the lattice is what can drop
        densities = [1.0 / (s * s) for s in DIRECT_SPACINGS if 1.0 / (s * s) >= floor.density - 1e-12]
    else:
        densities = [density]
        # never below what the raycaster accepts, whatever the configured floor says
        lowest = max(floor.density, limits.density_range[0])
        while densities[-1] * CONVENTIONAL_DENSITY_STEP >= lowest - 1e-12:
            densities.append(densities[-1] * CONVENTIONAL_DENSITY_STEP)
    start = CHROMA_ORDER.index(chroma)
    stop = max(start, CHROMA_ORDER.index(floor.chroma))
    chromas = list(CHROMA_ORDER[start : stop + 1])
    base_density = densities[0]

    def cost(scale: float, d: float, c: str, grid: int = 1) -> float:
        tier = _tier_ray_fraction(scale) / _tier_ray_fraction(1.0) if mode in SAMPLED_MODES else 1.0
        # direct: density is already rays per pixel; conventional: it scales each eye-buffer axis
        rel_d = d / base_density if mode in DIRECT_MODES else (d / base_density) ** 2
        rays = tier * rel_d * CHROMA_RAYS[c] / CHROMA_RAYS[chroma]
        if mode not in DIRECT_MODES:
            return rays
        pixels = CHROMA_PIXEL_PASSES[c] / CHROMA_PIXEL_PASSES[chroma] / (grid * grid)
        return (1.0 - PIXEL_PASS_SHARE) * rays + PIXEL_PASS_SHARE * pixels

    rungs = [Rung(s, densities[0], chromas[0], cost(s, densities[0], chromas[0])) for s in scales]
    last_scale = scales[-1]
    rungs += [Rung(last_scale, d, chromas[0], cost(last_scale, d, chromas[0])) for d in densities[1:]]
    rungs += [Rung(last_scale, densities[-1], c, cost(last_scale, densities[-1], c)) for c in chromas[1:]]
    if mode in DIRECT_MODES and floor.scale > 1:
        # the half-resolution grid's lattices, from the density reached so far down to the floor (a grid
        # ray at spacing k stands for (k scale)^2 display pixels)
        c = chromas[-1]
        grid = floor.scale
        for k in DIRECT_SPACINGS:
            d = 1.0 / (k * grid) ** 2
            if floor.density - 1e-12 <= d <= densities[-1] + 1e-12:
                rungs.append(Rung(last_scale, d, c, cost(last_scale, d, c, grid), scale=grid))
    kept = _no_dearer(rungs)
    return with_temporal(kept, mode) if temporal else kept


def _no_dearer(rungs: list[Rung]) -> tuple[Rung, ...]:
    """``rungs`` less each the estimate finds dearer than the one before (resample at a sparse lattice)."""
    kept = [rungs[0]]
    for r in rungs[1:]:
        if r.rel_cost <= kept[-1].rel_cost:
            kept.append(r)
    return tuple(kept)


def _matched_ladder(chroma: str, floor: Floor, rays: MatchedRays) -> tuple[Rung, ...]:
    """Matched mode: the quality knob's scales (MATCHED_QUALITY_SCALES) down to the floor's rays per
    display pixel, then chroma, then the half-resolution grid at the same scales; each rung's cost from
    the analytic ray count (``rays``), mixed with the per-pixel passes as for the other direct modes."""
    base = rays(1.0, 1)
    if not (math.isfinite(base) and base > 0):
        raise ValueError(f"governor: matched mode's ray count must be positive, got {base!r}")
    start = CHROMA_ORDER.index(chroma)
    chromas = list(CHROMA_ORDER[start : max(start, CHROMA_ORDER.index(floor.chroma)) + 1])

    def rung(q: float, c: str, grid: int) -> Rung:
        d = rays(q, grid)
        ray_cost = d / base * CHROMA_RAYS[c] / CHROMA_RAYS[chroma]
        pixels = CHROMA_PIXEL_PASSES[c] / CHROMA_PIXEL_PASSES[chroma] / (grid * grid)
        cost = (1.0 - PIXEL_PASS_SHARE) * ray_cost + PIXEL_PASS_SHARE * pixels
        return Rung(q, d, c, cost, scale=grid)

    def scales(grid: int) -> list[float]:  # the first always, then those above the floor
        return [q for q in MATCHED_QUALITY_SCALES if q == 1.0 or rays(q, grid) >= floor.density - 1e-12]

    rungs = [rung(q, chromas[0], 1) for q in scales(1)]
    rungs += [rung(rungs[-1].tier_scale, c, 1) for c in chromas[1:]]
    if floor.scale > 1:
        rungs += [rung(q, chromas[-1], floor.scale) for q in scales(floor.scale)]
    return _no_dearer(rungs)


def with_temporal(ladder: tuple[Rung, ...], mode: str) -> tuple[Rung, ...]:
    """``ladder`` with a temporal rung 0 where that can accumulate (full mode at one ray per pixel, or a
    sampled mode's configured rung: gap filling), the others' costs relative to it; else unchanged."""
    top = ladder[0]
    accumulates = (mode == "full" and top.density == 1.0) or (mode in FILLING_MODES and top.tier_scale == 1.0)
    if not (accumulates and top.scale == 1 and top.chroma in TEMPORAL_CHROMAS):
        return ladder
    rest = tuple(replace(r, rel_cost=r.rel_cost / TEMPORAL_COST) for r in ladder)
    return (replace(top, temporal=True), *rest)


@dataclass
class GovernorState:
    """What the governor reports (frame records, `stats`, `riftd watch`)."""

    budget_ms: float
    level: int
    levels: int
    choice: Rung
    frame_ms: float | None  # smoothed measured frame time
    headroom_ms: float | None  # budget - frame_ms (negative: over budget)
    at_floor: bool
    changes: int
    ignored: int = 0  # frame times that were not finite or negative (not used)


class Governor:
    """Chooses a rung of ``ladder`` from measured frame times; see the module docstring.

    ``smoothing``: weight of the newest frame in the running mean; ``settle_frames``: frames on a rung
    before it is judged (a frame over twice the budget is judged at once)."""

    def __init__(
        self,
        budget_ms: float,
        ladder: tuple[Rung, ...],
        *,
        smoothing: float = 0.5,
        settle_frames: int = 3,
        up_margin: float = 0.8,
        retry_frames: int = 150,
        start_level: int = 0,
    ):
        if not (math.isfinite(budget_ms) and budget_ms > 0):
            raise ValueError(f"governor: budget_ms must be > 0, got {budget_ms!r}")
        if not ladder:
            raise ValueError("governor: empty ladder")
        if not 0 < smoothing <= 1:
            raise ValueError(f"governor: smoothing must be in (0, 1], got {smoothing!r}")
        self.budget_ms = float(budget_ms)
        self.ladder = ladder
        self.smoothing = smoothing
        self.settle_frames = max(1, int(settle_frames))
        self.up_margin = up_margin
        self.retry_frames = retry_frames
        self.level = min(max(0, int(start_level)), len(ladder) - 1)
        self._smoothed: float | None = None
        self._ms_per_cost: float | None = None  # the newest judged frame time per unit of rel_cost
        self._since_change = 0
        self._frame = 0
        self._over_at: dict[int, int] = {}  # rung -> frame index it was last measured over budget
        self._last_probe = 0
        self._probing: int | None = None  # the rung last stepped up to, until it is judged
        self._backoff: dict[int, int] = {}  # rung -> multiplier of retry_frames after failed tries
        self.changes = 0
        self.ignored = 0
        self._floor_logged = False

    @property
    def rung(self) -> Rung:
        return self.ladder[self.level]

    @property
    def at_floor(self) -> bool:
        """On the cheapest rung and still over budget."""
        return (
            self.level == len(self.ladder) - 1
            and self._smoothed is not None
            and self._smoothed > self.budget_ms
        )

    def _estimate(self, level: int, measured: float) -> float:
        here = max(self.ladder[self.level].rel_cost, 1e-9)
        return measured * self.ladder[level].rel_cost / here

    def observe(self, frame_ms: float) -> Rung | None:
        """Feed one frame's measured time (ms); returns the new rung when the choice changes.

        The first frame on a new rung is not used: it pays for the new settings' shader compiles."""
        if isinstance(frame_ms, bool) or not isinstance(frame_ms, int | float) or not frame_ms >= 0:
            self.ignored += 1
            return None
        if not math.isfinite(frame_ms):
            self.ignored += 1
            return None
        self._frame += 1
        self._since_change += 1
        if self._since_change == 1 and self.changes:
            return None
        s = self._smoothed
        smoothed = frame_ms if s is None else s + self.smoothing * (frame_ms - s)
        self._smoothed = smoothed
        self._ms_per_cost = smoothed / max(self.rung.rel_cost, 1e-9)
        if smoothed > self.budget_ms:
            self._over_at[self.level] = self._frame
        far_over = smoothed > 2.0 * self.budget_ms
        if self._since_change < self.settle_frames and not far_over:
            return None
        new = self.level
        if smoothed > self.budget_ms:
            new = self.level + 1  # at least one rung down, further while the estimate is over budget
            while new < len(self.ladder) - 1 and self._estimate(new, smoothed) > self.budget_ms:
                new += 1
            new = min(new, len(self.ladder) - 1)
        elif self.level > 0 and smoothed <= self.up_margin * self.budget_ms:
            up = self.level - 1
            confident = self._fits(up, smoothed)
            probe_due = self._frame - self._last_probe >= self._wait(up)
            if not self._recently_over(up) and (confident or probe_due):
                new = up
                while (
                    confident
                    and new > 0
                    and not self._recently_over(new - 1)
                    and self._fits(new - 1, smoothed)
                ):
                    new -= 1
                self._probing = new
                if not confident:
                    self._last_probe = self._frame
        if new == self.level:
            self._log_floor()
            return None
        if new > self.level and self._probing == self.level:
            # the rung just stepped up to did not hold: wait twice as long before trying it again
            self._backoff[self.level] = min(MAX_BACKOFF, 2 * self._backoff.get(self.level, 1))
        self._probing = None if new > self.level else self._probing
        self.level = new
        self._since_change = 0
        self._smoothed = None  # a different rung is a different cost
        self.changes += 1
        if new < len(self.ladder) - 1:
            self._floor_logged = False
        return self.rung

    def _wait(self, level: int) -> int:
        """Frames before ``level`` may be tried again: retry_frames, doubled per failed try."""
        return self.retry_frames * self._backoff.get(level, 1)

    def _recently_over(self, level: int) -> bool:
        return self._frame - self._over_at.get(level, -(10**9)) <= self._wait(level)

    def _fits(self, level: int, smoothed: float) -> bool:
        """``level`` is estimated within the up margin, from the frame time measured on this rung."""
        return self._estimate(level, smoothed) <= self.up_margin * self.budget_ms

    def ms_per_cost(self) -> float | None:
        """The newest measured frame time per unit of ``rel_cost``, on whichever rung it was judged
        (None before the first judgement); kept across rung changes, which restart the smoothing."""
        return self._ms_per_cost

    def _log_floor(self) -> None:
        if self.at_floor and not self._floor_logged:
            self._floor_logged = True
            r = self.rung
            rings = f"rings at {r.tier_scale:.2g} of their radii, " if r.tier_scale < 1 else ""
            log.warning(
                "The render governor is at its floor (%sdensity %.3g, chroma %s, render scale %d) and "
                "frames still take %.1f ms, over the %.1f ms budget.",
                rings,
                r.density,
                r.chroma,
                r.scale,
                self._smoothed or 0.0,
                self.budget_ms,
            )

    def set_budget(self, budget_ms: float) -> None:
        if not (math.isfinite(budget_ms) and budget_ms > 0):
            raise ValueError(f"governor: budget_ms must be > 0, got {budget_ms!r}")
        self.budget_ms = float(budget_ms)
        self._over_at.clear()
        self._backoff.clear()

    def state(self) -> GovernorState:
        s = self._smoothed
        return GovernorState(
            budget_ms=self.budget_ms,
            level=self.level,
            levels=len(self.ladder),
            choice=self.rung,
            frame_ms=s,
            headroom_ms=None if s is None else self.budget_ms - s,
            at_floor=self.at_floor,
            changes=self.changes,
            ignored=self.ignored,
        )


# ------------------------------------------------------------------------ render settings adapter

DISPLAY_HZ = (
    75.0  # the DK2 panel's refresh (configs/riftd.toml [render] fps): the "display" budget at fps "max"
)


def budget_from_config(budget: str | float, fps: int | str) -> float:
    """``render.budget_ms``: a number of ms, or "display": the period of the target frame rate."""
    if budget == "display":
        hz = DISPLAY_HZ if fps == "max" else float(fps)
        return 1000.0 / hz
    return float(budget)


def min_spacing_for(density: float, scale: int = 1) -> int:
    """Direct modes: the lattice spacing whose rays per display pixel (1 / (spacing scale)^2) is closest
    to ``density`` on a grid of render scale ``scale``."""
    return min(DIRECT_SPACINGS, key=lambda s: abs(math.log(max(density, 1e-9) * (s * scale) ** 2)))


class GovernedSettings(Protocol):
    """The render settings the governor varies: ``riftd.render.raycaster.RenderSettings``, a frozen
    dataclass (each rung's settings are the configured ones with a few fields replaced)."""

    __dataclass_fields__: ClassVar[dict[str, Field[object]]]

    @property
    def mode(self) -> str: ...
    @property
    def chroma(self) -> str: ...
    @property
    def density(self) -> float: ...
    @property
    def tiers(self) -> tuple[float, float] | None: ...
    @property
    def fovea_deg(self) -> float | None: ...
    @property
    def falloff_deg(self) -> float | None: ...
    @property
    def min_spacing(self) -> int: ...
    @property
    def scale(self) -> int: ...
    @property
    def temporal(self) -> str: ...
    @property
    def quality(self) -> float | None: ...


SettingsT = TypeVar("SettingsT", bound=GovernedSettings)


def _sampling_float(sampling: Mapping[str, object], key: str) -> float:
    value = sampling[key]
    if not isinstance(value, int | float):
        raise ValueError(f"governor: the HMD config's [sampling] {key} is {value!r}, not a number")
    return float(value)


def _sampling_pair(sampling: Mapping[str, object], key: str) -> tuple[float, float]:
    value = sampling[key]
    if not (isinstance(value, list | tuple) and len(value) == 2):
        raise ValueError(f"governor: the HMD config's [sampling] {key} is {value!r}, not a pair")
    return (float(value[0]), float(value[1]))


def _quality(settings: GovernedSettings, sampling: Mapping[str, object]) -> float:
    """Matched mode's configured knob: the settings' quality, else the HMD config's."""
    return _sampling_float(sampling, "matched_quality") if settings.quality is None else settings.quality


class RenderGovernor(Generic[SettingsT]):
    """A Governor for one renderer: builds its ladder from the configured RenderSettings, and turns
    each chosen rung into the RenderSettings to render (``settings``). ``sampling``: the HMD config's
    ``[sampling]`` table (the rings that "hmd" in the config stands for)."""

    def __init__(
        self,
        base: SettingsT,
        sampling: Mapping[str, object],
        budget_ms: float,
        floor: Floor,
        prior_ms_per_cost: float | None = None,
        *,
        limits: RaycasterLimits,
    ):
        """``prior_ms_per_cost``: the previous governor's ``ms_per_cost()``; picks the starting rung."""
        self.base = base
        self.sampling = sampling
        rays = None
        if base.mode == "matched":
            if limits.ray_model is None:
                raise ValueError("governor: this raycaster has no matched mode (no ray model)")
            rays = limits.ray_model({**sampling, "matched_quality": _quality(base, sampling)})
        temporal = base.temporal != "off"
        ladder = build_ladder(
            base.mode, base.chroma, base.density, floor, limits=limits, temporal=temporal, matched_rays=rays
        )
        start = 0
        if prior_ms_per_cost is not None and math.isfinite(prior_ms_per_cost) and prior_ms_per_cost > 0:
            fits = [i for i, r in enumerate(ladder) if prior_ms_per_cost * r.rel_cost <= budget_ms]
            start = fits[0] if fits else len(ladder) - 1
        self.governor = Governor(budget_ms, ladder, start_level=start)
        self.key = (base, budget_ms, floor)

    def settings(self) -> SettingsT:
        """The RenderSettings of the current rung."""
        r = self.governor.rung
        b = self.base
        changes: dict[str, object] = {"chroma": r.chroma, "temporal": b.temporal if r.temporal else "off"}
        if b.mode == "adaptive":
            radii = b.tiers if b.tiers is not None else _sampling_pair(self.sampling, "adaptive_radii_deg")
            changes["tiers"] = (float(radii[0]) * r.tier_scale, float(radii[1]) * r.tier_scale)
        elif b.mode == "foveated":
            fovea = _sampling_float(self.sampling, "fovea_deg") if b.fovea_deg is None else b.fovea_deg
            falloff = (
                _sampling_float(self.sampling, "falloff_deg") if b.falloff_deg is None else b.falloff_deg
            )
            changes["fovea_deg"] = float(fovea) * r.tier_scale
            changes["falloff_deg"] = max(float(falloff) * r.tier_scale, 1e-3)  # must stay > 0
        if b.mode == "matched":
            changes["quality"] = _quality(b, self.sampling) * r.tier_scale
            changes["scale"] = r.scale
        elif b.mode in DIRECT_MODES:
            changes["min_spacing"] = min_spacing_for(r.density, r.scale)
            changes["scale"] = r.scale
        else:
            changes["density"] = r.density
        return replace(b, **changes)

    def observe(self, frame_ms: float) -> bool:
        """Feed a frame time; True when the settings to render changed."""
        return self.governor.observe(frame_ms) is not None

    def state(self) -> GovernorReport:
        """For frame records and `stats`: budget, rung, chosen settings, headroom, floor."""
        g = self.governor.state()
        s = self.settings()
        direct = s.mode in (*DIRECT_MODES, "matched")
        choice: GovernorChoice = {
            "tier_scale": g.choice.tier_scale,
            "density": g.choice.density,
            "chroma": g.choice.chroma,
            "scale": s.scale if direct else 1,
            "mode": s.mode,
            "min_spacing": s.min_spacing if direct else None,
            "temporal": s.temporal,
        }
        if s.mode == "adaptive" and s.tiers is not None:
            choice["tiers"] = list(s.tiers)
        elif s.mode == "foveated":
            choice["fovea_deg"], choice["falloff_deg"] = s.fovea_deg, s.falloff_deg
        return {
            "budget_ms": g.budget_ms,
            "level": g.level,
            "levels": g.levels,
            "choice": choice,
            "frame_ms": g.frame_ms,
            "headroom_ms": g.headroom_ms,
            "at_floor": g.at_floor,
            "changes": g.changes,
            "ignored": g.ignored,
        }
