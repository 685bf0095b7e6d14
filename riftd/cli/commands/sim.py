"""`riftd sim rig|probe`: simulated bench hardware on a pty, for trying `riftd hil` and the drivers
without a bench. Prints the pty path and serves until Ctrl-C."""

from __future__ import annotations

import argparse
import sys
import time

from riftd.core.errors import UserError
from riftd.sim.panel import SimPanel
from riftd.sim.pty_device import PtyDevice

#: The probe runs this far behind real time, so every frame it sees was presented before it samples.
PROBE_HOLD_S = 0.1


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("sim", help="simulated rig or light probe on a pty", description=__doc__)
    ssub = p.add_subparsers(dest="device", metavar="DEVICE")
    r = ssub.add_parser("rig", help="a simulated motion rig (Grbl 1.1 or the servo protocol)")
    r.add_argument("--dialect", choices=("grbl", "servo"), default="grbl")
    r.add_argument(
        "--set", action="append", default=[], metavar="$N=V", help="Grbl setting, e.g. '$110=30000'"
    )
    r.add_argument("--alarm", action="store_true", help="start in the Alarm state (Grbl)")
    r.add_argument(
        "--fault", choices=("alarm", "mute", "pull"), help="inject a fault after --fault-after-s of motion"
    )
    r.add_argument("--fault-after-s", type=float, default=2.0)
    r.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="execute at this fraction of real time (0.25: moves take 4x as long; 0.01-10)",
    )
    r.add_argument(
        "--hostile",
        choices=("liar", "huge-position", "nan-position", "garbage", "frozen"),
        help="a hostile Grbl: liar = ok to every jog, never moves; huge-/nan-position = impossible "
        "positions; garbage = 1 MB without a line end after the first jog; frozen = stops stepping "
        "after 0.5 s of motion, reporting Jog at a fixed position (as grbl-sim does)",
    )
    r.add_argument("--seconds", type=float, default=None, help="exit after this long (default: until Ctrl-C)")
    pr = ssub.add_parser(
        "probe", help="a simulated photodiode probe watching a panel that flashes on a timer"
    )
    pr.add_argument("--delay-ms", type=float, default=13.0, help="vsync to light at the probe (ms)")
    pr.add_argument("--flash-period-s", type=float, default=0.5)
    pr.add_argument("--seconds", type=float, default=None)
    p.set_defaults(func=run)


def _settings(items: list[str]) -> dict[int, float]:
    out = {}
    for it in items:
        key, sep, value = it.lstrip("$").partition("=")
        try:
            out[int(key)] = float(value)
        except ValueError:
            raise UserError(f"--set expects $N=VALUE, got {it!r}") from None
        if not sep:
            raise UserError(f"--set expects $N=VALUE, got {it!r}")
    return out


def _rig(args: argparse.Namespace) -> PtyDevice:
    if args.dialect == "grbl":
        from riftd.sim.grbl import GrblSim

        grbl = GrblSim(
            settings=_settings(args.set),
            start_in_alarm=args.alarm,
            speed=_speed(args.speed),
            hostile=args.hostile,
        )
        if args.fault:
            grbl.fault_after_motion_s = (args.fault, args.fault_after_s, 1)
        return grbl
    from riftd.sim.servo import ServoSim

    if args.hostile:
        raise UserError("--hostile is a Grbl controller's (--dialect grbl)")
    return ServoSim(speed=_speed(args.speed))


def _speed(v: float) -> float:
    if not 0.01 <= v <= 10.0:
        raise UserError(f"--speed must be within [0.01, 10], got {v:g}")
    return v


class _FlashingPanel:
    """The probe's panel and what is presented on it: white for 8 frames every flash period."""

    def __init__(self, flash_period_s: float):
        self.t0 = time.monotonic()
        self.panel = SimPanel.free_running(self.t0)
        self.flash_period_s = flash_period_s
        self._k = 0

    def present_until(self, now: float) -> None:
        """Present a frame just before each vsync up to ``now``."""
        panel = self.panel
        n = panel.state_at(now)[0]
        while self._k <= n:
            tv = self.t0 + self._k * panel.period_s  # vsync k of the grid from t0
            panel.present(tv - 0.001, self._k, (tv - self.t0) % self.flash_period_s < 8 * panel.period_s)
            self._k += 1


def run(args: argparse.Namespace) -> int:
    if args.device is None:
        raise UserError("say what to simulate: riftd sim rig or riftd sim probe")
    flashing: _FlashingPanel | None = None
    dev: PtyDevice
    if args.device == "rig":
        dev = _rig(args)
        what = f"{args.dialect} rig"
    else:
        from riftd.sim.device_clock import HeldClock
        from riftd.sim.probe import SimProbe

        flashing = _FlashingPanel(args.flash_period_s)
        dev = SimProbe(flashing.panel, HeldClock(PROBE_HOLD_S), delay_s=args.delay_ms / 1000.0)
        what = "light probe"
    dev.start()
    print(dev.path, flush=True)
    print(f"riftd sim: {what} on {dev.path} (Ctrl-C stops)", file=sys.stderr)
    t0 = time.monotonic()
    try:
        while args.seconds is None or time.monotonic() - t0 < args.seconds:
            time.sleep(0.05)
            if flashing is not None:
                flashing.present_until(time.monotonic())
            if dev.pulled:
                print("riftd sim: cable pulled (fault injected)", file=sys.stderr)
                break
    except KeyboardInterrupt:
        pass
    finally:
        dev.close()
    return 0
