"""`make demo`: the first thing a newcomer runs.

Replays the bundled capture in real time for a few seconds with rendering on, serves the socket API
on a private socket, shows a live stats table read back through that API, switches the sampling mode
through `config.set` on the way (so the ray table compares modes), then writes a short report: PNG
frames of both eyes, the ray table and the frame rates, in ./demo-report/.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from riftd import paths
from riftd.server import json_safe

DEMO_SECONDS = 9.0
#: (capture seconds from the start, sampling mode set through the API from then on)
MODE_SCHEDULE = ((0.0, "adaptive"), (3.0, "full"), (6.0, "conventional"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m riftd.demo", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="demo-report", help="report folder (default ./demo-report)")
    ap.add_argument("--seconds", type=float, default=DEMO_SECONDS, help="capture seconds to replay")
    ap.add_argument("--no-render", action="store_true", help="skip the raycaster (no GL needed)")
    args = ap.parse_args(argv)

    from riftd.logs import setup_logging

    setup_logging(0)
    out = Path(args.out).resolve()
    if out.exists():
        shutil.rmtree(out)
    (out / "frames").mkdir(parents=True)
    t_start = time.monotonic()
    gl = None if args.no_render else _gl_renderer()
    render = gl is not None
    result = _run(out, args.seconds, render)
    result["gl_renderer"] = gl
    result["demo_wall_s"] = time.monotonic() - t_start
    _write_report(out, result)
    print(
        f"\nriftd demo: report written to {out}/ (report.md, frames/*.png, stats.json) "
        f"in {result['demo_wall_s']:.1f} s"
    )
    return 0 if result["status"]["error"] is None else 1


def _gl_renderer() -> str | None:
    """The GL renderer's name (e.g. llvmpipe), or None with the reason printed when there is no GL."""
    from riftd.render.context import GLUnavailable, create_context, describe

    try:
        ctx = create_context()
    except GLUnavailable as exc:
        print(f"riftd demo: rendering off: {exc}", file=sys.stderr)
        return None
    name = describe(ctx)["GL_RENDERER"]
    ctx.release()
    return name


def _run(out: Path, seconds: float, render: bool) -> dict[str, Any]:
    from rich.console import Console
    from rich.live import Live

    from riftd.client import Client
    from riftd.commands.watch import build_table
    from riftd.config import Config
    from riftd.devices import ReplaySource
    from riftd.pipeline import Pipeline
    from riftd.server import Server
    from riftd.service import renderer_factory

    config = Config.load(paths.config_file("riftd.toml"))  # the bundled defaults, whatever the user has
    capture = paths.bundled_capture()
    source = ReplaySource(capture, speed=1.0, end_s=seconds)
    pipeline = Pipeline(
        source,
        config,
        renderer_factory=renderer_factory(render),
        realtime=True,
        out_dir=out / "frames" if render else None,
    )
    sockdir = Path(tempfile.mkdtemp(prefix="riftd-demo-"))
    sock = sockdir / "riftd.sock"
    server = Server(pipeline, sock, snapshot_dir=out)
    console = Console()
    console.print(
        f"[bold]riftd demo[/]: replaying {capture.name} ({seconds:g} s, real time, rendering "
        f"{'on' if render else 'off'}), API on {sock}"
    )
    pipeline.start()
    server.start()
    calls: list[dict[str, Any]] = []
    schedule = list(MODE_SCHEDULE)
    try:
        with Client(sock) as client, Live(console=console, refresh_per_second=4) as live:
            calls.append({"method": "version", "result": client.call("version")})
            while not pipeline.finished:
                status, stats = client.call("status"), client.call("stats")
                try:
                    pose = client.call("pose")
                except Exception:
                    pose = None
                live.update(build_table(status, stats, pose))
                t = 0.0 if status["t_device"] is None else status["t_device"]
                while schedule and t >= schedule[0][0]:
                    _, mode = schedule.pop(0)
                    res = client.call("config.set", **{"render.mode": mode})
                    calls.append({"method": "config.set", "params": {"render.mode": mode}, "result": res})
                time.sleep(0.25)
            final = {
                "status": client.call("status"),
                "stats": client.call("stats"),
                "frames": client.call("frames", last=config["render.ring_frames"]),
            }
            if render and final["stats"]["frames"]:
                snap = client.call("snapshot", name="snapshot_last.png")  # written in snapshot_dir=out
                calls.append({"method": "snapshot", "result": snap})
            live.update(build_table(final["status"], final["stats"], pose))
    finally:
        server.stop()
        pipeline.stop()
        pipeline.join(30)
        shutil.rmtree(sockdir, ignore_errors=True)
    final.update(
        calls=calls,
        render=render,
        seconds=seconds,
        capture=str(capture),
        continuity=pipeline.continuity(),
        config=config.as_dict(),
    )
    return final


