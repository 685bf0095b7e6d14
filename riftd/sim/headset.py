"""A simulated DK2 mounted on a rig: the fake DK2 (``riftd.sim.dk2.FakeHidDevice``) whose IMU follows the
rig's reported motion.

The headset is mounted on the rig with a fixed rotation ``mount`` (head = rig * mount) and its IMU sees
the rig's motion ``delay_s`` late, with white gyro/accelerometer noise and a constant gyro bias. It
follows the positions the rig driver reads back (``feed`` each ``RigStatus``), so it works with any rig,
real or simulated, and needs no model of the rig's planner.

Timing: positions arrive at the poll rate (10-50 Hz), far slower than the 1 kHz IMU. To interpolate
between two polls instead of extrapolating past the newest one, the headset runs ``hold_s`` behind real
time: the sample for time ``v`` is made once real time reaches ``v + hold_s``. Everything on the headset
side of the bench (its HID link, the panel, the probe) therefore reads the shifted clock
``riftd.sim.device_clock.HeldClock`` (``time.monotonic() - hold_s``), on which a sample arrives when it
was taken (plus the USB transfer), as from a real-time device; the rig keeps real time, so the lag
between rig and headset is ``delay_s`` and nothing else.

Rig angles (deg) to orientation: ``riftd.hil.rig_angles`` (q = Ry(yaw) Rx(pitch) Rz(roll), the order
``riftd.sim.head_motion`` uses for head motion); ``mount_rpy_deg`` = (roll, pitch, yaw) of the mounting.
"""

from __future__ import annotations

import bisect
import threading
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from riftd.core import quat
from riftd.drivers.dk2 import codec
from riftd.drivers.rig import RigStatus
from riftd.hil.analysis import BURST_S
from riftd.hil.rig_angles import quat_from_rpy, rig_quat
from riftd.sim.device_clock import DeviceClock
from riftd.sim.dk2 import FakeHidDevice
from riftd.sim.head_motion import GRAVITY
from riftd.sim.imu_reports import ImuSamples, LiveReports
from riftd.sim.panel import SimPanel

F64 = NDArray[np.float64]
#: The magnetometer reads a fixed field (gauss): the HIL analysis fuses 6D, without it.
MAG_GAUSS = (0.2, -0.4, 0.1)
SERIAL = "SIMHIL00000000000001"
SAMPLE_S = 0.001  # the IMU's sample period
#: A report reaches the host this long after its sample, on average: the DK2's interrupt endpoint is
#: polled once per 1 ms USB frame, out of step with its 1 kHz sampling (USB 2.0 spec 5.7.4).
USB_WAIT_S = 0.0005


