"""The frame-time governor's choices against a simulated renderer (no GL, no timing: frame times are
made up from a cost model, so every assertion is about the governor's logic)."""

from __future__ import annotations

import itertools
import logging
import math
import random
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import pytest
from riftd.render.settings import DENSITY_RANGE, RENDER_SCALES, RenderSettings

from riftd.daemon.governor import Floor, Governor, RaycasterLimits, RenderGovernor, Rung, build_ladder
from riftd.daemon.render_process import raycaster_limits
from riftd.daemon.traced import describe

#: What the raycaster accepts, as the render adapter tells the governor.
LIMITS = RaycasterLimits(density_range=DENSITY_RANGE, render_scales=RENDER_SCALES)


def make_ladder(mode: str, chroma: str, density: float, floor: Floor | None = None) -> tuple[Rung, ...]:
    return build_ladder(mode, chroma, density, floor, limits=LIMITS)


def _cost(rung: Rung, fixed_ms: float = 20.0, per_ms: float = 300.0) -> float:
    """A renderer whose frame time is a fixed part plus a part proportional to the rays traced."""
    return fixed_ms + per_ms * rung.rel_cost


def _run(
    gov: Governor, frames: int, cost: Callable[[Rung], float] = _cost, noise: float = 0.0, seed: int = 1
) -> list[int]:
    rng = random.Random(seed)
    levels = []
    for _ in range(frames):
        gov.observe(cost(gov.rung) * (1.0 + rng.uniform(-noise, noise)))
        levels.append(gov.level)
    return levels


def test_ladder_order_tiers_then_density_then_chroma_then_scale() -> None:
    ladder = make_ladder("adaptive", "rgb", 1.0, Floor(density=1 / 64, chroma="off", scale=2))
    kinds = []
    for a, b in itertools.pairwise(ladder):
        assert b.rel_cost <= a.rel_cost  # no rung is dearer than the one before
        changed = [k for k in ("tier_scale", "density", "chroma", "scale") if getattr(a, k) != getattr(b, k)]
        assert len(changed) == 1
        kinds.append(changed[0])
    # all tier steps first, then density, then chroma, then the half-resolution grid (its own lattices last)
    first_scale = kinds.index("scale")
    head = kinds[:first_scale]
    assert head == sorted(head, key=("tier_scale", "density", "chroma").index)
    assert {"tier_scale", "density", "chroma"} == set(head)
    assert kinds[first_scale + 1 :] == ["density"]
    assert ladder[0].tier_scale == 1.0 and ladder[0].density == 1.0 and ladder[0].chroma == "rgb"
    assert ladder[0].scale == 1
    last = ladder[-1]
    assert last.density == 1 / 64 and last.chroma == "off" and last.tier_scale == 0.25 and last.scale == 2
    # without the scale in the floor, the ladder ends at the display's resolution
    flat = make_ladder("adaptive", "rgb", 1.0, Floor(density=1 / 64, chroma="off", scale=1))
    assert {r.scale for r in flat} == {1} and flat[-1].density == 1 / 16


def test_ladder_respects_floor_and_mode() -> None:
    full = make_ladder("full", "resample", 1.0, Floor(density=0.25, chroma="resample"))
    assert [r.tier_scale for r in full] == [1.0] * len(full)  # full mode has no tiers to shrink
    assert min(r.density for r in full) == 0.25
    assert {r.chroma for r in full} == {"resample"}
    conv = make_ladder("conventional", "off", 1.0, Floor(density=0.3))
    assert conv[-1].density >= 0.3 and conv[-1].density < 0.3 / 0.8
    with pytest.raises(ValueError, match="chroma"):
        make_ladder("full", "purple", 1.0)


def test_ample_budget_stays_at_the_configured_settings() -> None:
    gov = Governor(1000.0, make_ladder("adaptive", "resample", 1.0))
    assert set(_run(gov, 200, noise=0.3)) == {0}
    assert gov.changes == 0 and not gov.at_floor
    st = gov.state()
    assert st.headroom_ms is not None and st.headroom_ms > 0


@pytest.mark.parametrize("budget", [60.0, 100.0, 150.0, 250.0])
def test_converges_to_the_best_rung_that_fits(budget: float) -> None:
    ladder = make_ladder("adaptive", "rgb", 1.0)
    gov = Governor(budget, ladder)
    levels = _run(gov, 1000)
    tail = levels[-600:]
    level = max(set(tail), key=tail.count)
    assert tail.count(level) >= 0.97 * len(tail), "settled on one rung (but for rare probes up)"
    assert _cost(ladder[level]) <= budget
    if level > 0:  # and the next better rung would not fit
        assert _cost(ladder[level - 1]) > gov.up_margin * budget


