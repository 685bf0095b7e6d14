"""A simulated DK2 (the fake hidapi device) whose IMU follows a rig's reported motion.

The headset is mounted on the rig with a fixed rotation ``mount`` (head = rig * mount) and its IMU sees
the rig's motion ``delay_s`` late, with white gyro/accelerometer noise and a constant gyro bias. It
follows the positions the rig driver reads back (``feed`` each ``RigStatus``), so it works with any rig,
real or simulated, and needs no model of the rig's planner.

Timing: positions arrive at the poll rate (10-50 Hz), far slower than the 1 kHz IMU. To interpolate
between two polls instead of extrapolating past the newest one, the headset runs ``hold_s`` behind real
time: the sample for time ``v`` is made once real time reaches ``v + hold_s``. Everything on the headset
side of the bench (its HID link, the panel, the probe) therefore reads the shifted clock ``clock()`` =
``time.monotonic() - hold_s``, on which a sample arrives when it was taken, as from a real-time device;
the rig keeps real time, so the lag between rig and headset is ``delay_s`` and nothing else.

Rig angles (deg) to orientation: q = Ry(yaw) Rx(pitch) Rz(roll) in riftd's world frame (+Y up), the
convention ``riftd.sim.dk2_capture`` uses; ``mount_rpy_deg`` = (roll, pitch, yaw) of the mounting rotation.
"""

from __future__ import annotations

import bisect
import collections
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from riftd.core import quat
from riftd.drivers.dk2 import codec
from riftd.drivers.rig import RigStatus
from riftd.hil.analysis import BURST_S
from riftd.hil.rotations import GRAVITY, quat_conj, quat_from_rpy, quat_mul, quat_rotate, rig_quat
from riftd.sim.dk2 import FakeHidDevice
from riftd.sim.dk2_capture import pack_tracker_reports