class RigFollowingImu:
    """An ``riftd.sim.imu_reports.ImuModel``: the IMU of a headset mounted on a rig, from the rig's
    reported positions (``feed``). Its samples are for host times (the bench's shifted clock)."""

    def __init__(
        self,
        mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0),
        delay_s: float = 0.0,
        gyro_noise_rad_s: float = 0.002,
        accel_noise_m_s2: float = 0.02,
        gyro_bias_rad_s: tuple[float, float, float] = (0.002, -0.001, 0.0015),
        seed: int = 0,
        temperature_c: float = 25.0,
    ):
        self.q_mount = quat_from_rpy(*mount_rpy_deg)
        self.delay_s = float(delay_s)
        self.gyro_noise, self.accel_noise = float(gyro_noise_rad_s), float(accel_noise_m_s2)
        self.gyro_bias = np.asarray(gyro_bias_rad_s, float)
        self.temperature_c = temperature_c
        self.rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._t: list[float] = []
        self._ypr: list[tuple[float, float, float]] = []
        self._hist_n = 0
        self._t_arr = np.zeros(0)
        self._ypr_arr = np.zeros((0, 3))

    # ---- rig positions ------------------------------------------------------------------------
    def feed(self, st: RigStatus) -> None:
        """A position the rig reported (a rig listener)."""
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

    def head_quat(self, t: float) -> F64 | None:
        """The headset's orientation at host time ``t`` (None: the rig has not reported that far)."""
        ypr = self.rig_at(t - self.delay_s)
        if ypr is None:
            return None
        return quat.mul(rig_quat(*ypr), self.q_mount)

    # ---- the ImuModel -------------------------------------------------------------------------
    def coverage(self) -> tuple[float, float] | None:
        """From just after the first report (the delay on) to half a sample before the newest one:
        samples interpolate between reports, never extrapolate."""
        with self._lock:
            if not self._t:
                return None
            return self._t[0] + self.delay_s + 0.002, self._t[-1] + self.delay_s - 0.5 * SAMPLE_S

    def _history(self) -> tuple[F64, F64]:
        with self._lock:
            if self._hist_n != len(self._t):  # only convert when new reports arrived
                self._t_arr, self._ypr_arr = np.array(self._t), np.array(self._ypr)
                self._hist_n = len(self._t)
            return self._t_arr, self._ypr_arr

    def sample(self, t_host: F64) -> ImuSamples:
        """Body rates from the orientation half a sample either side; specific force: gravity in the
        IMU frame. Vectorised: Python per sample could not keep up with 1 kHz."""
        t_hist, ypr_hist = self._history()
        n = len(t_host)
        h = 0.5 * SAMPLE_S

        def head(t: F64) -> F64:
            tr = t - self.delay_s
            ypr = np.stack([np.interp(tr, t_hist, ypr_hist[:, i]) for i in range(3)], axis=-1)
            return quat.mul(rig_quat(ypr[:, 0], ypr[:, 1], ypr[:, 2]), self.q_mount)

        qa, qb, q = head(t_host - h), head(t_host + h), head(t_host)
        omega = quat.log_map(quat.mul(quat.conj(qa), qb)) / SAMPLE_S  # body rates
        gyro = omega + self.gyro_bias + self.rng.normal(0.0, self.gyro_noise, (n, 3))
        up = np.broadcast_to(np.array([0.0, GRAVITY, 0.0]), (n, 3))
        accel = quat.rotate(quat.conj(q), up) + self.rng.normal(0.0, self.accel_noise, (n, 3))
        mag = np.broadcast_to(np.array(MAG_GAUSS), (n, 3)).copy()
        return ImuSamples(gyro, accel, mag, np.full(n, self.temperature_c))


def rig_headset(
    imu: RigFollowingImu,
    clock: Callable[[], float],
    panel: SimPanel | None = None,
    drift_ppm: float = 30.0,
    transport_s: float = USB_WAIT_S,
) -> FakeHidDevice:
    """The fake DK2 whose IMU is ``imu``, read on ``clock`` (the bench's shifted clock), optionally
    with the bench's panel in its reports (ReadPixel on: the bench's stand-in for the latency tester's
    switch). Its crystal runs ``drift_ppm`` fast and its counter starts anywhere, so the host side has to
    map its clock; each report reaches the host ``transport_s`` after its sample."""
    features = codec.default_feature_reports()
    features[10] = codec.encode_report(codec.Serial(serial="SIMHIL000001"))
    features[19] = codec.encode_report(codec.Uuid(uuid=SERIAL))
    display = codec.Display(brightness=255, flags=0x43, persistence=345, total_rows=1920)
    features[13] = codec.encode_report(display.with_flags(read_pixel=True))
    drift = drift_ppm * 1e-6
    device_clock = DeviceClock(host0=-123.456789 / (1.0 + drift), skew=drift)
    return FakeHidDevice(
        features=features,
        source=LiveReports(imu, device_clock, clock(), min_delay_s=transport_s),
        panel=panel,
        device_clock=device_clock,
        clock=clock,
        serial=SERIAL,
        enforce_keepalive=False,
    )
