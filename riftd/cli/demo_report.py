"""The demo's report: report.md (pipeline, ray table, phases, by mode, frames, how to try the API) and
stats.json (what the run read back through the API, as it came, plus the phases)."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

from riftd.cli.replies import Frame, Governor, Reply, Stats, Status, frames
from riftd.core.contracts import JsonObject
from riftd.daemon.traced import describe


@dataclass(frozen=True)
class PhaseStats:
    """One phase: frames rendered in its mode, their rate over its wall time, the governor after its
    last frame (as the frame record showed it; None: governor off or no frame)."""

    mode: str
    fps: float
    frames: int
    seconds: float
    governor: JsonObject | None


@dataclass
class DemoResult:
    """What a demo run gathered. ``status``, ``stats`` and ``frames`` are the API's replies as they
    came (stats.json keeps them whole); the report reads them through riftd.cli.replies."""

    status: object
    stats: object
    frames: object
    calls: list[JsonObject]
    render: bool
    seconds: float
    capture: str
    continuity: dict[str, int]
    config: JsonObject
    first_pose_s: float | None
    phases: list[PhaseStats]
    gl_renderer: str | None = None
    demo_wall_s: float = 0.0
    first_frame_s: float | None = None  # wall seconds from the start to the first rendered frame

    def as_json(self) -> JsonObject:
        """stats.json: these keys in this order."""
        return {
            "status": self.status,
            "stats": self.stats,
            "frames": self.frames,
            "calls": self.calls,
            "render": self.render,
            "seconds": self.seconds,
            "capture": self.capture,
            "continuity": self.continuity,
            "config": self.config,
            "first_pose_s": self.first_pose_s,
            "phases": [asdict(p) for p in self.phases],
            "gl_renderer": self.gl_renderer,
            "demo_wall_s": self.demo_wall_s,
            "first_frame_s": self.first_frame_s,
        }


def _fmt(v: float | None) -> str:
    if v is None or not math.isfinite(v):
        return "n/a"
    return f"{v:.1f}"


def _choice(c: JsonObject, level: int) -> str:
    """What the phase's last frame traced (the governor's choice), in words, its floats rounded."""
    return describe(c, level) if level > 0 else f"{describe(c)} (as configured)"


def _start(r: DemoResult) -> str:
    """When the renderer was ready (the replay's clock starts then: the first pose) and the first frame
    came, in seconds from the start."""
    ready, first = r.first_pose_s, r.first_frame_s
    if first is None:
        return "no frame rendered"
    if ready is None:
        return f"first frame {first:.1f} s after the start"
    return f"ready {ready:.1f} s after the start; first frame {first - ready:.1f} s after ready"


def _pipeline_section(r: DemoResult, st: Status, stats: Stats) -> list[str]:
    rendering = f"on (moderngl compute raycaster on {r.gl_renderer})" if r.render else "off"
    return [
        "# riftd demo report",
        "",
        f"Replayed `{Path(r.capture).name}` in real time ({r.seconds:g} s of phases), rendering "
        f"{rendering}, the socket API serving throughout; demo wall time {r.demo_wall_s:.1f} s.",
        "",
        "## Pipeline",
        "",
        "| what | value |",
        "|---|---|",
        f"| IMU samples tracked | {st.samples:,} |",
        f"| dropped by the link / malformed reports | {st.dropped_samples} / {st.malformed_reports} |",
        f"| samples lost in the pipeline | {r.continuity['lost_in_pipeline']} |",
        f"| frames rendered | {stats.frames} (target {stats.target_fps} Hz; {stats.skipped_frames} slots "
        f"skipped because the renderer was slower) |",
        f"| render rate (wall clock) | {stats.fps:.2f} fps |",
        f"| renderer ready / first frame | {_start(r)} |",
        f"| rays traced in total | {stats.rays_total:,} |",
    ]


def _ray_table(fs: list[Frame]) -> list[str]:
    lines = [
        "",
        "## Ray table (per frame)",
        "",
        "| frame | t (s) | mode | primary | left | right | by tier | shadow | reflection | reconstructed px | wall ms | prediction ms |",
        "|---:|---:|---|---:|---:|---:|---|---:|---:|---:|---:|---:|",
    ]
    t0 = fs[0].t if fs else 0.0
    for f in fs:
        ry = f.rays
        tiers = ", ".join(f"{k}: {v:,}" for k, v in ry.primary_by_tier.items()) or "-"
        g = f.governor
        mode = f.mode if g is None or g.level == 0 else f"{f.mode} (governor rung {g.level})"
        if f.temporal is not None:
            mode += f", {f.temporal.frames_accumulated} accumulated ({f.temporal.reset_reason})"
        lines.append(
            f"| {f.index} | {f.t - t0:.3f} | {mode} | {ry.primary:,} | {ry.primary_by_eye[0]:,} | "
            f"{ry.primary_by_eye[1]:,} | {tiers} | {ry.shadow:,} | {ry.reflection:,} | "
            f"{f.pixels_reconstructed:,} | {_fmt(f.wall_ms)} | {f.prediction_s * 1e3:.1f} |"
        )
    return lines


def _phase_table(phases: list[PhaseStats]) -> list[str]:
    lines = [
        "",
        "## Phases (equal wall time each; the governor may lower density to keep the frame rate)",
        "",
        "| mode | frames | fps | governor: budget, rung, chosen settings, last frame |",
        "|---|---:|---:|---|",
    ]
    for ph in phases:
        g = None if ph.governor is None else Governor.parse(Reply.of(ph.governor, "frames[].governor"))
        gs = (
            ("no frame rendered" if not ph.frames else "off")
            if not g
            else f"{g.budget_ms:.0f} ms, rung {g.level}/{g.levels - 1}, traced {_choice(g.choice, g.level)}, "
            f"last frame {_fmt(g.wall_ms)} ms{' (at its floor)' if g.at_floor else ''}"
        )
        lines.append(f"| {ph.mode} | {ph.frames} | {ph.fps:.1f} | {gs} |")
    return lines


def _by_mode(fs: list[Frame]) -> list[str]:
    by_mode: dict[str, list[Frame]] = {}
    for f in fs:
        by_mode.setdefault(f.mode, []).append(f)
    lines = [
        "",
        "## By sampling mode",
        "",
        "| mode | frames | primary rays / frame | mean wall ms |",
        "|---|---:|---:|---:|",
    ]
    for mode, group in by_mode.items():
        prim = sum(f.rays.primary for f in group) / len(group)
        wall = sum(f.wall_ms for f in group) / len(group)
        lines.append(f"| {mode} | {len(group)} | {prim:,.0f} | {wall:.1f} |")
    return lines


_TRY_THE_API = [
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


def report_text(r: DemoResult, pngs: list[str]) -> str:
    """report.md for ``r``; ``pngs``: the frame files written (names in frames/)."""
    fs = frames(r.frames)
    lines = _pipeline_section(r, Status.parse(r.status), Stats.parse(r.stats))
    lines += _ray_table(fs) + _phase_table(r.phases) + _by_mode(fs)
    lines += ["", "## Frames (both eyes, 1920x1080 as on the DK2 panel)", ""]
    lines += [f"![{p}](frames/{p})" for p in pngs[:6]] or ["(rendering was off)"]
    return "\n".join(lines + _TRY_THE_API)


def _finite(v: object) -> bool:
    try:
        json.dumps(v, allow_nan=False, default=str)
        return True
    except ValueError:
        return False


def write_report(out: Path, r: DemoResult) -> None:
    """report.md and stats.json into ``out`` (strict JSON: a NaN or infinity is written as null)."""
    from riftd.api.rpc import json_safe

    pngs = sorted(p.name for p in (out / "frames").glob("*.png"))
    (out / "report.md").write_text(report_text(r, pngs))
    data = r.as_json()
    (out / "stats.json").write_text(
        json.dumps(data, indent=2, default=str, allow_nan=False)
        if _finite(data)
        else json.dumps(json_safe(data), indent=2, default=str)
    )
