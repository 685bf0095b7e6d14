"""``riftd hil``'s loop: drive the rig through a profile while recording the headset, the rig's reported
positions, the presented frames and the light probe; stop safely on any failure; then report.

Threads: the main thread sequences the profile (moves are sent ``rig.lead_s`` ahead of their planned
start, rests wait), a reader thread drains the headset link into the capture, a presenter thread makes
75 Hz frames whose probe patch turns white on the latency trigger (on a ``riftd.hil.panel.HilPanel``:
the simulated panel, or with a real headset and a probe a window on the DK2's monitor, which that thread
opens, draws and closes, as glfw requires), a probe thread drains the light probe, and a progress thread
prints the segment, elapsed time and rig state. The window is opened before the rig is connected, so a
missing display or DK2 monitor stops the run before anything moves. Any failure (a rig error, a dead
headset or probe, Ctrl-C) stops the rig at once (``Rig.stop``), keeps what was recorded, and ends with
one line saying why.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from riftd.drivers.rig import AxisMap, Rig, RigError, RigTimeout, open_rig
from riftd.hil.panel import (
    DEFAULT_PATCH_PX,
    HilPanel,
    PanelClosed,
    PatchPlacement,
    PresentedPatch,
    place_patch,
)
from riftd.hil.profile import Profile, ProfileError, check_against_rig
from riftd.hil.recorder import RunRecorder

if TYPE_CHECKING:
    from riftd.core.sensor import ConnectHook, LatencyTester, SensorSource
    from riftd.sim.panel import SimPanel

log = logging.getLogger("riftd.hil")
MIN_DARK_S = 0.08  # the patch stays black this long before a flash (the edge finder needs 30 ms)


@dataclass
class SimOptions:
    """The simulated headset and probe (``--headset sim``, ``--probe sim``)."""

    mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    delay_ms: float = 0.0
    gyro_noise_rad_s: float = 0.002
    gyro_bias_rad_s: tuple[float, float, float] = (0.002, -0.001, 0.0015)
    probe_delay_ms: float = 13.0
    hold_s: float = 0.15


@dataclass
class HilOptions:
    profile: Profile
    rig: str  # DIALECT:URL
    out: Path
    headset: str = "dk2:"  # a source spec, or "sim"
    probe: str | None = None  # "sim" (needs --headset sim) or a pyserial URL
    sim: SimOptions = field(default_factory=SimOptions)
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


class _State:
    def __init__(self) -> None:
        self.failure: str | None = None
        self.stop = threading.Event()
        self.step = "connecting"
        self.samples = 0
        self.latest: tuple[float, float, float] | None = None  # (t_device_s, t_host_s, |gyro| deg/s)
        self.lock = threading.Lock()

    def fail(self, why: str) -> None:
        with self.lock:
            if self.failure is None:
                self.failure = why
        self.stop.set()


def run_hil(opts: HilOptions) -> RunOutcome:
    """Run the profile; the caller then builds the report from ``opts.out``."""
    prof = opts.profile
    stream = opts.stream or sys.stderr
    state = _State()
    rec = RunRecorder(opts.out)
    rec.meta = {
        "profile": prof.path,
        "profile_name": prof.name,
        "rig": opts.rig,
        "headset": opts.headset,
        "probe": opts.probe,
        "latency": prof.latency,
        "started_unix": time.time(),
    }
    if opts.headset == "sim":
        rec.meta["sim"] = vars(opts.sim) | {"note": "headset side runs hold_s behind real time"}
    rec.write_meta()
    soft = tuple(prof.range_deg)
    rig: Rig = open_rig(
        opts.rig,
        AxisMap(prof.axes, prof.signs),
        poll_hz=prof.poll_hz,
        soft_limits_deg=soft,
        max_rate_dps=prof.max_rate_dps,
        max_accel_dps2=prof.max_accel_dps2,
    )
    threads: list[threading.Thread] = []
    sims: list[Any] = []  # simulated devices this run started
    panels: list[_PanelThread] = []
    read_pixel: Any = None  # the real headset's latency tester switch, restored at the end
    link: Any = None
    writer: Any = None
    probe: Any = None
    t0 = time.monotonic()
    outcome = RunOutcome(False, "not started")
    stop_note = ""
    rig_connected = False
    try:
        if opts.probe is not None and opts.headset != "sim":  # the patch goes on the real headset's panel
            placement = place_patch(opts.patch, opts.patch_px, opts.hmd_config)
            rec.meta["patch"] = placement.as_dict()
            panels.append(
                _PanelThread(
                    lambda: _open_window_panel(opts, placement), time.monotonic, prof.latency, rec, state
                )
            )
            threads.append(panels[0].thread)
            panels[0].wait_open(30.0)
        rig.connect(unlock=opts.unlock)
        rig_connected = True
        rig.add_listener(rec.rig_status)
        check_against_rig(prof, rig.limits(), getattr(rig, "travel_deg", None))
        rec.meta["rig_dialect"] = rig.dialect
        rec.meta["rig_settings"] = getattr(rig, "settings", {})
        if prof.start == "home":
            rig.home()
        if prof.start in ("zero", "home"):
            rig.zero()
        link, dev_clock, panel, read_pixel = _open_headset(opts, rig)
        from riftd.drivers.usbmon import CaptureWriter

        writer = CaptureWriter(
            opts.out / "dk2.pcapng", clock_offset_s=time.time() - link.clock(), comment="riftd hil: headset"
        )
        rec.meta["capture_clock_offset_s"] = time.time() - link.clock()
        link.record_to(writer)
        threads.append(_thread("hil-headset", _read_headset, link, state))
        if opts.probe is not None:
            probe = _open_probe(opts, panel, dev_clock, sims)
            threads.append(_thread("hil-probe", _read_probe, probe, rec, state))
        if panel is not None:
            sim_panel: HilPanel = panel  # (mypy checks here that SimPanel is a HilPanel)
            panels.append(_PanelThread(lambda: sim_panel, dev_clock, prof.latency, rec, state))
            threads.append(panels[-1].thread)
        threads.append(_thread("hil-progress", _progress, rig, state, prof, stream, t0))
        _wait_for_samples(state, 3.0)
        _sequence(rig, prof, rec, state, opts.settle_s)
        outcome = RunOutcome(True, "profile complete", steps_done=len(prof.steps))
    except KeyboardInterrupt:
        stop_note = rig.stop() if rig_connected else ""
        outcome = RunOutcome(False, "interrupted (Ctrl-C)", interrupted=True)
    except RigError as exc:
        stop_note = rig.stop() if rig_connected else ""
        outcome = RunOutcome(False, str(exc))
    except (ProfileError, _PanelFailed) as exc:
        outcome = RunOutcome(False, f"{exc}; nothing was moved")
    except _Stopped:
        stop_note = rig.stop() if rig_connected else ""
        outcome = RunOutcome(False, state.failure or "stopped")
    except Exception as exc:  # anything else must still stop the rig first
        stop_note = rig.stop() if rig_connected else ""
        if not isinstance(exc, (ValueError, OSError)):
            log.exception("unexpected error during the HIL run")
        outcome = RunOutcome(False, f"{type(exc).__name__}: {exc}")
    finally:
        state.stop.set()
        for t in threads:
            t.join(timeout=2.0)
        if read_pixel is not None:
            read_pixel.restore()  # the Display report as it was, before the link closes
            rec.meta["read_pixel"] = {"error": read_pixel.error}
        if link is not None:
            try:
                link.record_to(None)
                link.close()
            except Exception as exc:  # closing must not hide the run's own outcome
                log.warning("closing the headset link: %s", exc)
        if writer is not None:
            try:
                writer.close()
            except Exception as exc:
                log.warning("closing the capture: %s", exc)
        if probe is not None:
            probe.close()
        rig.close()
        for sim in sims:
            sim.close()
        outcome.elapsed_s = time.monotonic() - t0
        outcome.steps_done = outcome.steps_done or sum(1 for s in rec.segments if "t_end" in s)
        if stop_note:
            outcome.reason += f"; rig stopped: {stop_note}"
        rec.meta.update(
            outcome={"ok": outcome.ok, "reason": outcome.reason, "elapsed_s": outcome.elapsed_s},
            rig_counters={
                "moves": rig.counters.moves,
                "errors": rig.counters.errors,
                "status_reports": rig.counters.status_reports,
                "missed_status": rig.counters.missed_status,
                "messages": rig.counters.messages[-20:],
            },
            probe_decoder=getattr(getattr(probe, "decoder", None), "as_dict", dict)(),
            recorded={"rig_rows": rec.rig_rows, "frames": rec.frame_rows, "samples": state.samples},
        )
        if panels and panels[0].stats:
            rec.meta["panel"] = panels[0].stats
        rec.close()
        print(file=stream)
    return outcome


class _Stopped(Exception):
    """A background thread failed (its reason is in the shared state)."""


class _PanelFailed(Exception):
    """The presenter window could not be opened (no display server, no DK2 monitor): says why."""


class _PanelThread:
    """The presenter thread: opens the panel (on this thread: glfw's windows belong to the thread that
    made them), presents until the run stops, records the panel's statistics, closes it."""

    def __init__(self, open_panel: Callable[[], HilPanel], *present_args: Any):
        self.open_panel = open_panel
        self.present_args = present_args
        self.opened = threading.Event()
        self.error: BaseException | None = None
        self.stats: dict[str, Any] = {}
        self.thread = _thread("hil-present", self._run)

    def _run(self) -> None:
        state: _State = self.present_args[-1]
        try:
            panel = self.open_panel()
        except Exception as exc:
            self.error = exc
            self.opened.set()
            return
        self.opened.set()
        try:
            _present(panel, *self.present_args)
        except PanelClosed as exc:
            state.fail(f"{exc}: no more latency frames")
        except Exception as exc:
            log.exception("presenting the HIL frames failed")
            state.fail(f"presenting frames failed: {type(exc).__name__}: {exc}")
        finally:
            try:
                self.stats = dict(getattr(panel, "stats", dict)())
                panel.close()
            except Exception as exc:  # closing must not hide the run's own outcome
                log.warning("closing the panel: %s", exc)

    def wait_open(self, timeout_s: float) -> None:
        if not self.opened.wait(timeout_s):
            raise _PanelFailed(f"the presenter window did not open within {timeout_s:g} s")
        if self.error is not None:
            raise _PanelFailed(f"the probe patch needs a window on the DK2's monitor: {self.error}")


