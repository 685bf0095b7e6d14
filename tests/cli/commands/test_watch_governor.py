"""`riftd watch` shows the governor's state from `stats`, and what a stepped-down frame traced next to
the mode that was asked."""

from __future__ import annotations

import pytest
from rich.console import Console

from riftd.cli.commands.watch import Reading, build_table, format_governor
from riftd.cli.replies import Governor, Reply


def test_watch_shows_the_governor() -> None:
    g = {
        "budget_ms": 13.3,
        "level": 7,
        "levels": 8,
        "choice": {"mode": "full", "chroma": "off", "min_spacing": 4, "density": 0.0625, "scale": 2},
        "headroom_ms": -200.0,
        "at_floor": True,
    }
    text = format_governor(Governor.parse(Reply.of(g, "stats.governor")))
    assert (
        "budget 13.3 ms" in text
        and "rung 7/7" in text
        and "traced: full, one ray per 4x4 block at half resolution, chroma off" in text
    )
    assert "AT FLOOR" in text and "-200.0 ms" in text
    status = {
        "source": "replay",
        "state": "connected",
        "samples": 1,
        "dropped_samples": 0,
        "malformed_reports": 0,
    }
    stats = {"frames": 1, "fps": 1.0, "target_fps": 75, "rays_total": 5, "last_frame": None, "governor": g}
    console = Console(record=True, width=200)
    console.print(build_table(Reading.parse(status, stats, None)))
    assert "AT FLOOR" in console.export_text()


def test_watch_says_what_a_stepped_down_frame_traced_next_to_its_mode() -> None:
    g = {
        "budget_ms": 13.3,
        "level": 9,
        "levels": 12,
        "choice": {"mode": "full", "chroma": "off", "min_spacing": 4, "density": 0.015625, "scale": 2},
        "headroom_ms": -3.0,
        "at_floor": False,
    }
    rays = {"primary": 5, "primary_by_eye": [3, 2], "primary_by_tier": {}, "shadow": 0, "reflection": 0}
    frame = {
        "index": 4,
        "t": 0.1,
        "mode": "full",
        "chroma": "resample",
        "rendered": True,
        "rays": rays,
        "pixels_reconstructed": 0,
        "wall_ms": 20.0,
        "prediction_s": 0.02,
        "governor": g,
    }
    status = {
        "source": "replay",
        "state": "connected",
        "samples": 1,
        "dropped_samples": 0,
        "malformed_reports": 0,
    }
    stats = {"frames": 1, "fps": 1.0, "target_fps": 75, "rays_total": 5, "last_frame": frame, "governor": g}
    console = Console(record=True, width=300)
    console.print(build_table(Reading.parse(status, stats, None)))
    text = console.export_text()
    assert "full  chroma resample asked; traced full, one ray per 4x4 block at half resolution" in text
    assert "(governor rung 9)" in text


def test_watch_shows_the_temporal_state_and_bad_state_is_refused() -> None:
    from riftd.cli.replies import Frame, ReplyError

    rays = {"primary": 5, "primary_by_eye": [3, 2], "primary_by_tier": {}, "shadow": 0, "reflection": 0}
    frame: dict[str, object] = {
        "index": 4,
        "t": 0.1,
        "mode": "full",
        "chroma": "off",
        "rendered": True,
        "rays": rays,
        "pixels_reconstructed": 0,
        "wall_ms": 20.0,
        "prediction_s": 0.02,
        "temporal": {"history_valid": True, "reset_reason": "governor", "frames_accumulated": 5},
    }
    status = {
        "source": "replay",
        "state": "connected",
        "samples": 1,
        "dropped_samples": 0,
        "malformed_reports": 0,
    }
    stats = {"frames": 1, "fps": 1.0, "target_fps": 75, "rays_total": 5, "last_frame": frame}
    console = Console(record=True, width=300)
    console.print(build_table(Reading.parse(status, stats, None)))
    assert "accumulating, 5 frames since the reset (governor)" in console.export_text()
    without = {k: v for k, v in frame.items() if k != "temporal"}
    assert Frame.parse(Reply.of(without, "frame")).temporal is None
    broken = {**frame, "temporal": {"history_valid": True, "reset_reason": "x"}}
    with pytest.raises(ReplyError, match="frames_accumulated"):
        Frame.parse(Reply.of(broken, "frame"))
