"""``riftd hil``'s loop: drive the rig through a profile while recording the headset, the rig's reported
positions, the presented frames and the light probe; stop safely on any failure; then report.

The headset, the probe and the panel come from a ``riftd.hil.bench.Bench`` (real devices by default;
the command line injects the simulated bench). Threads: the main thread sequences the profile (moves
are sent ``rig.lead_s`` ahead of their planned start, rests wait), a reader thread drains the headset
link into the capture, a presenter thread makes 75 Hz frames whose probe patch turns white on the
latency trigger (``riftd.hil.presenter``: on the bench's simulated panel, or with a real headset and a
probe in a window on the DK2's monitor), a probe thread drains the light probe, and a progress thread
prints the segment, elapsed time and rig state. The window is opened before the rig is connected, so a
missing display or DK2 monitor stops the run before anything moves. Any failure (a rig error, a dead
headset or probe, Ctrl-C) stops the rig at once (``Rig.stop``), keeps what was recorded, and ends with
one line saying why.
"""

from __future__ import annotations

import logging
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from riftd.core.sensor import RecordableSource
from riftd.drivers.probe import LightProbe
from riftd.drivers.rig import AxisMap, Rig, RigError, RigTimeout, fmt_pos, open_rig
from riftd.drivers.usbmon import CaptureWriter
from riftd.hil.bench import Bench, HeadsetSide, RealBench
from riftd.hil.following import ARRIVE_TOL_DEG, commanded, following, not_performed
from riftd.hil.panel import DEFAULT_PATCH_PX, PresentedPatch, place_patch
from riftd.hil.presenter import PanelFailed, PresenterThread, open_window_panel
from riftd.hil.profile import Profile, ProfileError, check_against_rig
from riftd.hil.recorder import RunRecorder
from riftd.hil.run_state import RunState, Stopped, Terminated, start_thread

log = logging.getLogger("riftd.hil")


@dataclass
class HilOptions:
    profile: Profile
    rig: str  # DIALECT:URL
    out: Path
    headset: str = "dk2:"  # a source spec, or "sim" (recorded in run.json)
    probe: str | None = None  # a pyserial URL, or "sim" (recorded in run.json)
    #: the headset and probe; None: ``RealBench(headset, probe)``
    bench: Bench | None = None
    # With a real headset and a probe: the window's display (``--display auto|NAME|window``), the patch
    # (``riftd.hil.panel.place_patch``) and the HMD config (rotation, lens centres, scan timing).
    display: str = "auto"
    patch: str = "left"
    patch_px: int = DEFAULT_PATCH_PX
    hmd_config: str | None = None
    #: ``fn(PresentedPatch)`` per frame the window presented (simulated devices in tests watch here)
    panel_listeners: list[Callable[[PresentedPatch], None]] = field(default_factory=list)
    unlock: bool = False
    stream: TextIO | None = None  # progress output (default: sys.stderr at run time)
    settle_s: float = 0.5


@dataclass
class RunOutcome:
    ok: bool
    reason: str
    interrupted: bool = False
    elapsed_s: float = 0.0
    steps_done: int = 0


@dataclass
class _Run:
    """One run's devices and threads, as far as they got (closed in ``_finish``)."""

    opts: HilOptions
    bench: Bench
    rig: Rig
    rec: RunRecorder
    state: RunState = field(default_factory=RunState)
    t0: float = field(default_factory=time.monotonic)
    threads: list[threading.Thread] = field(default_factory=list)
    panels: list[PresenterThread] = field(default_factory=list)
    headset: HeadsetSide | None = None
    writer: CaptureWriter | None = None
    probe: LightProbe | None = None
    rig_connected: bool = False

    @property
    def stream(self) -> TextIO:
        return self.opts.stream or sys.stderr