def _open_window_panel(opts: HilOptions, placement: PatchPlacement) -> HilPanel:
    from riftd.hil.panel import WindowPanel

    panel = WindowPanel.open(opts.display, placement, clock=time.monotonic, hmd_config=opts.hmd_config)
    panel.listeners.extend(opts.panel_listeners)
    return panel


def _thread(name: str, fn: Callable[..., None], *args: Any) -> threading.Thread:
    t = threading.Thread(target=fn, args=args, name=name, daemon=True)
    t.start()
    return t


def _enable_on_connect(switch: LatencyTester) -> ConnectHook:
    def hook(_source: SensorSource) -> None:
        switch.enable()

    return hook


def _open_headset(
    opts: HilOptions, rig: Rig
) -> tuple[Any, Callable[[], float], SimPanel | None, LatencyTester | None]:
    """(link, the headset side's clock, the simulated panel or None, the latency tester switch or None).
    With a real headset and a probe, ReadPixel goes on (after every open and reconnect), so its reports
    carry the FrameID of the window's frames."""
    from riftd.drivers import open_source

    if opts.headset != "sim":
        link = open_source(opts.headset)
        switch = None
        hooked = False
        if opts.probe is not None and link.capabilities.latency_tester:
            switch = link.latency_tester()
            if switch is not None:
                hooked = link.add_connect_hook(_enable_on_connect(switch))
        elif opts.probe is not None:
            log.warning("the headset %s has no latency tester: FrameID latency will be missing", opts.headset)
        link.open()
        if switch is not None and not hooked:
            switch.enable()
        return link, time.monotonic, None, switch
    from riftd.sim.dk2 import FakeHidModule
    from riftd.sim.headset import SimHeadset
    from riftd.sim.panel import SimPanel

    s = opts.sim
    panel = SimPanel(t_origin=time.monotonic() - s.hold_s + 0.0037)
    hs = SimHeadset(
        mount_rpy_deg=s.mount_rpy_deg,
        delay_s=s.delay_ms / 1000.0,
        gyro_noise_rad_s=s.gyro_noise_rad_s,
        gyro_bias_rad_s=s.gyro_bias_rad_s,
        hold_s=s.hold_s,
        panel=panel,
    )
    rig.add_listener(hs.feed)
    link = open_source("dk2:", hid_module=FakeHidModule(hs), clock=hs.host_clock, path=hs.path)
    link.open()
    return link, hs.host_clock, panel, None


