"""`riftd hil PROFILE.toml --rig DIALECT:URL`: run a motion profile on a rig with the headset on it and
report tracking error, lag, drift and motion-to-photon latency against physical ground truth
(docs/hil.md). `riftd hil --replay RUN_DIR` recomputes the report from a run's files."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from riftd.core.errors import UserError

if TYPE_CHECKING:
    from riftd.hil.bench import Bench


def _triple(text: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise UserError(f"expected three numbers R,P,Y, got {text!r}") from None
    if len(v) != 3:
        raise UserError(f"expected three numbers R,P,Y, got {text!r}")
    return (v[0], v[1], v[2])


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "hil",
        help="hardware in the loop: drive a motion rig, measure tracking and latency",
        description="Drive a motion rig through a profile with the headset mounted on it; record the "
        "headset, the rig's positions, the frames and the light probe into --out; write report.md/json.",
    )
    p.add_argument("profile", nargs="?", help="motion profile TOML (e.g. configs/hil/sweep-60s.toml)")
    p.add_argument("--rig", help="DIALECT:URL, e.g. grbl:/dev/ttyUSB0, servo:socket://host:port")
    p.add_argument("--headset", default="dk2:", help="headset source spec (default dk2:), or 'sim'")
    p.add_argument("--probe", help="light probe: a serial URL, or 'sim' (with --headset sim)")
    g = p.add_argument_group("the probe patch on a real headset (with --probe URL)")
    g.add_argument(
        "--display",
        default="auto",
        metavar="auto|NAME|window",
        help="where the patch frames go: auto = the DK2's monitor (default; an error if none is found), "
        "NAME = that monitor, window = a desktop window (development)",
    )
    g.add_argument(
        "--probe-patch",
        default="left",
        metavar="left|right|px:X,Y|frac:X,Y",
        help="the patch's centre in the 1920 x 1080 landscape frame: a lens' centre (default left), "
        "pixels, or fractions of the width and height",
    )
    g.add_argument("--probe-patch-px", type=int, default=None, help="side of the square patch in pixels")
    p.add_argument("--out", help="run folder (default hil-runs/<profile>-<time>)")
    p.add_argument("--force", action="store_true", help="reuse a non-empty --out folder")
    p.add_argument("--unlock", action="store_true", help="send $X if the rig is in alarm (check it first)")
    p.add_argument("--replay", metavar="RUN_DIR", help="recompute the report of a recorded run")
    p.add_argument(
        "--no-plots", action="store_true", help="write report.json and report.md without the plots"
    )
    g = p.add_argument_group("simulated headset and probe")
    g.add_argument("--sim-mount-rpy-deg", default="0,0,0", help="mounting rotation R,P,Y in degrees")
    g.add_argument("--sim-delay-ms", type=float, default=0.0, help="IMU delay behind the rig (ms)")
    g.add_argument("--sim-probe-delay-ms", type=float, default=13.0, help="vsync to light at the probe (ms)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.replay:
        return _replay(Path(args.replay), not args.no_plots)
    if not args.profile or not args.rig:
        raise UserError("give a PROFILE and --rig DIALECT:URL (or --replay RUN_DIR)")
    from riftd.hil.profile import ProfileError, load_profile
    from riftd.hil.runner import HilOptions, run_hil

    try:
        profile = load_profile(args.profile)
    except ProfileError as exc:
        raise UserError(str(exc)) from None
    patch_px = _check_options(args)
    out = Path(args.out or f"hil-runs/{profile.name}-{time.strftime('%Y%m%d-%H%M%S')}")
    if out.exists() and any(out.iterdir()) and not args.force:
        raise UserError(f"{out} is not empty; pass --force to reuse it")
    bench = _bench(args)
    print(
        f"riftd hil: {profile.name} (~{profile.duration_s:.0f} s, {len(profile.steps)} steps) on {args.rig}, "
        f"headset {args.headset}{', probe ' + args.probe if args.probe else ''}; recording to {out}",
        file=sys.stderr,
    )
    try:
        with _sigterm_stops_the_run():
            outcome = run_hil(
                HilOptions(
                    profile,
                    args.rig,
                    out,
                    headset=args.headset,
                    probe=args.probe,
                    bench=bench,
                    unlock=args.unlock,
                    display=args.display,
                    patch=args.probe_patch,
                    patch_px=patch_px,
                )
            )
    except ValueError as exc:  # a bad rig spec
        raise UserError(str(exc)) from None
    where = _report(out, not args.no_plots)
    if outcome.ok:
        print(where)
        return 0
    print(
        f"riftd hil: stopped after {outcome.elapsed_s:.1f} s ({outcome.steps_done}/{len(profile.steps)} steps): "
        f"{outcome.reason}; what was recorded is in {out} ({where})",
        file=sys.stderr,
    )
    if outcome.interrupted:
        return 143 if "SIGTERM" in outcome.reason else 130
    return 1


@contextmanager
def _sigterm_stops_the_run() -> Iterator[None]:
    """SIGTERM (``timeout``, a service manager) during the run raises ``Terminated`` in the main thread,
    which the runner handles as Ctrl-C: rig stopped, the partial report written. The previous handler
    is put back after the run (and nothing is installed off the main thread, where Python cannot)."""
    from riftd.hil.run_state import Terminated

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(_signum: int, _frame: FrameType | None) -> None:
        raise Terminated()

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


def _replay(run_dir: Path, plots: bool) -> int:
    from riftd.hil.analysis import AnalysisError
    from riftd.hil.report import summary_lines, write_report

    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: not a folder")
    try:
        rep = write_report(run_dir, plots)
    except AnalysisError as exc:
        raise UserError(str(exc)) from None
    for line in summary_lines(rep):
        print(line)
    print(f"report: {run_dir / 'report.md'}")
    return 0


def _report(out: Path, plots: bool) -> str:
    """Write the run's report; print its summary. Returns where it is (or why there is none)."""
    from riftd.hil.analysis import AnalysisError
    from riftd.hil.report import summary_lines, write_report

    try:
        rep = write_report(out, plots)
    except AnalysisError as exc:
        return f"no report: {exc}"
    for line in summary_lines(rep):
        print(line)
    return f"report: {out / 'report.md'}"