class SimHeadset(FakeHidDevice):
    def __init__(
        self,
        mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0),
        delay_s: float = 0.0,
        gyro_noise_rad_s: float = 0.002,
        accel_noise_m_s2: float = 0.02,
        gyro_bias_rad_s: tuple[float, float, float] = (0.002, -0.001, 0.0015),
        hold_s: float = 0.15,
        drift_ppm: float = 30.0,
        seed: int = 0,
        panel: Any = None,
        **kw: Any,
    ):
        feats = codec.default_feature_reports()
        feats[10] = codec.encode_report(codec.Serial(serial="SIMHIL000001"))
        feats[19] = codec.encode_report(codec.Uuid(uuid="SIMHIL00000000000001"))
        kw.setdefault("serial", "SIMHIL00000000000001")
        super().__init__(reports=(), features=feats, enforce_keepalive=False, **kw)
        self.q_mount = quat_from_rpy(*mount_rpy_deg)
        self.delay_s = float(delay_s)
        self.gyro_noise, self.accel_noise = float(gyro_noise_rad_s), float(accel_noise_m_s2)
        self.gyro_bias = np.asarray(gyro_bias_rad_s, float)
        self.hold_s = float(hold_s)
        self.drift = drift_ppm * 1e-6
        self.rng = np.random.default_rng(seed)
        self.panel = panel
        self._lock = threading.Lock()
        self._t: list[float] = []
        self._ypr: list[tuple[float, float, float]] = []
        self._k = 0
        self._queue: collections.deque[bytes] = collections.deque()
        self._hist_n = 0
        self._t_arr = np.zeros(0)
        self._ypr_arr = np.zeros((0, 3))
        self._t0: float | None = None
        self.period_s = 0.001
        self.device_offset_us = 123_456_789  # the DK2's counter starts anywhere

    # ---- clocks -------------------------------------------------------------------------------
    def host_clock(self) -> float:
        """The headset side's host clock (real time minus the hold)."""
        return time.monotonic() - self.hold_s

    def device_us(self, t: float) -> int:
        return round(t * (1.0 + self.drift) * 1e6) + self.device_offset_us

    # ---- rig positions ------------------------------------------------------------------------
    def feed(self, st: RigStatus) -> None:
        with self._lock:
            if self._t and st.t_host <= self._t[-1]:
                return
            if self._t and st.t_host - self._t[-1] < BURST_S:
                # a second report read in the same burst (the reader was starved): both carry the same
                # late arrival time, so together they would make a near-vertical step. Only the first is
                # kept (samples may already follow it), as the report's analysis does.
                return
            self._t.append(st.t_host)
            self._ypr.append(st.pos)

    def rig_at(self, t: float) -> tuple[float, float, float] | None:
        """Linear interpolation of the reported positions; None beyond the newest report."""
        with self._lock:
            if not self._t or t > self._t[-1]:
                return None
            i = bisect.bisect_right(self._t, t)
            if i == 0:
                return self._ypr[0]
            t0, t1 = self._t[i - 1], self._t[min(i, len(self._t) - 1)]
            a, b = self._ypr[i - 1], self._ypr[min(i, len(self._t) - 1)]
        w = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
        return (a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1]), a[2] + w * (b[2] - a[2]))

    def head_quat(self, t: float) -> np.ndarray | None:
        ypr = self.rig_at(t - self.delay_s)
        if ypr is None:
            return None
        return quat_mul(rig_quat(*ypr), self.q_mount)

    # ---- hidapi read --------------------------------------------------------------------------
    def read(self, max_length: int, timeout_ms: int = 0) -> list[int]:
        """hidapi's read: a non-blocking read (timeout 0) returns only what is already queued, as a
        device's input buffer does, so a reader draining it gets what was due and no more."""
        self._alive()
        if not self._queue and timeout_ms > 0:
            deadline = time.monotonic() + timeout_ms / 1000.0
            while True:
                self._generate()
                if self._queue or time.monotonic() >= deadline:
                    break
                # sleep until the next sample is due, so it is read as soon as it exists
                due = self._next_due() - self.host_clock()
                time.sleep(min(max(due, 0.0001), 0.002))
        if not self._queue:
            return []
        self.reads += 1
        return list(self._queue.popleft()[:max_length])

    def _next_due(self) -> float:
        if self._t0 is None:
            return self.host_clock() + 0.001
        return self._t0 + self._k * self.period_s

    def _generate(self) -> None:
        """Every sample that is due (its time has passed on the shifted clock and the rig reports around
        it are in), in one vectorised pass: Python per sample could not keep up with 1 kHz."""
        now = self.host_clock()
        with self._lock:
            if not self._t:
                return
            if self._hist_n != len(self._t):  # only convert when new reports arrived
                self._t_arr, self._ypr_arr = np.array(self._t), np.array(self._ypr)
                self._hist_n = len(self._t)
            t_hist, ypr_hist = self._t_arr, self._ypr_arr
        if self._t0 is None:
            self._t0 = max(now, t_hist[0] + self.delay_s + 0.002)
        h = 0.5 * self.period_s
        last_ok = min(now, t_hist[-1] + self.delay_s - h)  # newest time the reports cover
        n = math.floor((last_ok - self._t0) / self.period_s) + 1 - self._k
        if n <= 0:
            return
        n = min(n, 2000)
        v = self._t0 + (self._k + np.arange(n)) * self.period_s

        def head(t: np.ndarray) -> np.ndarray:
            tr = t - self.delay_s
            ypr = np.stack([np.interp(tr, t_hist, ypr_hist[:, i]) for i in range(3)], axis=-1)
            return quat_mul(rig_quat(ypr[:, 0], ypr[:, 1], ypr[:, 2]), self.q_mount)

        qa, qb, q = head(v - h), head(v + h), head(v)
        omega = quat.log_map(quat_mul(quat_conj(qa), qb)) / self.period_s  # body rates
        gyro = omega + self.gyro_bias + self.rng.normal(0.0, self.gyro_noise, (n, 3))
        up = np.broadcast_to(np.array([0.0, GRAVITY, 0.0]), (n, 3))
        accel = quat_rotate(quat_conj(q), up) + self.rng.normal(0.0, self.accel_noise, (n, 3))
        fc = np.zeros(n, np.int64)
        fts = np.zeros(n, np.int64)
        fid = np.zeros(n, np.int64)
        if self.panel is not None:
            for i, vi in enumerate(v):
                c, t_vsync, f = self.panel.scanned_at(float(vi))
                fc[i], fid[i] = c, f
                fts[i] = self.device_us(t_vsync) if t_vsync is not None else 0
        zeros = np.zeros((n, 3))
        fields = {
            "num_samples": np.ones(n, np.int64),
            "sample_count": (self._k + np.arange(n)) & 0xFFFF,
            "temperature": np.full(n, 2500),
            "timestamp": np.array([self.device_us(float(x)) for x in v], np.int64) & 0xFFFFFFFF,
            "accel": np.round(np.stack([accel, zeros], 1) * 1e4).astype(np.int64),
            "gyro": np.round(np.stack([gyro, zeros], 1) * 1e4).astype(np.int64),
            "mag": np.tile(np.array([2000, -4000, 1000]), (n, 1)),
            "frame_count": fc & 0xFFFF,
            "frame_timestamp": fts & 0xFFFFFFFF,
            "frame_id": fid & 0xFF,
        }
        for row in pack_tracker_reports(fields):
            self._queue.append(row.tobytes())
        self._k += n

    def listener(self) -> Callable[[RigStatus], None]:
        return self.feed
