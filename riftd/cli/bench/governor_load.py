"""`riftd bench governor --background N`: the render process beside N other CPU-bound programs.

The renderer is started as the daemon starts it (``riftd.daemon.render_process.RenderProcess``: its
own process, its priority from the bundled config, the governor on at the display budget), once per
mode (adaptive, full) and per load (none, then N CPU-bound processes; ``riftd.cli.bench.background``),
interleaved over ``--repeats``. Per run: the time until the renderer is ready (context, scene, the
first frame compiled), the first frame after ready, and the frame rate over ``--seconds`` with
frames paced at the target rate (75 Hz), as the demo's phases render; the rung the governor ended on
says what was traced. The targets (docs/performance.md, "Beside other load"): beside one CPU-bound
process, adaptive and full at 10 fps or more, and the first frame within 3 s of ready.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from riftd.cli.bench.background import cpu_bound, load_average

MODES = ("adaptive", "full")
TARGET_FPS, TARGET_FIRST_S = 10.0, 3.0


def _one(scene: str, mode: str, seconds: float) -> dict[str, Any]:
    """One render process in ``mode``: its start, its first frame after ready, its paced frame rate."""
    from riftd.core import paths
    from riftd.daemon.config import Config
    from riftd.daemon.render_process import RenderProcess

    config = Config.load(paths.config_file("riftd.toml"), {"render.scene": scene, "render.mode": mode})
    period = 1.0 / float(config["render.fps"]) if config["render.fps"] != "max" else 0.0
    q = np.array([1.0, 0.0, 0.0, 0.0])
    t0 = time.monotonic()
    proc = RenderProcess(config)
    try:
        ready_s = time.monotonic() - t0
        t1 = time.monotonic()
        result = proc.render(q)
        first_s = time.monotonic() - t1
        frames, start = 0, time.monotonic()
        next_t = start
        while (now := time.monotonic()) - start < seconds:
            if next_t > now:
                time.sleep(next_t - now)
            result = proc.render(q)
            frames += 1
            next_t = max(next_t + period, time.monotonic() - period)  # a late frame is not made up
        wall = time.monotonic() - start
        g = result.governor
        return {
            "mode": mode,
            "ready_s": round(ready_s, 2),
            "first_frame_s": round(first_s, 3),
            "fps": round(frames / wall, 1) if wall > 0 else 0.0,
            "traced": None if g is None else g.get("traced"),
            "priority": dict(proc.priority),
        }
    finally:
        proc.close()


def measure(scene: str, background: int, seconds: float, repeats: int) -> dict[str, Any]:
    loads = [0, background] if background > 0 else [0]
    runs: list[dict[str, Any]] = []
    for rep in range(repeats):
        for n in loads:  # interleaved: a machine whose other load changes shifts both alike
            with cpu_bound(n) as bg:
                la0 = load_average()
                for mode in MODES:
                    runs.append({"repeat": rep, "background": n, **_one(scene, mode, seconds)})
            for r in runs[-len(MODES) :]:
                r["background_cpu"] = bg.as_dict()
                r["loadavg_before"] = la0
    return {"runs": runs, "summary": _summary(runs, loads)}


def _summary(runs: list[dict[str, Any]], loads: list[int]) -> list[dict[str, Any]]:
    out = []
    for n in loads:
        for mode in MODES:
            rs = [r for r in runs if r["background"] == n and r["mode"] == mode]
            fps = [float(r["fps"]) for r in rs]
            first = [float(r["first_frame_s"]) for r in rs]
            ready = [float(r["ready_s"]) for r in rs]
            row: dict[str, Any] = {
                "background": n,
                "mode": mode,
                "runs": len(rs),
                "fps_median": round(statistics.median(fps), 1),
                "fps_range": [min(fps), max(fps)],
                "first_frame_s_median": round(statistics.median(first), 3),
                "ready_s_median": round(statistics.median(ready), 2),
                "traced_last": rs[-1]["traced"],
            }
            if n == 1:
                row["meets_target"] = (
                    row["fps_median"] >= TARGET_FPS and row["first_frame_s_median"] <= TARGET_FIRST_S
                )
            out.append(row)
    return out


def _markdown(res: dict[str, Any]) -> str:
    lines = [
        "# bench governor --background",
        "",
        f"{res['machine']}; scene {res['scene']}; {res['seconds']:g} s per run, {res['repeats']} repeats "
        f"(loads interleaved); the render process's priority: {res['priority']}.",
        "",
        "| background processes | mode | runs | fps (median, range) | first frame after ready (s) | "
        "ready (s) | traced at the end | target met |",
        "|---:|---|---:|---|---:|---:|---|---|",
    ]
    for r in res["summary"]:
        met = {True: "yes", False: "no"}.get(r.get("meets_target"), "-")
        lines.append(
            f"| {r['background']} | {r['mode']} | {r['runs']} | {r['fps_median']:.1f} "
            f"({r['fps_range'][0]:.1f}-{r['fps_range'][1]:.1f}) | {r['first_frame_s_median']:.3f} | "
            f"{r['ready_s_median']:.2f} | {r['traced_last'] or '-'} | {met} |"
        )
    lines += [
        "",
        f"Targets beside one CPU-bound process: >= {TARGET_FPS:g} fps, first frame <= {TARGET_FIRST_S:g} s.",
    ]
    return "\n".join(lines) + "\n"


def run(ns: argparse.Namespace) -> int:
    from riftd.core.errors import UserError

    background, seconds, repeats = int(ns.background), float(ns.seconds), int(ns.repeats)
    if background < 0 or seconds <= 0 or repeats < 1:
        raise UserError("--background must be >= 0, --seconds > 0 and --repeats >= 1")
    measured = measure(ns.scene, background, seconds, repeats)
    runs = measured["runs"]
    res = {
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, Python {platform.python_version()}",
        "scene": ns.scene,
        "seconds": seconds,
        "repeats": repeats,
        "priority": runs[0]["priority"] if runs else {},
        **measured,
    }
    out = Path(ns.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(res, indent=2))
    md = _markdown(res)
    (out / "report.md").write_text(md)
    print(md)
    print(f"bench governor --background: wrote {out}/report.md, results.json", file=sys.stderr)
    return 0