def _open_probe(opts: HilOptions, panel: Any, clock: Callable[[], float], sims: list[Any]) -> Any:
    """The light probe; a simulated one is started on a pty and appended to ``sims`` (closed at the end)."""
    from riftd.drivers.probe.serial_probe import SerialProbe

    url = opts.probe or ""
    if opts.probe == "sim":
        if panel is None:
            raise RigError("--probe sim watches the simulated panel: it needs --headset sim")
        from riftd.sim.probe import SimProbe

        sim = SimProbe(panel, clock, delay_s=opts.sim.probe_delay_ms / 1000.0).start()
        sims.append(sim)
        url = sim.path
    probe = SerialProbe(url, clock=clock)
    probe.open()
    return probe


def _read_headset(link: Any, state: _State) -> None:
    try:
        while not state.stop.is_set():
            batch = link.read(0.05)
            if batch is None or not len(batch.samples):
                continue
            s = batch.samples[-1]
            w = float(np.degrees(np.linalg.norm(s["gyro"])))
            with state.lock:
                state.samples += len(batch.samples)
                state.latest = (float(s["t_device_s"]), float(s["t_host_s"]), w)
    except Exception as exc:
        state.fail(f"headset link failed: {exc}")


def _read_probe(probe: Any, rec: RunRecorder, state: _State) -> None:
    try:
        while not state.stop.is_set():
            blocks = probe.read(0.05)
            if blocks:
                rec.probe(blocks)
    except Exception as exc:
        state.fail(f"light probe failed: {exc}")