def test_holds_the_floor_and_says_so(caplog: pytest.LogCaptureFixture) -> None:
    ladder = make_ladder("full", "resample", 1.0, Floor(density=0.25, chroma="off"))
    gov = Governor(5.0, ladder)  # cheaper than even the fixed part: unreachable
    with caplog.at_level(logging.WARNING, logger="riftd.daemon.governor"):
        levels = _run(gov, 300)
    assert max(levels) == len(ladder) - 1  # never past the floor
    assert gov.at_floor and gov.state().at_floor
    assert gov.rung.density == 0.25 and gov.rung.chroma == "off"
    floor_msgs = [r for r in caplog.records if "floor" in r.getMessage()]
    assert len(floor_msgs) == 1  # said once, not every frame
    msg = floor_msgs[0].getMessage()  # a sentence naming the floor's settings, not a Python dict
    assert msg.startswith("The render governor is at its floor (density 0.25, chroma off, render scale")
    assert msg.endswith("ms budget.") and "{" not in msg and "rings" not in msg  # full mode has none


def test_hysteresis_no_oscillation_at_a_rung_boundary() -> None:
    ladder = make_ladder("adaptive", "resample", 1.0)
    # a budget just above one rung's cost: noise crosses it often
    gov = Governor(_cost(ladder[3]) * 1.02, ladder, retry_frames=150)
    levels = [0, *_run(gov, 1500, noise=0.1)]
    changes = sum(1 for a, b in itertools.pairwise(levels) if a != b)
    # settling takes a few steps; after that at most one probe up (and back) per retry period
    assert changes <= 6 + 2 * (1500 // gov.retry_frames)
    assert gov.changes == changes


def test_follows_a_load_change_down_and_back_up() -> None:
    ladder = make_ladder("adaptive", "resample", 1.0)
    budget = _cost(ladder[0]) * 1.2
    gov = Governor(budget, ladder, retry_frames=60)
    loaded = [False]

    def cost(r: Rung) -> float:
        return _cost(r) * (3.0 if loaded[0] else 1.0)

    assert set(_run(gov, 100, cost)) == {0}
    loaded[0] = True
    _run(gov, 200, cost)
    assert gov.level > 0 and cost(gov.rung) <= budget
    loaded[0] = False
    _run(gov, 600, cost)
    assert gov.level == 0


def test_bad_frame_times_are_counted_not_used() -> None:
    gov = Governor(10.0, make_ladder("full", "off", 1.0))
    bad: tuple[Any, ...] = (math.nan, math.inf, -1.0, None, True)  # what a broken timer could hand over
    for v in bad:
        assert gov.observe(v) is None
    assert gov.ignored == 5 and gov.level == 0 and gov.state().frame_ms is None
    with pytest.raises(ValueError):
        Governor(0.0, make_ladder("full", "off", 1.0))
    with pytest.raises(ValueError):
        Governor(math.nan, make_ladder("full", "off", 1.0))


def test_every_rung_maps_to_valid_render_settings() -> None:
    sampling = {"adaptive_radii_deg": [30.0, 45.0], "fovea_deg": 20.0, "falloff_deg": 8.0}
    for mode in ("full", "adaptive", "foveated", "conventional"):
        base = RenderSettings(mode=mode, chroma="rgb")
        rg = RenderGovernor(base, sampling, 13.3, Floor(density=0.1, chroma="off"), limits=LIMITS)
        seen: list[RenderSettings] = []
        for level in range(len(rg.governor.ladder)):
            rg.governor.level = level
            s = rg.settings().validate()
            assert s.mode == mode  # the governor never switches the sampling mode
            seen.append(s)
            st = rg.state()
            assert st["choice"]["chroma"] == s.chroma
        top = {
            "adaptive": replace(base, tiers=(30.0, 45.0)),
            "foveated": replace(base, fovea_deg=20.0, falloff_deg=8.0),
        }
        assert seen[0] == top.get(mode, base)  # rung 0: the configured settings
        assert seen[-1].chroma == "off"
        if mode == "conventional":
            assert 0.1 <= seen[-1].density < 0.1 / 0.8
            assert {s.scale for s in seen} == {1}
        else:
            # floor 0.1 rays per display pixel: the scale-2 grid at one ray per grid pixel (1/4), as
            # 1/16 would be below it
            assert (seen[-1].scale, seen[-1].min_spacing) == (2, 1)
            assert max(s.min_spacing for s in seen if s.scale == 1) == 2


def test_conventional_ladder_stays_within_the_raycasters_density_range() -> None:
    """The bundled floor (0.0625: one ray per 4x4 block in direct modes) is below the conventional eye
    buffer's lowest density; the ladder must stop at the raycaster's limit, not hand it a density it
    refuses (a ValueError that would end the render process)."""
    base = RenderSettings(mode="conventional", chroma="rgb", density=1.0)
    rg = RenderGovernor(base, {}, 13.3, Floor(density=0.0625, chroma="off"), limits=raycaster_limits())
    densities = []
    for level in range(len(rg.governor.ladder)):
        rg.governor.level = level
        densities.append(rg.settings().validate().density)
    assert min(densities) >= DENSITY_RANGE[0]
    assert len(set(densities)) > 1  # it did step density down


def test_a_new_ladder_starts_where_the_last_ones_cost_says_it_fits() -> None:
    """A mode switch on a slow renderer must not pay one frame at the new mode's full settings."""
    sampling = {"adaptive_radii_deg": [30.0, 45.0], "fovea_deg": 20.0, "falloff_deg": 8.0}
    old = RenderGovernor(
        RenderSettings(mode="adaptive", chroma="resample"), sampling, 80.0, Floor(), limits=LIMITS
    )
    _run(old.governor, 60, cost=lambda r: 500.0 * r.rel_cost)  # 0.5 s per unit of cost
    prior = old.governor.ms_per_cost()
    assert prior is not None and abs(prior - 500.0) < 1e-6
    new = RenderGovernor(RenderSettings(mode="full"), sampling, 80.0, Floor(), prior, limits=LIMITS)
    ladder = new.governor.ladder
    assert new.governor.level > 0
    assert prior * new.governor.rung.rel_cost <= 80.0  # the start fits by the estimate
    assert prior * ladder[new.governor.level - 1].rel_cost > 80.0  # and is the best that does
    fresh = RenderGovernor(RenderSettings(mode="full"), sampling, 80.0, Floor(), limits=LIMITS)
    assert fresh.governor.level == 0  # nothing measured: the configured settings first
    hopeless = RenderGovernor(RenderSettings(mode="full"), sampling, 80.0, Floor(), 1e9, limits=LIMITS)
    assert hopeless.governor.level == len(hopeless.governor.ladder) - 1


def test_a_confident_climb_skips_the_rungs_in_between() -> None:
    ladder = make_ladder("adaptive", "rgb", 1.0)
    gov = Governor(1000.0, ladder, start_level=len(ladder) - 1)
    levels = _run(gov, 10, cost=lambda r: 100.0 * r.rel_cost)  # everything fits easily
    assert levels[-1] == 0
    assert gov.changes == 1  # one jump, no rung in between rendered


def test_the_cost_estimate_survives_a_rung_change() -> None:
    """A mode switch right after the governor stepped must still seed the new ladder."""
    ladder = make_ladder("adaptive", "resample", 1.0)
    gov = Governor(50.0, ladder)
    assert gov.ms_per_cost() is None
    gov.observe(1000.0 * ladder[0].rel_cost)  # far over budget: steps down at once
    assert gov.level > 0 and gov.state().frame_ms is None  # smoothing restarted on the new rung
    assert gov.ms_per_cost() == pytest.approx(1000.0)


def test_the_ladder_keeps_within_the_limits_it_is_given() -> None:
    narrow = RaycasterLimits(density_range=(0.5, 3.0), render_scales=(1,))
    conv = build_ladder("conventional", "off", 1.0, Floor(density=0.1, scale=1), limits=narrow)
    assert min(r.density for r in conv) >= 0.5  # the raycaster's lowest density, not the floor's
    with pytest.raises(ValueError, match="floor scale"):
        build_ladder("full", "off", 1.0, Floor(scale=2), limits=narrow)


def test_the_governor_is_pure_logic() -> None:
    """It loads no GL and no raycaster: the render adapter tells it the raycaster's limits."""
    import subprocess
    import sys

    code = "import sys, riftd.daemon.governor; print(sorted(m for m in sys.modules if m.startswith(('riftd.render', 'moderngl'))))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize(
    ("mode", "chroma"), [("full", "off"), ("full", "resample"), ("adaptive", "resample"), ("foveated", "off")]
)
def test_temporal_is_kept_only_on_the_rungs_that_can_accumulate(mode: str, chroma: str) -> None:
    """Temporal on (full mode's accumulation, the sampled modes' gap filling): rung 0 accumulates, the
    first step down is the same settings without it, and no other rung asks for it (the raycaster's
    validate() refuses it at a coarser lattice or scale 2, which would end the render process)."""
    base = RenderSettings(mode=mode, chroma=chroma, temporal="accumulate")
    if mode == "adaptive":  # the rings as the governor writes them out at rung 0
        base = replace(base, tiers=(30.0, 45.0))
    elif mode == "foveated":
        base = replace(base, fovea_deg=20.0, falloff_deg=8.0)
    sampling = {"adaptive_radii_deg": [30.0, 45.0], "fovea_deg": 20.0, "falloff_deg": 8.0}
    rg = RenderGovernor(base, sampling, 13.3, Floor(density=1 / 64, chroma="off", scale=2), limits=LIMITS)
    ladder = rg.governor.ladder
    seen = []
    for level in range(len(ladder)):
        rg.governor.level = level
        s = rg.settings().validate()  # raises on a rung that keeps temporal where it cannot run
        seen.append(s)
        assert rg.state()["choice"]["temporal"] == s.temporal
    assert seen[0] == base and ladder[0].temporal
    assert seen[1] == replace(base, temporal="off")  # the first thing dropped: the accumulation pass
    assert [s.temporal for s in seen[1:]] == ["off"] * (len(seen) - 1)
    assert any(s.scale == 2 for s in seen) and any(s.min_spacing > 1 for s in seen)
    costs = [r.rel_cost for r in ladder]
    assert costs == sorted(costs, reverse=True) and costs[1] < costs[0]
    # without temporal the ladder is the one below rung 0, costs relative to its own rung 0
    plain = build_ladder(mode, chroma, 1.0, Floor(density=1 / 64, chroma="off", scale=2), limits=LIMITS)
    assert [replace(r, rel_cost=0.0) for r in ladder[1:]] == [replace(r, rel_cost=0.0) for r in plain]
    rg.governor.level = 0
    if mode == "full":
        assert describe(rg.state()["choice"]) == f"full, chroma {chroma}, temporal accumulation"


