"""The plain servo line protocol for Arduino pan-tilt(-roll) rigs, as specified in docs/rig-protocol.md.

One command at a time, one reply line each (send-response, no buffering):
``MOVE yaw pitch roll ms`` -> ``OK`` (the board glides from where it is to the target in ``ms``),
``POS?`` -> ``POS yaw pitch roll STATE`` (STATE IDLE or MOVING), ``STOP`` -> ``OK`` (hold where it is),
anything wrong -> ``ERR code text``. Lines starting with ``#`` are comments (a sketch's boot message).
The board has no settings to read: its rate, acceleration and range come from the profile's ``[rig]``.
"""

from __future__ import annotations

import math
import threading
import time

from riftd.drivers.rig import (
    STALL_S,
    AxisLimits,
    AxisMap,
    RigCommandError,
    RigError,
    RigLinkError,
    RigStatus,
    RigTimeout,
    check_move,
    check_position,
)
from riftd.drivers.rig.link import LinkedRig

STATES = {"IDLE": "Idle", "MOVING": "Run"}


class ServoRig(LinkedRig):
    dialect = "servo"

    def __init__(
        self,
        url: str,
        axis_map: AxisMap | None = None,
        *,
        poll_hz: float = 20.0,
        command_timeout_s: float = 0.5,
        status_timeout_s: float = 1.0,
        boot_s: float = 2.5,
        baudrate: int = 115200,
        soft_limits_deg: tuple[tuple[float, float], ...] | None = None,
        max_rate_dps: float | None = None,
        max_accel_dps2: float | None = None,
        stall_s: float = STALL_S,
    ):
        # axis_map's letters are unused: the wire order is yaw pitch roll
        super().__init__(
            url,
            axis_map,
            poll_hz,
            command_timeout_s,
            status_timeout_s,
            boot_s,
            baudrate,
            stall_s=stall_s,
            soft_limits_deg=soft_limits_deg or ((-90.0, 90.0), (-60.0, 60.0), (-60.0, 60.0)),
        )
        # the board has no settings to read: these come from the rig config (defaults: hobby servos)
        self.max_rate_dps = 300.0 if max_rate_dps is None else float(max_rate_dps)
        self.max_accel_dps2 = 1500.0 if max_accel_dps2 is None else float(max_accel_dps2)
        self._cmd_lock = threading.Lock()  # one command on the wire at a time
        self._reply: str | None = None
        self._last_move: tuple[tuple[float, float, float], float, float] | None = None  # target, rate, length
        self._moved_at = 0.0  # when the last MOVE was answered

    def _on_line(self, line: str) -> None:
        if line.startswith("#"):
            return
        with self._cv:
            self._reply = line
            self._cv.notify_all()

    def _reply_line(self) -> str | None:
        """The reply the reader thread stored (read through a call: that thread sets it)."""
        return self._reply

    def _command(self, line: str, expect: str) -> str:
        with self._cmd_lock:
            self.check()
            with self._cv:
                self._reply = None
            self._link.write((line + "\n").encode("ascii"))
            deadline = time.monotonic() + self.command_timeout_s
            with self._cv:
                reply = self._reply_line()
                while reply is None:
                    self.check()
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise RigTimeout(
                            f"servo rig did not answer {line!r} within {self.command_timeout_s:g} s"
                        )
                    self._cv.wait(left)
                    reply = self._reply_line()
        if reply.startswith("ERR"):
            self.counters.errors += 1
            raise RigCommandError(f"servo rig refused {line!r}: {reply}")
        if not reply.startswith(expect):
            raise RigCommandError(f"servo rig answered {line!r} with {reply!r}, expected {expect}")
        return reply

    def _query(self) -> RigStatus:
        reply = self._command("POS?", "POS")
        parts = reply.split()
        try:
            ypr = (float(parts[1]), float(parts[2]), float(parts[3]))
            state = STATES[parts[4]]
        except (IndexError, ValueError, KeyError):
            raise RigCommandError(f"servo rig sent a malformed position {reply!r}") from None
        st = RigStatus(time.monotonic(), ypr, state)
        bad = check_position(ypr, self.soft_limits_deg if self._range_armed else None, reply)
        if bad is not None:
            raise bad
        if self._moved(self._status, st):
            self._progressed()
        self._status = st
        self.counters.status_reports += 1
        self._notify(st)
        return st

    def _poll_loop(self) -> None:
        period = 1.0 / self.poll_hz
        while not self._closing and self._failure is None:
            t0 = time.monotonic()
            try:
                self._query()
            except RigError as exc:
                self._fail(exc)
                return
            time.sleep(max(0.0, period - (time.monotonic() - t0)))

    def connect(self, unlock: bool = False) -> None:
        self._link.open()
        deadline = time.monotonic() + self.boot_s
        while True:  # the board may be booting (DTR reset): ask until it answers
            try:
                self._query()
                break
            except RigTimeout:
                if time.monotonic() > deadline:
                    raise RigTimeout(
                        f"no servo rig answering POS? on {self.url} in {self.boot_s:g} s"
                    ) from None
        self._start_polling()

    def zero(self) -> None:
        """The servo rig's zero is its calibrated centre: move there."""
        self.move_to((0.0, 0.0, 0.0), 60.0)

    def home(self) -> None:
        self.zero()

    def limits(self) -> tuple[AxisLimits, AxisLimits, AxisLimits]:
        lim = [
            AxisLimits(
                self.max_rate_dps,
                self.max_accel_dps2,
                lo,
                hi,
                "[rig] max_rate_dps",
                "[rig] max_accel_dps2",
                "[rig] range_deg",
            )
            for lo, hi in self.soft_limits_deg or ()
        ]
        return (lim[0], lim[1], lim[2])

    @property
    def lead_s(self) -> float:
        return 0.0  # no queue: each MOVE replaces the last, so it is sent when it should start

    def move_to(self, target_deg: tuple[float, float, float], rate_dps: float) -> None:
        check_move(target_deg, self.soft_limits_deg, rate_dps)
        self._range_armed = True
        self._await_previous()
        cur = self._status.pos if self._status is not None else (0.0, 0.0, 0.0)
        dist = math.dist(cur, target_deg)
        ms = max(1, round(1000.0 * dist / rate_dps))
        self._command(f"MOVE {target_deg[0]:.2f} {target_deg[1]:.2f} {target_deg[2]:.2f} {ms}", "OK")
        self._last_move = (target_deg, rate_dps, dist)
        self._moved_at = time.monotonic()
        self.counters.moves += 1

    def _await_previous(self) -> None:
        """A MOVE replaces the one in progress, so a board slower than planned would cut every leg short:
        the next MOVE waits until the last one's target is near (one poll period's travel, at most a
        quarter of that move) or the board is IDLE, for as long as the board shows progress (the stall
        rule)."""
        if self._last_move is None:
            return
        target, rate, length = self._last_move
        # within what it covers in one poll period, but never more than a quarter of the move (a flick
        # must reach its peak before it turns back)
        near = max(0.05, min(rate / self.poll_hz, 0.25 * length))
        since = time.monotonic()
        while True:
            self.check()
            st = self._status  # only a report from after the last MOVE was answered says where it went
            if (
                st is not None
                and st.t_host > self._moved_at
                and (st.state == "Idle" or math.dist(st.pos, target) <= near)
            ):
                return
            stall = self._stall(f"waiting for the board to reach {target}", since)
            if stall is not None:
                raise stall
            time.sleep(0.005)

    def wait_idle(self, timeout_s: float) -> RigStatus:
        deadline = time.monotonic() + timeout_s
        n = self.counters.status_reports
        while True:
            self.check()
            st = self._status
            if st is not None and st.state == "Idle" and self.counters.status_reports > n:
                return st
            if time.monotonic() > deadline:
                raise RigTimeout(f"servo rig did not come to rest within {timeout_s:g} s")
            time.sleep(0.02)

    def stop(self) -> str:
        if not self._link.is_open:
            return "rig port already closed"
        try:
            self._link.write(b"STOP\n")  # not through _command: it must go out even if a reply is overdue
            return "STOP sent"
        except RigLinkError as exc:
            return f"could not send STOP: {exc}"
