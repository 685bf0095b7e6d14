"""A simulated Grbl 1.1 controller on a pty: the replies, alarms, buffers and acceleration-limited motion
a rig driver meets on a real board (Grbl 1.1 interface documentation; see docs/rig-protocol.md).

What it models: the 128-byte serial RX buffer (a client that overflows it is counted in ``overflows``; a
real board would drop bytes), a 15-block planner (a line waits in the RX buffer, unanswered, while the
planner is full, which is what makes character counting matter), real-time ``?``/``!``/``~``/0x18/0x85,
jogging (``$J=``, G90/G91, G20/G21, F), ``$$`` and ``$N=value``, ``$X``, ``$H`` (when $22=1), ``G10 L20``,
status reports honouring ``$10`` (MPos or WPos, Bf:) with WCO every 10 reports, soft limits (``$20``;
with no homing switches here travel is taken as +-$13x/2 around machine zero) and, for tests,
injected faults: an alarm, going silent, or a pulled cable; and hostile controllers (``HOSTILE``): one
that answers ``ok`` to every jog and never moves, one reporting impossible or non-finite positions, one
flooding the line with bytes that never end a line, and one whose step generation stops mid-jog, as
grbl-sim's does.

Speed: ``speed`` scales the time the controller executes in (0.25: motion takes four times as long
as planned), which is how a controller slower than real time looks from the host: the firmware run by
grbl-sim steps the AVR's timers in software at 0.8 of real time or less, and a real board whose
settings, junction deviation ($11) or acceleration differ from a profile's assumptions is slower than
the profile planned. Grbl then answers lines later (``ok`` waits for planner room), which is what a
driver's flow control must follow.

Motion: the planner's blocks are executed one after another along straight lines at the jog feed, capped
by each axis's $11x, with acceleration capped by each axis's $12x; look-ahead keeps the speed through a
junction of nearly parallel blocks and plans to stop at the end of the queue. That is coarser than Grbl's
planner and fine for a ground-truth rig: the driver reads positions back, it never assumes them.
"""

from __future__ import annotations

import collections
import math
import re
from collections.abc import Callable

import numpy as np

from riftd.sim.pty_device import PtyDevice

VERSION = "1.1h"
BANNER = f"\r\nGrbl {VERSION} ['$' for help]\r\n"
RX_BUFFER = 128
PLANNER_BLOCKS = 15
DEFAULT_SETTINGS: dict[int, float] = {
    0: 10,
    1: 25,
    2: 0,
    3: 0,
    4: 0,
    5: 0,
    6: 0,
    10: 1,
    11: 0.010,
    12: 0.002,
    13: 0,
    20: 0,
    21: 0,
    22: 0,
    23: 0,
    24: 25,
    25: 500,
    26: 250,
    27: 1,
    30: 1000,
    31: 0,
    32: 0,
    100: 80,
    101: 80,
    102: 80,
    110: 36000,
    111: 36000,
    112: 36000,  # 600 deg/s
    120: 2000,
    121: 2000,
    122: 2000,  # deg/s^2
    130: 360,
    131: 180,
    132: 180,
}
_WORD = re.compile(r"([A-Z])([-+]?\d*\.?\d+)")
#: hostile controllers for the tests of the driver's input checks
HOSTILE = {
    "liar": "answers ok to every jog and stays Idle where it is",
    "huge-position": "after the first jog, reports MPos:99999,-99999,1e308",
    "nan-position": "after the first jog, reports MPos:nan,nan,nan",
    "garbage": "after the first jog, sends 1 MB of bytes without a line end",
    # grbl-sim (the firmware built for a host) emulates the AVR's interrupt flag as a plain variable
    # shared by its two threads: the real-time '?' handler's SREG save/cli/restore, run on the
    # simulator thread, races the main loop's (system.c, system_set_exec_state_flag), which spins in
    # mc_line while the planner is full; the flag is lost, the stepper timer never fires again, and
    # the firmware goes on answering '?' with Jog at a fixed position (docs/hil.md, "Limits")
    "frozen": "after 0.5 s of motion, stops executing its queue: Jog at a fixed position, planner full",
}
FROZEN_AFTER_S = 0.5  # seconds of motion before a "frozen" rig stops stepping
GARBAGE_BYTES = 1 << 20