def run_hil(opts: HilOptions) -> RunOutcome:
    """Run the profile; the caller then builds the report from ``opts.out``."""
    run = _start(opts)
    outcome = RunOutcome(False, "not started")
    stop_note = ""
    try:
        _drive(run)
        outcome = RunOutcome(True, "profile complete", steps_done=len(opts.profile.steps))
    except Terminated:
        stop_note = _stop_rig(run)
        outcome = RunOutcome(False, "terminated (SIGTERM)", interrupted=True)
    except KeyboardInterrupt:
        stop_note = _stop_rig(run)
        outcome = RunOutcome(False, "interrupted (Ctrl-C)", interrupted=True)
    except RigError as exc:
        stop_note = _stop_rig(run)
        outcome = RunOutcome(False, str(exc))
    except (ProfileError, PanelFailed) as exc:
        outcome = RunOutcome(False, f"{exc}; nothing was moved")
    except Stopped:
        stop_note = _stop_rig(run)
        outcome = RunOutcome(False, run.state.failure or "stopped")
    except Exception as exc:  # anything else must still stop the rig first
        stop_note = _stop_rig(run)
        if not isinstance(exc, (ValueError, OSError)):
            log.exception("unexpected error during the HIL run")
        outcome = RunOutcome(False, f"{type(exc).__name__}: {exc}")
    finally:
        _finish(run, outcome, stop_note)
    return outcome


def _start(opts: HilOptions) -> _Run:
    prof = opts.profile
    bench = opts.bench or RealBench(opts.headset, opts.probe)
    rec = RunRecorder(opts.out)
    rec.meta = {
        "profile": prof.path,
        "profile_name": prof.name,
        "rig": opts.rig,
        "headset": opts.headset,
        "probe": opts.probe,
        "latency": prof.latency.as_dict(),
        "started_unix": time.time(),
    }
    rec.meta.update(bench.meta())
    rec.write_meta()
    rig = open_rig(
        opts.rig,
        AxisMap(prof.axes, prof.signs),
        poll_hz=prof.poll_hz,
        soft_limits_deg=prof.range_deg,
        max_rate_dps=prof.max_rate_dps,
        max_accel_dps2=prof.max_accel_dps2,
        stall_s=prof.stall_s,
    )
    run = _Run(opts, bench, rig, rec)
    rec.meta["started_monotonic"] = run.t0  # the host clock of rig.csv and commands.csv at the start
    return run


def _stop_rig(run: _Run) -> str:
    return run.rig.stop() if run.rig_connected else ""


def _drive(run: _Run) -> None:
    """Everything up to the profile's end: window, rig, headset, probe, threads, steps."""
    opts, prof, rig, rec, state = run.opts, run.opts.profile, run.rig, run.rec, run.state
    if run.bench.needs_window:  # the patch goes on the real headset's panel, in a window
        placement = place_patch(opts.patch, opts.patch_px, opts.hmd_config)
        rec.meta["patch"] = placement.as_dict()
        listeners = opts.panel_listeners

        def window() -> PresenterThread:
            return PresenterThread(
                lambda: open_window_panel(opts.display, placement, opts.hmd_config, listeners),
                time.monotonic,
                prof.latency,
                rec,
                state,
            )

        run.panels.append(window())
        run.threads.append(run.panels[0].thread)
        run.panels[0].wait_open(30.0)
    rig.connect(unlock=opts.unlock)
    run.rig_connected = True
    rig.add_listener(rec.rig_status)
    check_against_rig(prof, rig.limits(), getattr(rig, "travel_deg", None))
    rec.meta["rig_dialect"] = rig.dialect
    rec.meta["rig_settings"] = getattr(rig, "settings", {})
    if prof.start == "home":
        rig.home()
    if prof.start in ("zero", "home"):
        rig.zero()
    _open_headset_side(run)
    run.threads.append(start_thread("hil-progress", lambda: _progress(run)))
    _wait_for_samples(rig, state, 3.0)
    _sequence(rig, prof, rec, state, opts.settle_s)


def _open_headset_side(run: _Run) -> None:
    """The headset (recording into dk2.pcapng), its reader, the probe and its reader, and the presenter
    on the bench's simulated panel, if it has one."""
    headset = run.headset = run.bench.open_headset(run.rig)
    link = headset.link
    if not isinstance(link, RecordableSource):
        raise RigError(
            f"the headset source ({run.opts.headset}) cannot record its reports: riftd hil needs a live link"
        )
    run.writer = CaptureWriter(
        run.opts.out / "dk2.pcapng", clock_offset_s=time.time() - link.clock(), comment="riftd hil: headset"
    )
    run.rec.meta["capture_clock_offset_s"] = time.time() - link.clock()
    link.record_to(run.writer)
    run.threads.append(start_thread("hil-headset", lambda: _read_headset(headset, run.state)))
    probe = run.probe = run.bench.open_probe(headset)
    if probe is not None:
        run.threads.append(start_thread("hil-probe", lambda: _read_probe(probe, run.rec, run.state)))
    panel = headset.panel
    if panel is not None:
        run.panels.append(
            PresenterThread(lambda: panel, headset.clock, run.opts.profile.latency, run.rec, run.state)
        )
        run.threads.append(run.panels[-1].thread)