def _fmt(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if isinstance(v, float):
        return f"{v:.1f}"
    return f"{v:,}"


def _write_report(out: Path, r: dict[str, Any]) -> None:
    frames = r["frames"]
    st, stats, cont = r["status"], r["stats"], r["continuity"]
    pngs = sorted(p.name for p in (out / "frames").glob("*.png"))
    lines = [
        "# riftd demo report",
        "",
        f"Replayed `{Path(r['capture']).name}` for {r['seconds']:g} s of capture time in real time, rendering "
        f"{'on (moderngl compute raycaster on ' + str(r['gl_renderer']) + ')' if r['render'] else 'off'}, "
        f"the socket API serving throughout; demo wall time {r['demo_wall_s']:.1f} s.",
        "",
        "## Pipeline",
        "",
        "| what | value |",
        "|---|---|",
        f"| IMU samples tracked | {st['samples']:,} |",
        f"| dropped by the link / malformed reports | {st['dropped_samples']} / {st['malformed_reports']} |",
        f"| samples lost in the pipeline | {cont['lost_in_pipeline']} |",
        f"| frames rendered | {stats['frames']} (target {stats['target_fps']} Hz; {stats['skipped_frames']} slots "
        f"skipped because the renderer was slower) |",
        f"| render rate (wall clock) | {stats['fps']:.2f} fps |",
        f"| rays traced in total | {stats['rays_total']:,} |",
        "",
        "## Ray table (per frame)",
        "",
        "| frame | t (s) | mode | primary | left | right | by tier | shadow | reflection | reconstructed px | wall ms | prediction ms |",
        "|---:|---:|---|---:|---:|---:|---|---:|---:|---:|---:|---:|",
    ]
    t0 = frames[0]["t"] if frames else 0.0
    for f in frames:
        ry = f["rays"]
        tiers = ", ".join(f"{k}: {v:,}" for k, v in ry.get("primary_by_tier", {}).items()) or "-"
        lines.append(
            f"| {f['index']} | {f['t'] - t0:.3f} | {f['mode']} | {ry['primary']:,} | {ry['primary_by_eye'][0]:,} | "
            f"{ry['primary_by_eye'][1]:,} | {tiers} | {ry['shadow']:,} | {ry['reflection']:,} | "
            f"{f['pixels_reconstructed']:,} | {_fmt(f['wall_ms'])} | {f['prediction_s'] * 1e3:.1f} |"
        )
    by_mode: dict[str, list[dict]] = {}
    for f in frames:
        by_mode.setdefault(f["mode"], []).append(f)
    lines += [
        "",
        "## By sampling mode",
        "",
        "| mode | frames | primary rays / frame | mean wall ms |",
        "|---|---:|---:|---:|",
    ]
    for mode, fs in by_mode.items():
        prim = sum(f["rays"]["primary"] for f in fs) / len(fs)
        wall = sum(f["wall_ms"] for f in fs) / len(fs)
        lines.append(f"| {mode} | {len(fs)} | {prim:,.0f} | {wall:.1f} |")
    lines += ["", "## Frames (both eyes, 1920x1080 as on the DK2 panel)", ""]
    lines += [f"![{p}](frames/{p})" for p in pngs[:6]] or ["(rendering was off)"]
    lines += [
        "",
        "## Try the API yourself",
        "",
        "```sh",
        "riftd replay --serve --loop &      # or: riftd run, with the headset",
        "riftd ctl status",
        'echo \'{"jsonrpc":"2.0","id":1,"method":"pose"}\' | socat - UNIX-CONNECT:$XDG_RUNTIME_DIR/riftd/riftd.sock',
        "riftd watch",
        "```",
        "",
    ]
    (out / "report.md").write_text("\n".join(lines))
    (out / "stats.json").write_text(
        json.dumps(r, indent=2, default=str, allow_nan=False)
        if _finite(r)
        else json.dumps(json_safe(r), indent=2, default=str)
    )


def _finite(v: Any) -> bool:
    try:
        json.dumps(v, allow_nan=False, default=str)
        return True
    except ValueError:
        return False


if __name__ == "__main__":
    sys.exit(main())
