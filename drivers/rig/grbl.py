"""Grbl 1.1 rigs: a yaw turntable and a pitch/roll gimbal on a Grbl controller's X/Y/Z axes, 1 unit = 1 deg.

Protocol (Grbl 1.1 interface documentation, doc/markdown/interface.md, jogging.md and settings.md of the
Grbl project; summarised in docs/rig-protocol.md):

* Lines end in LF; every line gets exactly one response, ``ok`` or ``error:N``. Push messages may arrive
  at any time: ``<...>`` status reports, ``ALARM:N``, ``[MSG:...]`` (and other ``[...]`` feedback),
  ``$N=value`` settings, ``>line:ok`` start-up lines (their ``:ok`` is NOT a stream response), and the
  welcome banner ``Grbl 1.1x ['$' for help]`` after power-up or a reset.
* Streaming uses character counting: the serial RX buffer holds 128 bytes, so a line is sent only when the
  bytes of all unanswered lines plus this one fit; each ``ok``/``error`` frees its line's bytes.
* Real-time bytes are never buffered and get no response: ``?`` status, ``!`` feed hold, ``~`` resume,
  0x18 soft reset, 0x85 jog cancel. Grbl ignores a ``?`` sent while one is pending, so a new query goes out
  only after the last report arrived (or a poll period passed without one: counted as missed).
* Status report: ``<State|MPos:x,y,z|...>`` or ``WPos:`` (``$10`` bit 0), optional ``WCO:`` (sent every
  10-30 reports: the last one is kept, WPos = MPos - WCO), ``Bf:``, ``FS:``/``F:``, ``Ov:``, ``Pn:``, ``Ln:``,
  in any order. States: Idle, Run, Hold:0/1, Jog, Alarm, Door:0-3, Check, Home, Sleep.
* Moves are jogs (``$J=G90 G21 X.. Y.. Z.. F..``, F in units/min along the move): Grbl plans them with its
  acceleration limits, refuses targets beyond soft limits with ``error:15`` instead of alarming, and a feed
  hold cancels them.
* Settings ``$$``: $110-$112 max rate (mm/min here = deg/min), $120-$122 acceleration (mm/s^2 = deg/s^2),
  $130-$132 max travel, $20 soft limits, $22 homing, $13 report in inches.
* Stop: ``!`` (decelerate to a controlled halt, position kept), wait for Hold:0/Idle, then 0x18 (flushes
  everything; a reset while still moving would raise ALARM:3 and lose position, hence the hold first).
* ``$X`` (alarm unlock) is sent only when the caller asks (``connect(unlock=True)``).
"""

from __future__ import annotations

import collections
import logging
import math
import re
import time

from riftd.drivers.rig import (
    STALL_S,
    AxisLimits,
    AxisMap,
    RigAlarm,
    RigBadReport,
    RigCommandError,
    RigError,
    RigLinkError,
    RigStatus,
    RigTimeout,
    check_move,
)
from riftd.drivers.rig.link import LinkedRig

log = logging.getLogger("riftd.drivers.rig.grbl")

RX_BUFFER = 128  # bytes in Grbl's serial receive buffer (interface.md, "Streaming Protocol")
HOLD_STALL_S = 1.0  # a feed hold that shows no deceleration for this long is not waited for further
HOLD_MAX_S = 10.0
BANNER = re.compile(r"^Grbl (\d+)\.(\d+)(\w*) \[.*\]")
STATES = ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep")
SOFT_RESET, FEED_HOLD, RESUME, STATUS = b"\x18", b"!", b"~", b"?"
ALARMS = {
    1: "hard limit triggered",
    2: "motion target exceeds machine travel (soft limit)",
    3: "reset while in motion, position may be lost",
    4: "probe fail",
    5: "probe fail",
    6: "homing fail: reset during homing",
    7: "homing fail: safety door opened",
    8: "homing fail: could not clear limit switch",
    9: "homing fail: limit switch not found",
}
ERRORS = {
    8: "'$' command needs the Idle state",
    9: "G-code locked out during alarm or jog",
    11: "line too long",
    15: "jog target exceeds machine travel",
    16: "invalid jog command",
    20: "unsupported G-code",
    22: "feed rate undefined",
}
MOTION_STATES = ("Run", "Jog", "Home")


