"""`make demo`: the first thing a newcomer runs.

Replays the bundled capture in real time (looping) with rendering on, serves the socket API on a
private socket, shows a live stats table read back through that API, and runs three phases of equal
wall time once the first frame is on screen, switching the sampling mode through `config.set`
(adaptive, full, conventional), so the report compares them. The frame-time governor holds each
frame within DEMO_BUDGET_MS by lowering density where the CPU renders (llvmpipe); the report says what
it chose per phase. Writes the last frame of each phase (both eyes, PNG, through the API's `snapshot`),
the ray table, the phases and the frame rates to ./demo-report/ (stats.json: ``phases``, a list of
{mode, fps, frames, governor}). Only those frames are written: encoding every frame as a PNG took more
CPU than rendering it, and starved the renderer on a 2-core machine.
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

from riftd.api.rpc import json_safe
from riftd.core import paths

DEMO_SECONDS = 9.0  # wall seconds of the three phases together
PHASE_MODES = ("adaptive", "full", "conventional")
#: Frame-time budget of the demo: 80 ms = 12.5 fps, so that a moving picture (>= 10 fps) survives
#: some jitter on a 2-core llvmpipe machine; the daemon's default is the display period (13.3 ms).
DEMO_BUDGET_MS = 80.0
FIRST_FRAME_TIMEOUT_S = 180.0  # renderer start-up (process, context, shader compiles) on a busy machine


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m riftd.cli.demo", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="demo-report", help="report folder (default ./demo-report)")
    ap.add_argument(
        "--seconds", type=float, default=DEMO_SECONDS, help="wall seconds of the three phases together"
    )
    ap.add_argument("--no-render", action="store_true", help="skip the raycaster (no GL needed)")
    args = ap.parse_args(argv)

    from riftd.core.logs import setup_logging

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

    from riftd.api import shm
    from riftd.api.client import Client
    from riftd.api.server import Server
    from riftd.cli.commands.watch import build_table
    from riftd.cli.service import renderer_factory
    from riftd.daemon.config import Config
    from riftd.daemon.pipeline import Pipeline
    from riftd.drivers.dk2.replay import ReplaySource

    config = Config.load(paths.config_file("riftd.toml"))  # the bundled defaults, whatever the user has
    config.set({"render": {"budget_ms": DEMO_BUDGET_MS, "mode": PHASE_MODES[0]}})
    capture = paths.bundled_capture()
    source = ReplaySource(capture, speed=1.0, loop=True)
    pipeline = Pipeline(
        source,
        config,
        renderer_factory=renderer_factory(render),
        realtime=True,
    )
    sockdir = Path(tempfile.mkdtemp(prefix="riftd-demo-"))
    sock = sockdir / "riftd.sock"
    server = Server(pipeline, sock, snapshot_dir=out / "frames", pose_channel=shm.attach(pipeline, sock))
    console = Console()
    console.print(
        f"[bold]riftd demo[/]: replaying {capture.name} (real time, looping; rendering "
        f"{'on' if render else 'off'}), then {len(PHASE_MODES)} phases of {seconds / len(PHASE_MODES):g} s "
        f"({', '.join(PHASE_MODES)}), API on {sock}"
    )
    t_open = time.monotonic()
    pipeline.start()
    server.start()
    calls: list[dict[str, Any]] = []
    phase_s = seconds / len(PHASE_MODES)
    phases: list[dict[str, Any]] = []  # {mode, t0, t1} in wall seconds
    first_pose_s = None
    try:
        with Client(sock, timeout=30) as client, Live(console=console, refresh_per_second=4) as live:
            calls.append({"method": "version", "result": client.call("version")})
            pose = None
            while not pipeline.finished:
                status, stats = client.call("status"), client.call("stats")
                try:
                    pose = client.call("pose")
                    if first_pose_s is None:
                        first_pose_s = time.monotonic() - t_open
                except Exception:
                    pose = None
                live.update(build_table(status, stats, pose))
                now = time.monotonic()
                started = stats["frames"] > 0 or not render or now - t_open > FIRST_FRAME_TIMEOUT_S
                if started and (not phases or now - phases[-1]["t0"] >= phase_s):
                    if phases:
                        phases[-1]["t1"] = now
                        if render:  # the phase's newest frame, in frames/
                            name = f"phase{len(phases)}_{phases[-1]['mode']}.png"
                            snap = client.call("snapshot", name=name)
                            calls.append({"method": "snapshot", "result": snap})
                            now = time.monotonic()  # the next phase starts after the read-back
                    if len(phases) == len(PHASE_MODES):
                        break
                    mode = PHASE_MODES[len(phases)]
                    res = client.call("config.set", **{"render.mode": mode})
                    calls.append({"method": "config.set", "params": {"render.mode": mode}, "result": res})
                    phases.append({"mode": mode, "t0": now, "first_frame": res.get("applies_from_frame")})
                time.sleep(0.1)
            pipeline.stop()  # the frame thread finishes its frame; the socket keeps serving
            pipeline.wait(60)
            final = {
                "status": client.call("status"),
                "stats": client.call("stats"),
                "frames": client.call("frames", last=config["render.ring_frames"]),
            }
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
        first_pose_s=first_pose_s,
        phases=_phase_stats(phases, final["frames"]),
    )
    return final


def _phase_stats(phases: list[dict[str, Any]], frames: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per phase: frames rendered in its mode, their rate over the phase's wall time, and the
    governor's state after its last frame (budget, chosen settings, headroom, floor)."""
    out = []
    for ph in phases:
        fs = [f for f in frames if f["mode"] == ph["mode"] and f.get("rendered")]
        wall = ph.get("t1", ph["t0"]) - ph["t0"]
        gov = fs[-1].get("governor") if fs else None
        out.append(
            {
                "mode": ph["mode"],
                "fps": len(fs) / wall if wall > 0 else 0.0,
                "frames": len(fs),
                "seconds": wall,
                "governor": gov,
            }
        )
    return out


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
        f"Replayed `{Path(r['capture']).name}` in real time ({r['seconds']:g} s of phases), rendering "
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
    lines += [
        "",
        "## Phases (equal wall time each; the governor may lower density to keep the frame rate)",
        "",
        "| mode | frames | fps | governor: budget, rung, chosen settings, last frame |",
        "|---|---:|---:|---|",
    ]
    for ph in r.get("phases", []):
        g = ph["governor"]
        gs = (
            ("no frame rendered" if not ph["frames"] else "off")
            if not g
            else f"{g['budget_ms']:.0f} ms, rung {g['level']}/{g['levels'] - 1}, {_choice(g['choice'])}, "
            f"last frame {_fmt(g['wall_ms'])} ms{' (at its floor)' if g['at_floor'] else ''}"
        )
        lines.append(f"| {ph['mode']} | {ph['frames']} | {ph['fps']:.1f} | {gs} |")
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


def _choice(c: dict[str, Any]) -> str:
    keep = ("chroma", "min_spacing", "density", "tiers", "fovea_deg")
    return ", ".join(f"{k} {c[k]}" for k in keep if c.get(k) is not None)


def _finite(v: Any) -> bool:
    try:
        json.dumps(v, allow_nan=False, default=str)
        return True
    except ValueError:
        return False


if __name__ == "__main__":
    sys.exit(main())