def _check_options(args: argparse.Namespace) -> int:
    """Refuse contradicting options before anything is connected; returns the patch size (px)."""
    from riftd.hil.panel import DEFAULT_PATCH_PX, PatchError, place_patch

    if args.sim_delay_ms < 0 or args.sim_delay_ms > 200:
        raise UserError("--sim-delay-ms must be within [0, 200]")
    patch_px: int = DEFAULT_PATCH_PX if args.probe_patch_px is None else args.probe_patch_px
    real_probe = bool(args.probe) and args.headset != "sim"
    if real_probe:
        if args.probe == "sim":
            raise UserError("--probe sim watches the simulated panel: it needs --headset sim")
        _check_display(args.display)
        try:
            place_patch(args.probe_patch, patch_px)
        except PatchError as exc:
            raise UserError(str(exc)) from None
    elif args.display != "auto" or args.probe_patch != "left" or args.probe_patch_px is not None:
        raise UserError(
            "--display and --probe-patch place the probe patch on a real headset: they need --probe URL "
            "and a real --headset (the simulated panel has no window)"
        )
    if args.headset != "sim" and (args.sim_delay_ms or args.sim_mount_rpy_deg != "0,0,0"):
        raise UserError("--sim-* options need --headset sim")
    return patch_px


def _bench(args: argparse.Namespace) -> Bench:
    """The real devices, or with ``--headset sim`` the simulated bench (and probe, with ``--probe sim``)."""
    from riftd.hil.bench import RealBench

    if args.headset != "sim":
        return RealBench(args.headset, args.probe)
    from riftd.sim.bench import SimBench, SimOptions

    sim = SimOptions(
        mount_rpy_deg=_triple(args.sim_mount_rpy_deg),
        delay_ms=args.sim_delay_ms,
        probe_delay_ms=args.sim_probe_delay_ms,
    )
    return SimBench(sim, probe=args.probe)


def _check_display(spec: str) -> None:
    """Refuse at once when no window can open (before the rig is touched): no display server, or
    ``none``. Finding the DK2's monitor is the runner's (it opens the window): it stops with the reason."""
    from riftd.render.displays import display_server_available

    if spec == "none":
        raise UserError("--display none: the probe patch needs a window on the DK2's monitor")
    if not display_server_available():
        raise UserError(
            "the probe patch needs a window on the DK2's monitor, but there is no display server "
            "($DISPLAY and $WAYLAND_DISPLAY are unset); run riftd hil in the desktop session the DK2 "
            "is part of (extended mode), e.g. DISPLAY=:0"
        )
