"""Live IN reports for the fake DK2 (``riftd.sim.dk2.FakeHidDevice``): what the firmware streams while
the host keeps it alive, made in real time from an IMU model.

The DK2 samples its IMU at 1 kHz of its own crystal (``DeviceClock``) and sends one tracker report per
sample when the host polls every millisecond (docs/dk2-protocol.md section 2: NumSamples 1; the
timestamp is the sample's device time in microseconds; the 16-bit sample counter counts every sample,
so reports hidraw dropped show as a gap). A report reaches the host at least ``min_delay_s`` after its
sample (the USB transfer). The IMU model decides what each sample reads: ``StillImu`` (a headset at
rest) or ``riftd.sim.headset.RigFollowingImu`` (one mounted on a rig). The frame fields are the
device's to fill when the report is read (its panel, ``riftd.sim.panel``).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from riftd.sim.device_clock import DeviceClock
from riftd.sim.dk2 import InReport
from riftd.sim.dk2_reports import pack_tracker_reports

F64 = NDArray[np.float64]
#: While the IMU model cannot yet say what a due sample reads (a rig position still to come), the
#: reader polls again this soon.
POLL_S = 0.002
_UNBOUNDED = 1 << 62  # the tick a model covering all time covers up to


@dataclass(frozen=True)
class ImuSamples:
    """What N samples read: ``gyro`` [N, 3] rad/s, ``accel`` [N, 3] m/s^2, ``mag`` [N, 3] gauss in the
    IMU frame, ``temperature_c`` [N]."""

    gyro: F64
    accel: F64
    mag: F64
    temperature_c: F64


class ImuModel(Protocol):
    """What a simulated headset's IMU reads, as a function of host time."""

    def coverage(self) -> tuple[float, float] | None:
        """The host-time span [from, until] it can give samples for now (None: none yet)."""
        ...

    def sample(self, t_host: F64) -> ImuSamples:
        """The samples taken at host times ``t_host`` [N] (ascending, within ``coverage``)."""
        ...


class StillImu:
    """A headset at rest, level: gravity along +Y, no rotation, no field, a steady temperature."""

    def __init__(self, gravity_m_s2: float = 9.81, temperature_c: float = 30.0):
        self.gravity = gravity_m_s2
        self.temperature_c = temperature_c

    def coverage(self) -> tuple[float, float] | None:
        return -math.inf, math.inf

    def sample(self, t_host: F64) -> ImuSamples:
        n = len(t_host)
        accel = np.zeros((n, 3))
        accel[:, 1] = self.gravity
        return ImuSamples(np.zeros((n, 3)), accel, np.zeros((n, 3)), np.full(n, self.temperature_c))


class LiveReports:
    """A ``riftd.sim.dk2.ReportSource``: one report per millisecond tick of ``device_clock`` from the
    first tick after ``start_host`` on, each emitted once the host clock passes its sample plus
    ``min_delay_s``. Ticks before the IMU model's coverage begins are skipped (the device was sampling;
    nobody knows what), as are the ones a reader too far behind would have lost (counted as skipped).

    Samples are made up to ``AHEAD_TICKS`` ahead of their time, where the model can already say what
    they read, in one vectorised batch: a reader draining one report per call would otherwise pay for
    the model once per sample.
    """

    AHEAD_TICKS = 64

    def __init__(
        self, imu: ImuModel, device_clock: DeviceClock, start_host: float, *, min_delay_s: float = 0.0
    ):
        self.imu = imu
        self.device_clock = device_clock
        self.min_delay_s = min_delay_s
        self._next_ms = math.ceil(device_clock.device(start_host) * 1e3)  # the next tick to emit
        self._made_ms = self._next_ms  # the next tick to make; [next, made) wait in _ready
        self._sample_count = 0  # the counter of the tick at _made_ms
        self._ready: collections.deque[tuple[int, InReport]] = collections.deque()

    def _covered_ms(self) -> int | None:
        """The newest tick the IMU model can make now (None: none yet); skips the ticks before its
        coverage starts."""
        span = self.imu.coverage()
        if span is None:
            return None
        lo, hi = span
        if lo > -math.inf and not self._ready:
            first_ok = math.ceil(self.device_clock.device(lo) * 1e3)
            if first_ok > self._made_ms:
                self._sample_count += first_ok - self._made_ms
                self._next_ms = self._made_ms = first_ok
        return math.floor(self.device_clock.device(hi) * 1e3) if hi < math.inf else _UNBOUNDED

    def _make(self, until_ms: int) -> None:
        """Make the samples of ticks [made, until_ms] in one batch."""
        n = until_ms - self._made_ms + 1
        if n <= 0:
            return
        ticks = self._made_ms + np.arange(n, dtype=np.int64)
        t_dev = ticks / 1e3
        t_host = self.device_clock.host(t_dev)
        s = self.imu.sample(t_host)
        zeros = np.zeros((n, 3))
        rows = pack_tracker_reports(
            {
                "num_samples": np.ones(n, np.int64),
                "sample_count": (self._sample_count + np.arange(n)) & 0xFFFF,
                "temperature": np.rint(s.temperature_c * 100).astype(np.int64),
                "timestamp": (ticks * 1000) & 0xFFFFFFFF,
                "accel": np.rint(np.stack([s.accel, zeros], 1) * 1e4).astype(np.int64),
                "gyro": np.rint(np.stack([s.gyro, zeros], 1) * 1e4).astype(np.int64),
                "mag": np.rint(s.mag * 1e4).astype(np.int64),
            }
        )
        for i in range(n):
            self._ready.append(
                (int(ticks[i]), InReport(rows[i].tobytes(), float(t_host[i]), float(t_dev[i])))
            )
        self._sample_count += n
        self._made_ms += n

    def _skip(self, count: int) -> None:
        """Ticks the reader lost: dropped from the made ones first, the rest never made."""
        for _ in range(min(count, len(self._ready))):
            self._ready.popleft()
        self._next_ms += count
        if self._next_ms > self._made_ms:
            self._sample_count += self._next_ms - self._made_ms
            self._made_ms = self._next_ms

    def emitted(self, now: float | None, keep: int) -> tuple[list[InReport], int]:
        if now is None:
            raise ValueError("live reports need the device's clock (FakeHidDevice(clock=...))")
        due = math.floor(self.device_clock.device(now - self.min_delay_s) * 1e3)
        covered = self._covered_ms()
        if covered is None:
            return [], 0
        last = min(due, covered)
        skipped = 0
        if last - self._next_ms >= keep:  # the reader fell behind: only the newest `keep` are left
            skipped = last - self._next_ms - keep + 1
            self._skip(skipped)
        if last >= self._made_ms:
            self._make(min(covered, last + self.AHEAD_TICKS))
        out = []
        while self._ready and self._ready[0][0] <= last:
            out.append(self._ready.popleft()[1])
        self._next_ms = max(self._next_ms, last + 1)
        return out, skipped

    def wait_s(self, now: float | None) -> float | None:
        if now is None:
            return None
        covered = self._covered_ms()
        if covered is None or covered < self._next_ms:
            return POLL_S  # the model cannot say yet what the next sample reads
        due = self.device_clock.host(self._next_ms / 1e3) + self.min_delay_s
        return max(due - now, 0.0)