def _finish(run: _Run, outcome: RunOutcome, stop_note: str) -> None:
    """Stop the threads, close everything (whatever failed), record the outcome in run.json."""
    run.state.stop.set()
    for t in run.threads:
        t.join(timeout=2.0)
    headset = run.headset
    if headset is not None and headset.read_pixel is not None:
        headset.read_pixel.restore()  # the Display report as it was, before the link closes
        run.rec.meta["read_pixel"] = {"error": headset.read_pixel.error}
    if headset is not None:
        try:
            if isinstance(headset.link, RecordableSource):
                headset.link.record_to(None)
            headset.link.close()
        except Exception as exc:  # closing must not hide the run's own outcome
            log.warning("closing the headset link: %s", exc)
    if run.writer is not None:
        try:
            run.writer.close()
        except Exception as exc:
            log.warning("closing the capture: %s", exc)
    if run.probe is not None:
        run.probe.close()
    run.rig.close()
    run.bench.close()
    _record_outcome(run, outcome, stop_note)
    run.rec.close()
    print(file=run.stream)


def _record_outcome(run: _Run, outcome: RunOutcome, stop_note: str) -> None:
    rig, rec = run.rig, run.rec
    outcome.elapsed_s = time.monotonic() - run.t0
    outcome.steps_done = outcome.steps_done or sum(1 for s in rec.segments if "t_end" in s)
    if not outcome.ok:
        outcome.reason += rig.counters.discard_note()
    if stop_note:
        outcome.reason += f"; rig stopped: {stop_note}"
    decoder = getattr(run.probe, "decoder", None)  # SerialProbe's frame decoder
    rec.meta.update(
        outcome={"ok": outcome.ok, "reason": outcome.reason, "elapsed_s": outcome.elapsed_s},
        rig_counters={
            "moves": rig.counters.moves,
            "errors": rig.counters.errors,
            "status_reports": rig.counters.status_reports,
            "missed_status": rig.counters.missed_status,
            "discarded_lines": rig.counters.discarded_lines,
            "discarded_bytes": rig.counters.discarded_bytes,
            "messages": rig.counters.messages[-20:],
        },
        probe_decoder=decoder.as_dict() if decoder is not None else {},
        recorded={"rig_rows": rec.rig_rows, "frames": rec.frame_rows, "samples": run.state.samples},
    )
    if run.panels and run.panels[0].stats:
        rec.meta["panel"] = run.panels[0].stats


def _read_headset(headset: HeadsetSide, state: RunState) -> None:
    try:
        while not state.stop.is_set():
            batch = headset.link.read(0.05)
            if batch is None or not len(batch.samples):
                continue
            s = batch.samples[-1]
            w = float(np.degrees(np.linalg.norm(s["gyro"])))
            with state.lock:
                state.samples += len(batch.samples)
                state.latest = (float(s["t_device_s"]), float(s["t_host_s"]), w)
    except Exception as exc:
        state.fail(f"headset link failed: {exc}")


def _read_probe(probe: LightProbe, rec: RunRecorder, state: RunState) -> None:
    try:
        while not state.stop.is_set():
            blocks = probe.read(0.05)
            if blocks:
                rec.probe(blocks)
    except Exception as exc:
        state.fail(f"light probe failed: {exc}")


