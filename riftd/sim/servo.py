"""A simulated servo-protocol rig (docs/rig-protocol.md) on a pty: MOVE glides linearly over the given
milliseconds with the rate and acceleration of hobby servos capped, POS? reports, STOP holds.
``speed`` scales the time the board moves in (0.25: four times slower than commanded), as a board whose
servos are slower than the profile assumed."""

from __future__ import annotations

import numpy as np

from riftd.sim.pty_device import PtyDevice

RANGE_DEG = ((-90.0, 90.0), (-60.0, 60.0), (-60.0, 60.0))


class ServoSim(PtyDevice):
    def __init__(self, max_rate_dps: float = 300.0, max_accel_dps2: float = 1500.0, speed: float = 1.0):
        super().__init__()
        if not 0.01 <= speed <= 10.0:
            raise ValueError(f"speed must be within [0.01, 10], got {speed!r}")
        self.speed_factor = float(speed)
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.target = np.zeros(3)
        self.rate = np.zeros(3)  # per-axis glide rate of the current MOVE
        self.max_rate, self.max_accel = max_rate_dps, max_accel_dps2
        self.rx = bytearray()
        self.lines: list[str] = []
        self._t_last: float | None = None
        self.send(b"# riftd servo rig simulator\n")

    def on_bytes(self, data: bytes) -> None:
        self.rx += data
        while (cut := self.rx.find(b"\n")) >= 0:
            line = self.rx[:cut].decode("ascii", "replace").strip()
            del self.rx[: cut + 1]
            if line:
                self.lines.append(line)
                self.send((self._execute(line) + "\n").encode())

    def _execute(self, line: str) -> str:
        parts = line.split()
        cmd = parts[0].upper()
        if cmd == "POS?":
            moving = bool(np.any(np.abs(self.target - self.pos) > 1e-3) or np.any(np.abs(self.vel) > 1e-3))
            y, p, r = self.pos
            return f"POS {y:.2f} {p:.2f} {r:.2f} {'MOVING' if moving else 'IDLE'}"
        if cmd == "STOP":
            self.target = self.pos.copy()
            return "OK"
        if cmd == "MOVE":
            try:
                vals = [float(v) for v in parts[1:5]]
            except ValueError:
                return "ERR 1 bad number"
            if len(vals) != 4 or vals[3] < 1:
                return "ERR 1 usage: MOVE yaw pitch roll ms"
            tgt = np.array(vals[:3])
            for v, (lo, hi) in zip(tgt, RANGE_DEG, strict=True):
                if not lo <= v <= hi:
                    return "ERR 2 out of range"
            self.target = tgt
            self.rate = np.minimum(np.abs(tgt - self.pos) / (vals[3] / 1000.0), self.max_rate)
            return "OK"
        return "ERR 1 unknown command"

    def tick(self, now: float) -> None:
        dt = 0.0 if self._t_last is None else min(now - self._t_last, 0.05) * self.speed_factor
        self._t_last = now
        if dt <= 0:
            return
        d = self.target - self.pos
        # speed toward the target: the glide rate, slowed to stop in time, accelerations capped
        v_want = np.sign(d) * np.minimum(self.rate, np.sqrt(2 * self.max_accel * np.abs(d)))
        dv = np.clip(v_want - self.vel, -self.max_accel * dt, self.max_accel * dt)
        self.vel = self.vel + dv
        step = self.vel * dt
        over = np.abs(step) >= np.abs(d)
        self.pos = np.where(over, self.target, self.pos + step)
        self.vel = np.where(over & (np.abs(self.vel) < self.max_accel * 0.01), 0.0, self.vel)