def test_temporal_never_reaches_settings_that_cannot_accumulate() -> None:
    ladder = build_ladder("conventional", "resample", 1.0, Floor(), limits=LIMITS, temporal=True)
    assert ladder == make_ladder("conventional", "resample", 1.0, Floor())
    assert not any(r.temporal for r in ladder)
    # chroma rgb: one ray per channel, which accumulation does not take, in any mode
    for mode in ("full", "adaptive", "foveated"):
        assert not any(r.temporal for r in build_ladder(mode, "rgb", 1.0, limits=LIMITS, temporal=True))


def test_matched_ladder_steps_the_quality_knob_costed_by_its_rays() -> None:
    """Matched mode: rungs are scales of the quality knob, each costed from the rays it traces."""

    def rays(q: float, scale: int) -> float:  # a made-up analytic count: linear in the knob
        return 0.5 * q + 0.01

    ladder = build_ladder(
        "matched", "rgb", 1.0, Floor(density=0.05, scale=2), limits=LIMITS, matched_rays=rays
    )
    assert ladder[0] == Rung(1.0, 0.51, "rgb", 1.0)
    costs = [r.rel_cost for r in ladder]
    assert costs == sorted(costs, reverse=True) and len(set(costs)) == len(costs)
    one = [r for r in ladder if r.scale == 1 and r.chroma == "rgb"]
    assert [r.tier_scale for r in one] == [1.0, 0.5, 0.25, 0.125]  # 0.0625 would trace < 0.05 per pixel
    # resample's resolve pass costs more than rgb's rays at this sparse a knob: left out, as for lattices
    assert {r.chroma for r in ladder} == {"rgb", "off"} and ladder[-1].scale == 2
    assert all(r.density >= 0.05 for r in ladder)
    with pytest.raises(ValueError, match="matched_rays"):
        build_ladder("matched", "off", 1.0, limits=LIMITS)


def test_matched_governor_settings_trace_what_each_rung_says() -> None:
    from riftd.render.optics import Hmd
    from riftd.render.raycount import count_rays

    hmd = Hmd.load()
    base = RenderSettings(mode="matched", chroma="off", quality=0.5)
    with pytest.raises(ValueError, match="no matched mode"):  # limits without the ray model
        RenderGovernor(base, hmd.config["sampling"], 13.3, Floor(density=0.02, scale=1), limits=LIMITS)
    rg = RenderGovernor(
        base, hmd.config["sampling"], 13.3, Floor(density=0.02, scale=1), limits=raycaster_limits()
    )
    vw, vh = hmd.viewport_size
    qualities = []
    for level in range(len(rg.governor.ladder)):
        rg.governor.level = level
        s = rg.settings().validate()
        assert s.mode == "matched" and s.min_spacing == 1 and s.quality is not None
        qualities.append(s.quality)
        if level < 3:  # the analytic count the rung was costed with
            per_px = count_rays(hmd, "matched", quality=s.quality)["primary"] / (2 * vw * vh)
            assert rg.governor.rung.density == pytest.approx(per_px)
    assert qualities[0] == 0.5 and qualities == sorted(qualities, reverse=True) and len(qualities) > 3