def _present(
    panel: HilPanel, clock: Callable[[], float], latency: dict[str, Any], rec: RunRecorder, state: _State
) -> None:
    """75 Hz frames. The probe patch turns white for ``white_frames`` frames when the newest IMU sample's
    rate crosses ``threshold_dps`` (re-armed below half of it) or every ``period_s`` (timer). A frame
    slot more than a period late is given up, not made up with a burst of frames."""
    period = panel.period_s
    k = 0
    white_left = 0
    armed = True
    dark_s = 0.0
    next_timer = clock() + latency["period_s"]
    t_next = clock()
    while not state.stop.is_set():
        t_next += period
        delay = t_next - clock()
        if delay > 0:
            time.sleep(delay)
        elif delay < -period:
            t_next = clock()
        with state.lock:
            latest = state.latest
        if latest is None:
            continue
        t_dev, t_host, w = latest
        onset = False
        dark_s += period
        if white_left == 0 and dark_s >= MIN_DARK_S:  # a dark gap first, so each flash is its own edge
            if latency["trigger"] == "motion":
                if armed and w >= latency["threshold_dps"]:
                    onset, armed = True, False
            elif clock() >= next_timer:
                onset = True
                next_timer = clock() + latency["period_s"]  # no catching up after a stall
            if onset:
                white_left = int(latency["white_frames"])
        if latency["trigger"] == "motion" and w < latency["threshold_dps"] / 2:
            armed = True
        white = white_left > 0
        white_left = max(0, white_left - 1)
        if white:
            dark_s = 0.0
        t_p = panel.present(clock(), k & 0xFF, white)  # when it was presented (after the swap)
        rec.frame(
            {
                "index": k,
                "frame_id": k & 0xFF,
                "t_present": t_p,
                "t_sample_device": t_dev,
                "t_sample_host": t_host,
                "white": white,
                "onset": onset,
                "rate_dps": round(w, 2),
            }
        )
        k += 1