def _progress(run: _Run) -> None:
    stream, state, rig = run.stream, run.state, run.rig
    tty = hasattr(stream, "isatty") and stream.isatty()
    last_line = 0.0
    total = run.opts.profile.duration_s
    while not state.stop.wait(0.25):
        now = time.monotonic()
        if not tty and now - last_line < 5.0:
            continue
        last_line = now
        st = rig.status()
        pos = (
            "(?)"
            if st is None
            else "(" + ", ".join(f"{v:6.1f}" if abs(v) < 1e5 else f"{v:.2g}" for v in st.pos) + ")"
        )
        line = (
            f"  {state.step:<28} {now - run.t0:6.1f} s / ~{total:.0f} s  rig {st.state if st else '?':<7} "
            f"{pos}  headset {state.samples} samples"
        )
        print(("\r" + line) if tty else line, end="" if tty else "\n", file=stream, flush=True)


def _wait_for_samples(rig: Rig, state: RunState, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while state.samples == 0:
        rig.check()
        if state.failure:
            raise Stopped()
        if time.monotonic() > deadline:
            raise RigError(f"the headset sent no samples in {timeout_s:g} s; nothing was moved")
        time.sleep(0.02)


def _sleep_checked(rig: Rig, state: RunState, until: float) -> None:
    while True:
        rig.check()
        if state.failure:
            raise Stopped()
        left = until - time.monotonic()
        if left <= 0:
            return
        time.sleep(min(left, 0.02))


def _wait_idle(rig: Rig, state: RunState, name: str, stall_s: float) -> None:
    """Wait for the rig to finish a step's moves, for as long as it shows progress (a slow rig is
    waited for; one that stopped moving is not), checking the other threads' failures meanwhile."""
    t_wait = time.monotonic()
    while True:
        if state.failure:
            raise Stopped()
        try:
            rig.wait_idle(0.25)
            return
        except RigTimeout:
            rig.check()  # a real failure (no status, alarm) raises here; otherwise still moving
        t_progress, seen = rig.progress()
        idle = time.monotonic() - max(t_progress, t_wait)
        if idle > stall_s:
            raise RigTimeout(
                f"rig made no progress for {idle:.1f} s while finishing {name} ([rig] stall_s = {stall_s:g}); "
                f"last seen: {seen}"
            )


def _check_arrived(rig: Rig, step_name: str, target: tuple[float, float, float]) -> None:
    """A rig at rest after a step's moves must stand at the step's last target."""
    st = rig.status()
    if st is None:
        return
    off = math.dist(st.pos, target)
    if off > ARRIVE_TOL_DEG:
        raise RigError(
            f"rig reported {st.state} at {fmt_pos(st.pos)}, {off:.1f} deg from the target of {step_name} "
            f"{fmt_pos(target)}, after acknowledging its moves: it did not perform the profile"
        )


def _sequence(rig: Rig, prof: Profile, rec: RunRecorder, state: RunState, settle_s: float) -> None:
    _sleep_checked(rig, state, time.monotonic() + settle_s)
    st0 = rig.status()
    start = st0.pos if st0 is not None else (0.0, 0.0, 0.0)
    rec.meta["rig_start_deg"] = list(start)
    n = len(prof.steps)
    for step in prof.steps:
        state.step = f"step {step.index}/{n} {step.name}"
        seg: dict[str, object] = {
            "index": step.index,
            "name": step.name,
            "kind": step.kind,
            "t_start": time.monotonic(),
        }
        rec.segment(seg)
        if step.legs:
            t_next = time.monotonic() + rig.lead_s
            for leg in step.legs:
                _sleep_checked(rig, state, t_next - rig.lead_s)
                rig.move_to(leg.target, leg.rate_dps)
                # the rig starts a move when the one before it ends, the first when it is sent: the
                # schedule it is held to is the send schedule, lead_s earlier than t_next
                t_plan = t_next - rig.lead_s
                rec.command(
                    time.monotonic(), leg.target, leg.rate_dps, (t_plan, t_plan + leg.duration_s), step.index
                )
                t_next += leg.duration_s
            _wait_idle(rig, state, f"step {step.index} ({step.name})", prof.stall_s)
            _check_arrived(rig, f"step {step.index} ({step.name})", step.legs[-1].target)
        if step.rest_s:
            _sleep_checked(rig, state, time.monotonic() + step.rest_s)
        seg["t_end"] = time.monotonic()
        rec.segment_update()
    state.step = "done"
    t_rig, pos_rig = rec.rig_track()
    fol = following(commanded(rec.legs, start), t_rig, pos_rig, rec.segments)
    reason = not_performed(fol)
    if reason is not None:
        raise RigError(reason)
