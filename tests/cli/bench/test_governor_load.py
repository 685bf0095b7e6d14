"""`riftd bench governor --background N`: its summary and report from runs (the runs themselves are
the bench's: a render process each, too slow for a unit test; `bench governor --background 1` runs them)."""

from __future__ import annotations

from typing import Any

from riftd.cli.bench.governor_load import _markdown, _summary


def _run(n: int, mode: str, fps: float, first: float) -> dict[str, Any]:
    return {
        "background": n,
        "mode": mode,
        "fps": fps,
        "first_frame_s": first,
        "ready_s": 4.0,
        "traced": f"{mode}, chroma off",
    }


def test_summary_takes_medians_per_load_and_mode_and_judges_the_target_beside_one_process() -> None:
    runs = [
        _run(0, "adaptive", 16.0, 0.1),
        _run(1, "adaptive", 9.0, 0.2),
        _run(1, "adaptive", 12.0, 0.3),
        _run(1, "adaptive", 11.0, 0.2),
        _run(0, "full", 15.0, 0.1),
        _run(1, "full", 12.0, 4.0),
    ]
    rows = {(r["background"], r["mode"]): r for r in _summary(runs, [0, 1])}
    assert rows[(1, "adaptive")]["fps_median"] == 11.0 and rows[(1, "adaptive")]["fps_range"] == [9.0, 12.0]
    assert rows[(1, "adaptive")]["meets_target"] is True
    assert rows[(1, "full")]["meets_target"] is False  # its first frame came 4 s after ready
    assert "meets_target" not in rows[(0, "full")]  # the target is for one background process
    md = _markdown(
        {
            "machine": "m",
            "scene": "spheres",
            "seconds": 5.0,
            "repeats": 3,
            "priority": {},
            "summary": list(rows.values()),
        }
    )
    assert "| 1 | full | 1 | 12.0 (12.0-12.0) | 4.000 |" in md and "| no |" in md and "| yes |" in md