def _progress(rig: Rig, state: _State, prof: Profile, stream: TextIO, t0: float) -> None:
    tty = hasattr(stream, "isatty") and stream.isatty()
    last_line = 0.0
    total = prof.duration_s
    while not state.stop.wait(0.25):
        now = time.monotonic()
        if not tty and now - last_line < 5.0:
            continue
        last_line = now
        st = rig.status()
        pos = "(?)" if st is None else "(" + ", ".join(f"{v:6.1f}" for v in st.pos) + ")"
        line = (
            f"  {state.step:<28} {now - t0:6.1f} s / ~{total:.0f} s  rig {st.state if st else '?':<7} "
            f"{pos}  headset {state.samples} samples"
        )
        print(("\r" + line) if tty else line, end="" if tty else "\n", file=stream, flush=True)


def _wait_for_samples(state: _State, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while state.samples == 0:
        if state.failure:
            raise _Stopped()
        if time.monotonic() > deadline:
            raise RigError(f"the headset sent no samples in {timeout_s:g} s; nothing was moved")
        time.sleep(0.02)


def _sleep_checked(rig: Rig, state: _State, until: float) -> None:
    while True:
        rig.check()
        if state.failure:
            raise _Stopped()
        left = until - time.monotonic()
        if left <= 0:
            return
        time.sleep(min(left, 0.02))


def _sequence(rig: Rig, prof: Profile, rec: RunRecorder, state: _State, settle_s: float) -> None:
    _sleep_checked(rig, state, time.monotonic() + settle_s)
    n = len(prof.steps)
    for step in prof.steps:
        state.step = f"step {step.index}/{n} {step.name}"
        seg: dict[str, Any] = {
            "index": step.index,
            "name": step.name,
            "kind": step.kind,
            "t_start": time.monotonic(),
        }
        rec.segment(seg)
        if step.legs:
            t_next = time.monotonic() + rig.lead_s
            planned = 0.0
            for leg in step.legs:
                _sleep_checked(rig, state, t_next - rig.lead_s)
                rig.move_to(leg.target, leg.rate_dps)
                rec.command(time.monotonic(), leg.target, leg.rate_dps)
                t_next += leg.duration_s
                planned += leg.duration_s
            deadline_s = 5.0 + 3.0 * planned
            t_wait = time.monotonic()
            while True:  # wait for the rig to finish, checking the other threads' failures meanwhile
                if state.failure:
                    raise _Stopped()
                try:
                    rig.wait_idle(0.25)
                    break
                except RigTimeout:
                    rig.check()  # a real failure (no status, alarm) raises here; otherwise still moving
                if time.monotonic() - t_wait > deadline_s:
                    raise RigError(f"rig did not finish {step.name} within {deadline_s:.0f} s")
        if step.rest_s:
            _sleep_checked(rig, state, time.monotonic() + step.rest_s)
        seg["t_end"] = time.monotonic()
        rec.segment_update()
    state.step = "done"