class GrblSim(PtyDevice):
    def __init__(
        self,
        settings: dict[int, float] | None = None,
        start_in_alarm: bool = False,
        speed: float = 1.0,
        hostile: str | None = None,
    ):
        super().__init__()
        if not 0.01 <= speed <= 10.0:
            raise ValueError(f"speed must be within [0.01, 10], got {speed!r}")
        if hostile is not None and hostile not in HOSTILE:
            raise ValueError(f"unknown hostile mode {hostile!r}; known: {', '.join(HOSTILE)}")
        self.speed_factor = float(speed)
        self.hostile = hostile
        self._garbage_left = 0
        self._jogged = False
        self.settings = dict(DEFAULT_SETTINGS) | (settings or {})
        self.mpos = np.zeros(3)
        self.wco = np.zeros(3)
        self.speed = 0.0
        self.blocks: collections.deque[tuple[np.ndarray, float]] = (
            collections.deque()
        )  # (target mpos, feed mm/s)
        self.rx = bytearray()
        self.state = "Alarm" if start_in_alarm else "Idle"
        self.hold = False
        self.overflows = 0
        self.max_rx = 0  # most bytes ever waiting in the RX buffer
        self.lines: list[str] = []  # every line received, for tests
        self.realtime = bytearray()  # every real-time byte received (? excepted), for tests
        self.reports = 0
        #: ``fn(sim)`` after each status report sent: tests act on the rig's own events, not on timers
        self.report_listeners: list[Callable[[GrblSim], None]] = []
        self._wco_countdown = 0
        self._t_last: float | None = None
        self._alarm_at: tuple[float, int] | None = None
        self.fault_after_motion_s: tuple[str, float, int] | None = None  # (kind, seconds of motion, code)
        self._moving_s = 0.0
        self._stepped_s = 0.0  # seconds of motion, for the "frozen" rig
        # No banner here: it is printed at power-up, before any client has the port open, and a UART
        # loses it; clients see it after a soft reset (0x18).

    # ---- bytes in -----------------------------------------------------------------------------
    def on_bytes(self, data: bytes) -> None:
        for b in data:
            c = bytes([b])
            if c == b"?":
                self._report()
                continue
            if c in (b"!", b"~", b"\x18") or b >= 0x80:
                self.realtime += c
            if c == b"!":
                if self.state in ("Run", "Jog"):
                    self.hold = True
                    self.state = "Hold:1" if self.state == "Run" else "Jog"
            elif c == b"~":
                if self.state.startswith("Hold"):
                    self.hold = False
                    self.state = "Run"
            elif c == b"\x18":
                self._soft_reset()
            elif b == 0x85:  # jog cancel
                if self.state == "Jog":
                    self.hold = True
            elif b >= 0x80:
                pass  # overrides: accepted and ignored
            else:
                if len(self.rx) >= RX_BUFFER:
                    self.overflows += 1  # a real board would lose this byte
                    continue
                self.rx.append(b)
                self.max_rx = max(self.max_rx, len(self.rx))
        self._process_lines()

    def _soft_reset(self) -> None:
        moving = self.speed > 1e-6 or self.state in ("Run", "Jog", "Hold:1")
        self.blocks.clear()
        self.rx.clear()
        self.speed = 0.0
        self.hold = False
        if moving:
            self.send(b"ALARM:3\r\n")
            self.state = "Alarm"
        elif not self.state.startswith("Alarm"):
            self.state = "Idle"
        self.send(BANNER.encode())
        if self.state == "Alarm":
            self.send(b"[MSG:'$H'|'$X' to unlock]\r\n")
        self._wco_countdown = 0

    def _process_lines(self) -> None:
        while True:
            cut = self.rx.find(b"\n")
            if cut < 0:
                return
            line = self.rx[:cut].decode("ascii", "replace").strip().upper().replace(" ", "")
            if line.startswith("$J=") and len(self.blocks) >= PLANNER_BLOCKS:
                return  # planner full: the line stays in the RX buffer, unanswered
            del self.rx[: cut + 1]
            self.lines.append(line)
            self.send((self._execute(line) + "\r\n").encode())

    def _execute(self, line: str) -> str:
        if not line:
            return "ok"
        if line == "$$":
            out = "".join(f"${k}={v:g}\r\n" for k, v in sorted(self.settings.items()))
            self.send(out.encode())
            return "ok"
        if line == "$X":
            if self.state == "Alarm":
                self.state = "Idle"
                self.send(b"[MSG:Caution: Unlocked]\r\n")
            return "ok"
        if line == "$H":
            if not self.settings.get(22):
                return "error:5"
            self.mpos[:] = 0.0
            self.state = "Idle"
            return "ok"
        if line == "$I":
            self.send(f"[VER:{VERSION}.20190830:]\r\n[OPT:V,15,{RX_BUFFER}]\r\n".encode())
            return "ok"
        if line == "$G":
            self.send(b"[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]\r\n")
            return "ok"
        if line.startswith("$J="):
            self._jogged = True
            if self.hostile == "liar":
                return "ok"  # a liar: acknowledged, never planned
            if self.hostile == "garbage" and not self._garbage_left:
                self._garbage_left = GARBAGE_BYTES
            return self._jog(line[3:])
        if line.startswith("$") and "=" in line:
            if self.state not in ("Idle", "Alarm"):
                return "error:8"
            key, _, value = line[1:].partition("=")
            try:
                self.settings[int(key)] = float(value)
            except ValueError:
                return "error:3"
            return "ok"
        if line.startswith("$"):
            return "error:3"
        if self.state == "Alarm":
            return "error:9"
        if self.state == "Jog":
            return "error:9"
        words = dict(_WORD.findall(line))
        if words.get("G") == "10" and words.get("L") == "20":
            for i, a in enumerate("XYZ"):
                if a in words:
                    self.wco[i] = self.mpos[i] - float(words[a])
            self._wco_countdown = 0
            return "ok"
        return "error:20"

    def _jog(self, body: str) -> str:
        if self.state not in ("Idle", "Jog"):
            return "error:9" if self.state == "Alarm" else "error:8"
        pairs = _WORD.findall(body)
        relative, inches, feed = False, False, None
        target = self.blocks[-1][0].copy() if self.blocks else self.mpos.copy()
        work = target - self.wco
        axes: dict[int, float] = {}
        for letter, value in pairs:
            v = float(value)
            if letter == "G":
                if v == 91:
                    relative = True
                elif v == 90:
                    relative = False
                elif v == 20:
                    inches = True
                elif v == 21:
                    inches = False
                elif v == 53:
                    pass
                else:
                    return "error:16"
            elif letter == "F":
                feed = v
            elif letter in "XYZ":
                axes["XYZ".index(letter)] = v
            else:
                return "error:16"
        if feed is None or feed <= 0:
            return "error:22"
        scale = 25.4 if inches else 1.0
        for i, v in axes.items():
            work[i] = (work[i] + v * scale) if relative else v * scale
        target = work + self.wco
        if self.settings.get(20):
            half = np.array([self.settings[130], self.settings[131], self.settings[132]]) / 2
            if np.any(np.abs(target) > half + 1e-9):
                return "error:15"
        if np.linalg.norm(target - (self.blocks[-1][0] if self.blocks else self.mpos)) < 1e-6:
            return "ok"  # zero-length: Grbl drops it
        self.blocks.append((target, feed * scale / 60.0))
        self.state = "Jog"
        return "ok"

    # ---- status -------------------------------------------------------------------------------
    def _report(self) -> None:
        self.reports += 1
        mask = int(self.settings.get(10, 1))
        pos = self.mpos if mask & 1 else self.mpos - self.wco
        fields = [self.state, ("MPos:" if mask & 1 else "WPos:") + ",".join(f"{v:.3f}" for v in pos)]
        if self.hostile == "huge-position" and self._jogged:
            fields[1] = "MPos:99999,-99999,1e308"
        elif self.hostile == "nan-position" and self._jogged:
            fields[1] = "MPos:nan,nan,nan"
        if mask & 2:
            fields.append(f"Bf:{PLANNER_BLOCKS - len(self.blocks)},{RX_BUFFER - len(self.rx)}")
        fields.append(f"FS:{self.speed * 60:.0f},0")
        if self._wco_countdown <= 0:
            fields.append("WCO:" + ",".join(f"{v:.3f}" for v in self.wco))
            self._wco_countdown = 10
        else:
            self._wco_countdown -= 1
            if self.reports % 7 == 0:
                fields.append("Ov:100,100,100")
        self.send(("<" + "|".join(fields) + ">\r\n").encode())
        for fn in self.report_listeners:
            fn(self)

    # ---- faults (tests) -----------------------------------------------------------------------
    def alarm(self, code: int = 1) -> None:
        """A hard-limit style alarm: immediate halt, ALARM:N, and [MSG:Reset to continue]."""
        self.blocks.clear()
        self.speed = 0.0
        self.state = "Alarm"
        self.send(f"ALARM:{code}\r\n[MSG:Reset to continue]\r\n".encode())

    # ---- motion -------------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        dt = 0.0 if self._t_last is None else min(now - self._t_last, 0.05) * self.speed_factor
        self._t_last = now
        if self._garbage_left > 0:
            self._garbage_left -= self.send_some(b"\xfe" * min(4096, self._garbage_left))
        if not self.blocks or dt <= 0:
            if self.state == "Jog" and not self.blocks:
                self.state = "Idle"
            return
        if self.fault_after_motion_s is not None:
            self._moving_s += dt
            kind, after, code = self.fault_after_motion_s
            if self._moving_s >= after:
                self.fault_after_motion_s = None
                if kind == "alarm":
                    self.alarm(code)
                elif kind == "mute":
                    self.muted = True
                elif kind == "pull":
                    self.pull_cable()
                return
        if self.hostile == "frozen":
            self._stepped_s += dt
            if self._stepped_s >= FROZEN_AFTER_S:
                return  # no steps: position, state and queue stay as they are; '?' is still answered
        self._advance(dt)
        self._process_lines()  # planner space may have freed up

    def _axis_caps(self, u: np.ndarray) -> tuple[float, float]:
        rate = np.array([self.settings[110], self.settings[111], self.settings[112]]) / 60.0
        acc = np.array([self.settings[120], self.settings[121], self.settings[122]])
        au = np.abs(u)
        with np.errstate(divide="ignore"):
            vmax = float(np.min(np.where(au > 1e-9, rate / np.maximum(au, 1e-12), np.inf)))
            amax = float(np.min(np.where(au > 1e-9, acc / np.maximum(au, 1e-12), np.inf)))
        return vmax, amax

    def _advance(self, dt: float) -> None:
        remaining_t = dt
        while remaining_t > 1e-9 and self.blocks:
            target, feed = self.blocks[0]
            d = target - self.mpos
            dist = float(np.linalg.norm(d))
            if dist < 1e-6:
                self.mpos = target.copy()
                self.blocks.popleft()
                continue
            u = d / dist
            vmax, amax = self._axis_caps(u)
            v_cap = min(feed, vmax)
            # look-ahead: keep speed into a following block that continues in nearly the same direction
            ahead = dist
            prev = target
            for nxt, _feed in list(self.blocks)[1:]:
                nd = nxt - prev
                nn = float(np.linalg.norm(nd))
                if nn < 1e-9 or float(np.dot(nd / nn, u)) < math.cos(math.radians(10)):
                    break
                ahead += nn
                prev = nxt
            if self.hold:
                v_target = 0.0
            else:
                v_stop = math.sqrt(max(0.0, 2 * amax * ahead))
                v_target = min(v_cap, v_stop)
            dv = v_target - self.speed
            step_v = self.speed + max(-amax * remaining_t, min(amax * remaining_t, dv))
            if self.hold and step_v <= 1e-9:
                self.speed = 0.0
                if self.state == "Jog":
                    self.blocks.clear()  # a feed hold cancels a jog: flush and go Idle
                    self.state = "Idle"
                else:
                    self.state = "Hold:0"
                self.hold = False
                return
            travel = 0.5 * (self.speed + step_v) * remaining_t
            self.speed = step_v
            if travel >= dist:
                self.mpos = target.copy()
                self.blocks.popleft()
                used = remaining_t * (dist / travel) if travel > 0 else remaining_t
                remaining_t -= used
                if not self.blocks and not self.hold:
                    self.speed = 0.0
            else:
                self.mpos = self.mpos + u * travel
                remaining_t = 0.0
        if not self.blocks and self.state in ("Jog", "Run"):
            self.state = "Idle"
            self.speed = 0.0
