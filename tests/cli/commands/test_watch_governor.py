"""`riftd watch` shows the governor's state from `stats`."""

from __future__ import annotations

from rich.console import Console

from riftd.cli.commands.watch import Reading, build_table, format_governor
from riftd.cli.replies import Governor, Reply


def test_watch_shows_the_governor() -> None:
    g = {
        "budget_ms": 13.3,
        "level": 7,
        "levels": 8,
        "choice": {"chroma": "off", "min_spacing": 4, "density": 0.0625},
        "headroom_ms": -200.0,
        "at_floor": True,
    }
    text = format_governor(Governor.parse(Reply.of(g, "stats.governor")))
    assert "budget 13.3 ms" in text and "rung 7/7" in text and "min_spacing 4" in text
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