def parse_status(line: str) -> dict[str, object] | None:
    """``<Idle|MPos:1,2,3|FS:0,0|WCO:...>`` -> {"state", "substate", "MPos"/"WPos"/"WCO": (x, y, z), ...}.
    None for a malformed report (counted by the caller). Values are not range-checked here: a non-finite
    position is the caller's to refuse, with its reason."""
    if not (line.startswith("<") and line.endswith(">")):
        return None
    fields = line[1:-1].split("|")
    state, _, sub = fields[0].partition(":")
    if state not in STATES:
        return None
    out: dict[str, object] = {"state": state, "substate": int(sub) if sub.isdigit() else None}
    for f in fields[1:]:
        key, sep, value = f.partition(":")
        if not sep:
            continue
        if key in ("MPos", "WPos", "WCO"):
            try:
                vals = tuple(float(v) for v in value.split(","))
            except ValueError:
                return None
            if len(vals) < 3:
                return None
            out[key] = vals
        else:
            out[key] = value
    if "MPos" not in out and "WPos" not in out:
        return None
    return out


class GrblRig(LinkedRig):
    dialect = "grbl"

    def __init__(
        self,
        url: str,
        axis_map: AxisMap | None = None,
        *,
        poll_hz: float = 20.0,
        command_timeout_s: float = 2.0,
        status_timeout_s: float = 1.0,
        boot_s: float = 2.5,
        baudrate: int = 115200,
        soft_limits_deg: tuple[tuple[float, float], ...] | None = None,
        max_rate_dps: float | None = None,
        max_accel_dps2: float | None = None,
        stall_s: float = STALL_S,
    ):
        super().__init__(
            url,
            axis_map,
            poll_hz,
            command_timeout_s,
            status_timeout_s,
            boot_s,
            baudrate,
            stall_s=stall_s,
            soft_limits_deg=soft_limits_deg,
        )
        # optional caps from the rig config, below what the firmware allows ($11x, $12x)
        self.cap_rate_dps, self.cap_accel_dps2 = max_rate_dps, max_accel_dps2
        self.settings: dict[int, float] = {}
        self.version = ""
        self._pending: collections.deque[tuple[int, str]] = collections.deque()  # (bytes, line) unanswered
        self._responses: collections.deque[tuple[str, str]] = collections.deque()  # (line, response)
        self._collect: list[str] | None = None
        self._wco = (0.0, 0.0, 0.0)
        self._banners = 0
        self._alarm: int | None = None
        self._query_sent = 0.0
        self._query_open = False
        self._inches = False
        self._stopping = False  # our own feed hold is in progress: a Hold state is expected
        self._acked_at = 0.0  # when the newest response arrived
        self._planner: str | None = None  # the last status report's Bf: field (planner blocks, RX bytes)

    # ---- reader thread ------------------------------------------------------------------------
    def _on_line(self, line: str) -> None:
        with self._cv:
            if line.startswith("<"):
                self._on_status(line)
            elif line == "ok" or line.startswith("error:"):
                if self._pending:
                    _, sent = self._pending.popleft()
                    self._responses.append((sent, line))
                    self._acked_at = time.monotonic()
                    self._progressed()  # Grbl answers a line once its planner took it
                    if line.startswith("error:"):
                        self.counters.errors += 1
                else:
                    log.debug("unexpected response %r with nothing pending", line)
            elif line.startswith("ALARM:"):
                code = int(line[6:]) if line[6:].isdigit() else -1
                self._alarm = code
                self.counters.errors += 1
                if self._failure is None:
                    self._failure = RigAlarm(f"rig ALARM:{code} ({ALARMS.get(code, 'unknown alarm')})")
            elif BANNER.match(line):
                # A (re)start: Grbl dropped everything it had buffered; nothing pending will be answered.
                self.version = line.split(" [")[0]
                self._banners += 1
                self._pending.clear()
                self._query_open = False
                if self._poller is not None and not self._stopping and self._failure is None:
                    self._failure = RigError(
                        f"rig restarted during the run ('{self.version}' banner): its queue and position are lost"
                    )
            elif line.startswith("[MSG:"):
                self.counters.messages.append(line)
                log.info("rig: %s", line)
            elif line.startswith("$") and "=" in line and self._collect is not None:
                self._collect.append(line)
            elif line.startswith(">") or line.startswith("["):
                log.debug("rig feedback: %s", line)  # start-up line echo (its ':ok' is not a response)
            else:
                log.debug("rig: unrecognised line %r", line)
            self._cv.notify_all()

    def _on_status(self, line: str) -> None:
        st = parse_status(line)
        self._query_open = False
        if st is None:
            log.debug("malformed status report %r", line)
            return
        if "WCO" in st:
            self._wco = st["WCO"][:3]  # type: ignore[index]
        if "WPos" in st:
            work = st["WPos"][:3]  # type: ignore[index]
        else:
            mpos = st["MPos"][:3]  # type: ignore[index]
            work = tuple(m - o for m, o in zip(mpos, self._wco, strict=True))
        scale = 25.4 if self._inches else 1.0
        axes = dict(zip("XYZ", (scale * v for v in work), strict=True))
        state = str(st["state"]) + (f":{st['substate']}" if st["substate"] is not None else "")
        status = RigStatus(time.monotonic(), self.axis_map.from_axes(axes), state)
        if not self._check_report(status.pos, line):
            return  # a position the rig cannot have: the run stops on it, and it is not recorded
        planner = st.get("Bf")
        if self._moved(self._status, status) or (planner is not None and planner != self._planner):
            self._progressed()  # a moving rig, or its planner taking or finishing blocks
        self._planner = planner if isinstance(planner, str) else None
        self._status = status
        self.counters.status_reports += 1
        if self._failure is None and self._poller is not None and not self._stopping:
            # during a run (connect checks its own): states that mean the controller stopped on its own
            if st["state"] == "Alarm":
                self._failure = RigAlarm("rig is in the Alarm state")
            elif st["state"] == "Door":
                self._failure = RigAlarm(f"rig safety door opened ({state})")
            elif st["state"] == "Hold":
                self._failure = RigAlarm(f"rig went into a feed hold riftd did not send ({state})")
            elif st["state"] in ("Sleep", "Check"):
                self._failure = RigAlarm(f"rig left normal operation ({state})")
        self._notify(status)

    # ---- polling thread -----------------------------------------------------------------------
    def _poll_loop(self) -> None:
        period = 1.0 / self.poll_hz
        last_report = time.monotonic()
        seen = self.counters.status_reports
        while not self._closing:
            now = time.monotonic()
            send = False
            with self._cv:
                if self.counters.status_reports != seen:
                    seen, last_report = self.counters.status_reports, now
                if now - last_report > self.status_timeout_s and self._failure is None:
                    self._failure = RigTimeout(
                        f"rig sent no status report for {now - last_report:.1f} s (limit {self.status_timeout_s:g} s)"
                    )
                    self._cv.notify_all()
                if self._failure is not None:
                    return
                if not (self._query_open and now - self._query_sent < period):
                    if self._query_open:
                        self.counters.missed_status += 1
                    self._query_open, self._query_sent = True, now
                    send = True
            if send:
                try:
                    self._link.write(STATUS)
                except RigLinkError as exc:
                    self._on_failure(str(exc))
                    return
            time.sleep(max(0.0, period - (time.monotonic() - now)))

    # ---- commands -----------------------------------------------------------------------------
    def _pending_note(self) -> str:
        n = len(self._pending)
        bf = f", Bf:{self._planner}" if self._planner else ""
        note = f"{bf}; {n} lines ({sum(b for b, _ in self._pending)} bytes) unanswered" if n else bf
        st = self._status
        if st is not None and st.state.split(":")[0] in ("Run", "Jog"):
            # Only asked for on a stall: every report in it showed this motion state at this position.
            # Grbl reports Run/Jog only while it has blocks to execute, and executes them at a non-zero
            # speed, so this is a controller that stopped stepping (grbl-sim does: docs/hil.md), not a
            # slow one.
            note += f"; the rig reports {st.state} but its position does not change: it stopped executing its moves"
        return note

    def _send_line(self, line: str) -> None:
        """Queue one line, honouring the 128-byte RX buffer (character counting). Grbl answers a line
        only when its planner has room for it (interface.md, "Streaming Protocol"), so with the planner
        full the wait lasts as long as the block being executed: it is bounded by the stall rule (no
        progress for ``stall_s``), not by a fixed time."""
        data = (line + "\n").encode("ascii")
        if len(data) > RX_BUFFER:
            raise RigCommandError(f"line longer than Grbl's {RX_BUFFER}-byte buffer: {line!r}")
        since = time.monotonic()
        with self._cv:
            while sum(n for n, _ in self._pending) + len(data) > RX_BUFFER:
                self.check()
                stall = self._stall(f"waiting for room in the RX buffer to send {line!r}", since)
                if stall is not None:
                    raise stall
                self._cv.wait(0.1)
            self.check()
            self._pending.append((len(data), line))
        self._link.write(data)

    def _command(self, line: str, timeout_s: float | None = None) -> str:
        """Send a line and wait for its own response (while the rig shows progress, and at least
        ``timeout_s``); raises on error:N."""
        timeout = timeout_s or self.command_timeout_s
        self._send_line(line)
        since = time.monotonic()
        deadline = since + timeout
        with self._cv:
            while True:
                for i, (sent, resp) in enumerate(self._responses):
                    if sent == line:
                        del self._responses[i]
                        if resp.startswith("error:"):
                            code = int(resp[6:]) if resp[6:].isdigit() else -1
                            raise RigCommandError(
                                f"rig refused {line!r}: error:{code} ({ERRORS.get(code, 'see Grbl error codes')})"
                            )
                        return resp
                self.check()
                if time.monotonic() > deadline:
                    stall = self._stall(f"waiting for the answer to {line!r}", since)
                    if stall is not None:
                        raise stall
                self._cv.wait(0.1)

    def _drain_responses(self) -> None:
        """Raise on the first error reply to a streamed move (moves are not waited for one by one)."""
        with self._cv:
            while self._responses:
                sent, resp = self._responses.popleft()
                if resp.startswith("error:"):
                    code = int(resp[6:]) if resp[6:].isdigit() else -1
                    raise RigCommandError(
                        f"rig refused {sent!r}: error:{code} ({ERRORS.get(code, 'see Grbl error codes')})"
                    )

    def connect(self, unlock: bool = False) -> None:
        self._link.open()
        # Opening the port resets most Arduino boards (DTR): wait for the banner, or for a status report
        # from a controller that was already running (socket bridges, no DTR).
        deadline = time.monotonic() + self.boot_s
        next_query = 0.0
        with self._cv:
            while self._banners == 0 and self._status is None:
                self.check()
                now = time.monotonic()
                if now >= deadline:
                    raise RigTimeout(
                        f"no Grbl on {self.url}: neither a 'Grbl 1.1 [...]' banner nor a status report in {self.boot_s:g} s"
                    )
                if now >= next_query:
                    self._cv.release()
                    try:
                        self._link.write(STATUS)
                    finally:
                        self._cv.acquire()
                    next_query = now + 0.25
                self._cv.wait(0.05)
        self._read_settings()
        st = self._query_status()
        if st.state.startswith("Alarm"):
            if not unlock:
                raise RigAlarm(
                    f"rig on {self.url} is in alarm{f' (ALARM:{self._alarm})' if self._alarm else ''}: check "
                    "it, then home it or rerun with --unlock to send $X"
                )
            self._command("$X")
            self._alarm = None
            st = self._query_status()
            if st.state.startswith("Alarm"):
                raise RigAlarm("rig is still in alarm after $X")
        if not st.state.startswith("Idle"):
            raise RigError(f"rig on {self.url} is busy (state {st.state}); a run starts only from Idle")
        self._start_polling()

    def _query_status(self) -> RigStatus:
        with self._cv:
            n = self.counters.status_reports
        for _attempt in range(3):
            self._link.write(STATUS)
            deadline = time.monotonic() + 0.3
            with self._cv:
                while self.counters.status_reports == n and time.monotonic() < deadline:
                    self.check_link()
                    if isinstance(self._failure, RigBadReport):
                        raise self._failure
                    self._cv.wait(0.05)
                if self.counters.status_reports != n and self._status is not None:
                    return self._status
        raise RigTimeout(f"rig on {self.url} answered no status query ('?') in 0.9 s")

    def check_link(self) -> None:
        if isinstance(self._failure, RigLinkError):
            raise self._failure

    def _read_settings(self) -> None:
        with self._cv:
            self._collect = []
        try:
            self._command("$$", timeout_s=max(self.command_timeout_s, 3.0))
        finally:
            with self._cv:
                lines, self._collect = self._collect or [], None
        for line in lines:
            key, _, value = line[1:].partition("=")
            try:
                self.settings[int(key)] = float(value)
            except ValueError:
                log.debug("unparsed setting line %r", line)
        self._inches = bool(self.settings.get(13, 0.0))

    def limits(self) -> tuple[AxisLimits, AxisLimits, AxisLimits]:
        out = []
        for i, letter in enumerate(self.axis_map.letters):
            n = "XYZ".index(letter)
            rate = self.settings.get(110 + n, math.inf) / 60.0
            accel = self.settings.get(120 + n, math.inf)
            rate_src = f"${110 + n}={self.settings.get(110 + n, math.nan):g} mm/min"
            accel_src = f"${120 + n}={self.settings.get(120 + n, math.nan):g} mm/s^2"
            if self.cap_rate_dps is not None and self.cap_rate_dps < rate:
                rate, rate_src = self.cap_rate_dps, "[rig] max_rate_dps"
            if self.cap_accel_dps2 is not None and self.cap_accel_dps2 < accel:
                accel, accel_src = self.cap_accel_dps2, "[rig] max_accel_dps2"
            lo, hi = (-math.inf, math.inf)
            if self.soft_limits_deg is not None:
                lo, hi = self.soft_limits_deg[i]
            out.append(AxisLimits(rate, accel, lo, hi, rate_src, accel_src, "[rig] range_deg"))
        return (out[0], out[1], out[2])

    @property
    def travel_deg(self) -> tuple[float, float, float] | None:
        """$130-$132 when Grbl's own soft limits ($20) are on: the span each axis may cover."""
        if not self.settings.get(20):
            return None
        return tuple(self.settings.get(130 + "XYZ".index(c), math.inf) for c in self.axis_map.letters)  # type: ignore[return-value]

    @property
    def lead_s(self) -> float:
        return 0.2  # keep a few planner blocks queued so Grbl's look-ahead blends short moves

    def zero(self) -> None:
        """Make the current position the work origin (G10 L20 P0: the active coordinate system)."""
        self._command("G10 L20 P0 X0 Y0 Z0")

    def home(self) -> None:
        if not self.settings.get(22):
            raise RigCommandError("homing is disabled on this rig ($22=0); zero it instead")
        self._command("$H", timeout_s=120.0)

    def move_to(self, target_deg: tuple[float, float, float], rate_dps: float) -> None:
        self._drain_responses()
        check_move(target_deg, self.soft_limits_deg, rate_dps)
        self._range_armed = True
        axes = self.axis_map.to_axes(target_deg)
        words = "".join(f"{letter}{axes[letter]:.3f}" for letter in sorted(axes))
        self._send_line(f"$J=G90G21{words}F{rate_dps * 60.0:.1f}")
        self.counters.moves += 1

    def wait_idle(self, timeout_s: float) -> RigStatus:
        deadline = time.monotonic() + timeout_s
        with self._cv:
            n = self.counters.status_reports
            while True:
                self.check()
                st = self._status
                # an Idle report that arrived after every queued move was acknowledged (one that came
                # before the last ok was generated before that move was planned)
                if (
                    st is not None
                    and st.state == "Idle"
                    and not self._pending
                    and self.counters.status_reports > n
                    and st.t_host > self._acked_at
                ):
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RigTimeout(f"rig did not come to rest within {timeout_s:g} s")
                self._cv.wait(min(left, 0.1))
        self._drain_responses()
        return st

    def stop(self) -> str:
        """Feed hold, wait for the halt, then soft reset: Grbl forgets everything queued. The wait lasts
        while the rig is still decelerating (a controller slower than real time takes longer to halt),
        at most ``HOLD_MAX_S``, and gives up after ``HOLD_STALL_S`` without a changed position: a reset
        while moving raises ALARM:3 and loses the position, so it is worth the wait."""
        if not self._link.is_open:
            return "rig port already closed"
        self._stopping = True
        try:
            self._link.write(FEED_HOLD)
            t0 = time.monotonic()
            self._progressed()
            halted = False
            while time.monotonic() - t0 < HOLD_MAX_S and time.monotonic() - self._progress_t < HOLD_STALL_S:
                self._link.write(STATUS)
                time.sleep(0.03)
                st = self._status  # a report from after the hold was sent, not one from before it
                if (
                    st is not None
                    and st.t_host > t0
                    and (st.state in ("Hold:0", "Idle") or st.state.startswith("Alarm"))
                ):
                    halted = True
                    break
            with self._cv:
                banners = self._banners
            self._link.write(SOFT_RESET)
            deadline = time.monotonic() + 1.0
            with self._cv:
                while self._banners == banners and time.monotonic() < deadline:
                    self._cv.wait(0.05)
                reset_ok = self._banners != banners
            return (
                f"feed hold ({'halted' if halted else f'no halt seen in {time.monotonic() - t0:.1f} s'}) and soft reset "
                f"({'acknowledged' if reset_ok else 'no banner seen'})"
            )
        except RigLinkError as exc:
            return f"could not send feed hold/reset: {exc}"
