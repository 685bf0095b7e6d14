"""`riftd sim rig|probe`: simulated bench hardware on a pty, for trying `riftd hil` and the drivers
without a bench. Prints the pty path and serves until Ctrl-C."""

from __future__ import annotations

import sys
import time

from riftd.core.errors import UserError
from riftd.sim.pty_device import PtyDevice


def add_parser(sub):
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


def run(args) -> int:
    if args.device is None:
        raise UserError("say what to simulate: riftd sim rig or riftd sim probe")
    dev: PtyDevice
    if args.device == "rig":
        if args.dialect == "grbl":
            from riftd.sim.grbl import GrblSim

            dev = GrblSim(settings=_settings(args.set), start_in_alarm=args.alarm)
            if args.fault:
                dev.fault_after_motion_s = (args.fault, args.fault_after_s, 1)
        else:
            from riftd.sim.servo import ServoSim

            dev = ServoSim()
        what = f"{args.dialect} rig"
    else:
        from riftd.sim.panel import SimPanel
        from riftd.sim.probe import SimProbe, monotonic_minus

        panel = SimPanel(t_origin=time.monotonic())
        # the probe runs 0.1 s behind so every frame it sees was presented before it samples
        dev = SimProbe(panel, monotonic_minus(0.1), delay_s=args.delay_ms / 1000.0)
        what = "light probe"
    dev.start()
    print(dev.path, flush=True)
    print(f"riftd sim: {what} on {dev.path} (Ctrl-C stops)", file=sys.stderr)
    t0 = time.monotonic()
    k = 0
    try:
        while args.seconds is None or time.monotonic() - t0 < args.seconds:
            time.sleep(0.05)
            if args.device == "probe":  # the timer pattern: white for 8 frames every flash period
                now = time.monotonic()
                n = panel.vsync_index(now)
                while k <= n:
                    tv = panel.vsync_time(k)
                    panel.present(tv - 0.001, k, (tv - t0) % args.flash_period_s < 8 * panel.period_s)
                    k += 1
            if dev.pulled:
                print("riftd sim: cable pulled (fault injected)", file=sys.stderr)
                break
    except KeyboardInterrupt:
        pass
    finally:
        dev.close()
    return 0
