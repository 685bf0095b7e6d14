"""`riftd bench latency`: the FrameID loop with injected scan-out delays, measured like a real DK2 run.

For each injected delay the daemon runs as `riftd run --display window` would on a headset: the
pipeline reads a ``FakeHeadset`` through Dk2Link in this process (its reader thread, the tracker), while
the raycaster renders and presents in its own lower-priority render process into a window (a private
Xvfb when there is no display and Xvfb is installed). The headset echoes the FrameID of the pixel each
presented frame really showed, with that delay, on its own drifting clock; riftd's estimator recovers
the delay through the clock mapping. So the renderer runs, and the sensor path is the daemon's.
``--synthetic`` runs the numpy-only simulation (jitter, stalls, wrap) instead. Prints a table (with the
machine's load) and writes ``latency_bench.json`` (+ one histogram per delay) into ``--out``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from riftd.cli.args import Subparsers

if TYPE_CHECKING:
    from riftd.latency.tracker import LatencyTracker


def add_parser(bsub: Subparsers) -> None:
    p = bsub.add_parser("latency", help="FrameID latency loop: injected scan-out delays vs measured")
    p.add_argument("--delays", default="5,13,30", help="injected scan-out delays in ms (default 5,13,30)")
    p.add_argument(
        "--seconds", type=float, default=6.0, help="seconds per delay once frames are matched (default 6)"
    )
    p.add_argument("--synthetic", action="store_true", help="numpy simulation only (no window, no GL)")
    p.add_argument(
        "--out",
        metavar="DIR",
        default="reports/bench-latency",
        help="report folder (default reports/bench-latency, beside the other benchmarks' reports)",
    )
    p.set_defaults(func=run)


@contextlib.contextmanager
def _display() -> Iterator[str | None]:
    """$DISPLAY as it is, or a private Xvfb for the duration."""
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        yield os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        return
    exe = shutil.which("Xvfb")
    if exe is None:
        raise SystemExit(
            "riftd bench latency: no display server and no Xvfb (apt-get install xvfb), or use --synthetic"
        )
    r, w = os.pipe()
    proc = subprocess.Popen(
        [exe, "-displayfd", str(w), "-screen", "0", "1024x1024x24", "-nolisten", "tcp"],
        pass_fds=(w,),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    os.close(w)
    with os.fdopen(r) as f:
        number = f.readline().strip()
    os.environ["DISPLAY"] = f":{number}"
    try:
        yield os.environ["DISPLAY"]
    finally:
        del os.environ["DISPLAY"]
        proc.terminate()
        proc.wait(5)


def _row(delay_ms: float, tracker: LatencyTracker, extra: dict[str, Any]) -> dict[str, Any]:
    from riftd.cli.replies import Reply

    m = tracker.matches()
    stats = Reply.of(tracker.stats(), "latency stats")
    stages = stats.maybe_obj("stages")
    present = stages.maybe_obj("present_to_vsync_ms") if stages is not None else None
    clock = stats.maybe_obj("clock")
    settled = m[m["t_vsync_device_s"] > (m["t_vsync_device_s"][0] + 0.5 if len(m) else 0)]
    err = (settled["present_to_vsync_s"] - delay_ms * 1e-3) * 1e3
    return {
        "injected_ms": delay_ms,
        "matched": stats.raw("matched"),
        "present_to_vsync_p50_ms": present.maybe_number("p50") if present is not None else None,
        "max_abs_error_ms": float(np.max(np.abs(err))) if err.size else None,
        "motion_to_photon_p50_ms": stats.raw("p50"),
        "motion_to_photon_p99_ms": stats.raw("p99"),
        "skew_ppm": clock.raw("skew_ppm", None) if clock is not None else None,
        "counters": stats.raw("counters"),
        **extra,
    }


#: the render process's start (process, context, shader compiles) on a busy 2-core machine
STARTUP_TIMEOUT_S = 180.0


#: how long a run may go on past ``seconds`` to reach ``min_matched`` frames (a starved renderer)
MIN_MATCHED_WAIT_S = 60.0


def _daemon_run(
    delay_s: float, seconds: float, min_matched: int = 0
) -> tuple[LatencyTracker, dict[str, Any]]:
    """One injected delay through the daemon's own path; (its latency tracker, extra row fields).

    The window is ``seconds`` long, or longer, up to MIN_MATCHED_WAIT_S more, until ``min_matched``
    frames were matched in it: the render process yields the CPU to everything else, so on a busy
    machine it may present only a few frames a second."""
    import time

    from riftd.cli.service import renderer_factory
    from riftd.daemon.config import Config
    from riftd.daemon.latency_stage import LatencyStage
    from riftd.daemon.pipeline import Pipeline
    from riftd.daemon.present import PresentStage
    from riftd.drivers.dk2.link import Dk2Link
    from riftd.sim.dk2 import FakeHidModule
    from riftd.sim.latency_headset import FakeHeadset

    headset = FakeHeadset(delay_s=delay_s, skew=120e-6)
    link = Dk2Link(hid_module=FakeHidModule(headset))
    stage = PresentStage("window", link)
    stage.delivered_listeners.append(headset.delivered)  # the headset sees what the window showed
    latency = LatencyStage(link, display=stage.display)
    config = Config.load(None, {"render.fps": 75})
    pipeline = Pipeline(
        link,
        config,
        renderer_factory=renderer_factory(True, stage.display),
        realtime=True,
        stages=(stage, latency),
    )
    tracker = latency.tracker
    assert tracker is not None  # a live latency tester and a window: measured
    pipeline.start()
    try:
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while time.monotonic() < deadline and not pipeline.finished and not tracker.matches().size:
            time.sleep(0.2)
        load0, cpu0 = os.getloadavg()[0], os.times()
        dropped0, lost0 = headset.dropped, pipeline.source.stats.dropped_samples
        t_end = time.monotonic() + seconds
        matched0 = tracker.matches().size
        while not pipeline.finished and (
            time.monotonic() < t_end
            or (
                tracker.matches().size - matched0 < min_matched
                and time.monotonic() < t_end + MIN_MATCHED_WAIT_S
            )
        ):
            time.sleep(0.2)
        stats = pipeline.stats()
        lost1, dropped1 = pipeline.source.stats.dropped_samples, headset.dropped
    finally:
        pipeline.stop()
        pipeline.join(30)
    cpu1 = os.times()
    whole = pipeline.source.stats.dropped_samples  # every report the fake dropped, seen as a gap or not
    if pipeline.error:
        raise SystemExit(f"riftd bench latency: the daemon failed: {pipeline.error}")
    display, governor = stats.get("display"), stats.get("governor")
    return tracker, {
        "mode": "daemon",
        "frames_presented": display.get("presented") if isinstance(display, dict) else None,
        # Over the measured window (start-up, renderer loading included, is not the steady state):
        "samples_lost": lost1 - lost0,
        "fps": stats["fps"],
        "reports_dropped": dropped1 - dropped0,
        # Over the whole run: what the headset dropped against what the daemon counted as lost.
        "run_reports_dropped": headset.dropped,
        "run_samples_lost": whole,
        "late_deliveries": headset.late_deliveries,
        "load_average_1m": [load0, os.getloadavg()[0]],
        "daemon_process_cpu_s": (cpu1.user + cpu1.system) - (cpu0.user + cpu0.system),
        "governor": governor.get("choice") if isinstance(governor, dict) else None,
    }


def run(ns: argparse.Namespace) -> int:
    from riftd.latency import plot_histogram

    delays_text: str = ns.delays
    seconds: float = ns.seconds
    synthetic: bool = ns.synthetic
    try:
        delays = [float(x) for x in delays_text.split(",") if x.strip()]
    except ValueError:
        print(f"riftd bench latency: --delays wants numbers in ms, got {delays_text!r}", file=sys.stderr)
        return 2
    out = Path(ns.out)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    if synthetic:
        from riftd.latency import analyze
        from riftd.sim.latency_headset import synthetic_run

        for i, d in enumerate(delays):
            print(f"[{i + 1}/{len(delays)}] synthetic {d:g} ms ...", file=sys.stderr)
            run_ = synthetic_run(d * 1e-3, seconds=max(seconds, 3.0), seed=i)
            tracker = analyze(run_.reports, run_.frames)
            rows.append(_row(d, tracker, {"mode": "synthetic"}))
            plot_histogram(tracker.matches(), out / f"latency_hist_{d:g}ms.png", tracker.timing)
    else:
        with _display() as disp:
            for i, d in enumerate(delays):
                print(
                    f"[{i + 1}/{len(delays)}] daemon loop {d:g} ms for {seconds:g} s on {disp} ...",
                    file=sys.stderr,
                )
                tracker, extra = _daemon_run(d * 1e-3, seconds)
                rows.append(_row(d, tracker, extra))
                plot_histogram(tracker.matches(), out / f"latency_hist_{d:g}ms.png", tracker.timing)
    machine = (
        f"{platform.node()} {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}"
    )
    from riftd.core import paths
    from riftd.daemon.config import Config
    from riftd.daemon.governor import budget_from_config

    cfg = Config.load(paths.config_file("riftd.toml"))
    budget = budget_from_config(cfg["render.budget_ms"], cfg["render.fps"])
    load = os.getloadavg()
    (out / "latency_bench.json").write_text(
        json.dumps(
            {"machine": machine, "load_average": load, "governor_budget_ms": budget, "rows": rows}, indent=1
        )
    )
    print(f"riftd bench latency ({rows[0]['mode'] if rows else '-'}; {machine})")
    print(
        f"machine load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1 / 5 / 15 min) on {os.cpu_count()} CPUs; "
        f"the governor's frame budget {budget:.1f} ms (render.budget_ms) for comparison with motion-to-photon"
    )
    print(
        f"{'injected':>9} {'matched':>8} {'measured p50':>13} {'max |err|':>10} {'MTP p50':>8} {'MTP p99':>8} {'skew':>8}"
    )
    ok = True
    for r in rows:
        err = r["max_abs_error_ms"]
        ok &= err is not None and err < 1.0
        print(
            f"{r['injected_ms']:>7.1f}ms {r['matched']:>8} {r['present_to_vsync_p50_ms'] or float('nan'):>11.3f}ms "
            f"{err if err is not None else float('nan'):>8.3f}ms {r['motion_to_photon_p50_ms'] or float('nan'):>6.1f}ms "
            f"{r['motion_to_photon_p99_ms'] or float('nan'):>6.1f}ms {r['skew_ppm'] or 0:>+6.0f}ppm"
            + (
                f"  IN reports dropped {r['reports_dropped']}, samples lost {r['samples_lost']}, "
                f"frames told late {r['late_deliveries']}, {r['fps']:.1f} fps rendered, "
                f"load {r['load_average_1m'][0]:.1f}->{r['load_average_1m'][1]:.1f}"
                if "reports_dropped" in r
                else ""
            )
        )
        ok &= r.get("reports_dropped", 0) == 0 and not r.get("samples_lost")
    print(
        f"target: every frame within 1 ms of the injected delay: {'met' if ok else 'NOT met'} "
        f"(with no IN report dropped: {sum(r.get('reports_dropped', 0) for r in rows)} dropped); report in {out}"
    )
    return 0 if ok else 1
