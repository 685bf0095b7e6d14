"""What a frame traced, in words: the governor's choice next to the mode asked, in `stats`, and in the
demo report with its floats rounded."""

from __future__ import annotations

from riftd.cli.demo_report import PhaseStats, _phase_table
from riftd.core.contracts import FrameRecord, GovernorReport
from riftd.daemon.config import Config
from riftd.daemon.pipeline import Pipeline
from riftd.daemon.traced import describe, stepped_down
from tests.support.daemon import Fakes


def _full_floor() -> GovernorReport:
    return {
        "budget_ms": 80.0,
        "level": 5,
        "levels": 6,
        "choice": {
            "tier_scale": 1.0,
            "density": 0.015625,
            "chroma": "off",
            "scale": 2,
            "mode": "full",
            "min_spacing": 4,
        },
        "frame_ms": 61.23456,
        "headroom_ms": 18.76544,
        "at_floor": True,
        "changes": 3,
        "ignored": 1,
        "wall_ms": 60.98765,
    }


def test_describe_names_lattice_scale_rings_and_chroma() -> None:
    g = _full_floor()
    assert (
        describe(g["choice"], g["level"])
        == "full, one ray per 4x4 block at half resolution, chroma off (governor rung 5)"
    )
    assert (
        describe({"mode": "full", "chroma": "resample", "min_spacing": 1, "scale": 1}, 0)
        == "full, chroma resample"
    )
    adaptive = {
        "mode": "adaptive",
        "tier_scale": 0.5,
        "chroma": "rgb",
        "min_spacing": 2,
        "scale": 1,
        "density": 0.25,
    }
    assert describe(adaptive) == "adaptive, rings at 0.5 of their radii, one ray per 2x2 block, chroma rgb"
    conventional = {
        "mode": "conventional",
        "tier_scale": 1.0,
        "density": 0.512,
        "chroma": "off",
        "scale": 1,
        "min_spacing": None,
    }
    assert (
        describe(conventional, 4) == "conventional, eye buffer at 0.51 density, chroma off (governor rung 4)"
    )
    assert stepped_down(g) and not stepped_down(None) and not stepped_down({**g, "level": 0})


def test_stats_says_what_the_newest_frame_traced(fakes: Fakes, config: Config) -> None:
    p = Pipeline(fakes["source"](seconds=0.1), config)
    assert p.stats()["traced"] is None  # no frame yet
    plain = FrameRecord(index=0, t=0.0, mode="adaptive", chroma="resample", rendered=True)
    p._state.frames.add(plain)
    assert p.stats()["traced"] == "adaptive, chroma resample"  # no governor: as configured
    governed = FrameRecord(
        index=1, t=0.1, mode="full", chroma="resample", rendered=True, governor=_full_floor()
    )
    p._state.frames.add(governed)
    assert (
        p.stats()["traced"] == "full, one ray per 4x4 block at half resolution, chroma off (governor rung 5)"
    )


def test_the_demo_reports_phase_says_what_was_traced_with_rounded_floats() -> None:
    g = dict(_full_floor())
    table = "\n".join(_phase_table([PhaseStats("full", 14.3, 43, 3.0, g)]))
    assert "traced full, one ray per 4x4 block at half resolution, chroma off (governor rung 5)" in table
    assert (
        "0.015625" not in table and "61.23456" not in table and "last frame 61.0 ms (at its floor)" in table
    )
