"""A simulated DK2 panel and clock for latency tests: plays the headset's part in the FrameID loop.

The headset has its own microsecond clock, which runs ``skew`` fast or slow against the host's (crystals
differ by tens of ppm) and may drift. Reports reach the host after a transport delay that is never below a
fixed minimum and has a one-sided tail (``TransportJitter``). The panel (``SimulatedPanel``) starts
scanning out a presented frame a chosen ``delay_s`` after it was presented (device clock), keeps the last
frame on when nothing new came (a repeated FrameID), and drops frames that were replaced before their
vsync. It writes the (FrameCount, FrameTimestamp, FrameID) of the latest vsync into every IN report, with
FrameID settling ``id_settle_s`` after the vsync (the firmware reads the pixel during the scan).

``synthetic_run`` builds a whole run (REPORT_DTYPE rows plus frame records plus the truth) in numpy for
the estimator tests; ``FakePanelHid`` (in ``riftd.latency_loop``) uses ``SimulatedPanel`` live.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np

from riftd.latency import FrameRecord


@dataclass
class DeviceClock:
    """device = (host - host0) * (1 + skew + drift_per_s * (host - host0) / 2): a skew that changes linearly."""

    host0: float = 0.0
    skew: float = 80e-6
    drift_per_s: float = 0.0  # change of skew per second (temperature)

    def device(self, t_host: np.ndarray | float) -> np.ndarray | float:
        dt = np.asarray(t_host, dtype=float) - self.host0
        return dt * (1.0 + self.skew + 0.5 * self.drift_per_s * dt)

    def host(self, t_device: np.ndarray | float) -> np.ndarray | float:
        # Invert the quadratic with Newton steps (converges in 2-3 for ppm-sized terms).
        d = np.asarray(t_device, dtype=float)
        x = d / (1.0 + self.skew)
        for _ in range(4):
            f = x * (1.0 + self.skew + 0.5 * self.drift_per_s * x) - d
            fp = 1.0 + self.skew + self.drift_per_s * x
            x = x - f / fp
        return x + self.host0


@dataclass
class TransportJitter:
    """USB + scheduling delay: min_s + exponential(mean_s), plus rare late spikes and whole stalls."""

    min_s: float = 80e-6
    mean_s: float = 300e-6
    spike_p: float = 0.02
    spike_s: float = 4e-3
    stall_every_s: float = 3.0  # a reader stall: every report in stall_s arrives at its end
    stall_s: float = 40e-3

    def delays(self, t_emit_host: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        n = t_emit_host.size
        d = self.min_s + rng.exponential(self.mean_s, n)
        spikes = rng.random(n) < self.spike_p
        d[spikes] += rng.uniform(0, self.spike_s, int(spikes.sum()))
        arrive = t_emit_host + d
        if self.stall_every_s > 0:
            phase = np.mod(t_emit_host, self.stall_every_s)
            in_stall = phase < self.stall_s
            stall_end = t_emit_host - phase + self.stall_s
            arrive = np.where(in_stall, np.maximum(arrive, stall_end), arrive)
        return np.maximum.accumulate(arrive)  # one pipe: reports never overtake each other


@dataclass
class SimulatedPanel:
    """The panel's side of the latency tester, on the device clock."""

    delay_s: float
    refresh_hz: float = 75.0
    id_settle_s: float = 1.5e-3
    _vsync_t: list[float] = field(default_factory=list)  # device time of each vsync
    _vsync_id: list[int] = field(default_factory=list)
    _vsync_frame: list[int] = field(default_factory=list)  # frame first shown at this vsync, -1: a repeat
    shown: dict[int, float] = field(default_factory=dict)  # frame index -> device time of its first vsync

    def present(self, index: int, t_present_device: float) -> None:
        """A frame was presented at ``t_present_device``; it starts its scan-out ``delay_s`` later."""
        t_v = round((t_present_device + self.delay_s) * 1e6) / 1e6  # FrameTimestamp is whole microseconds
        period = 1.0 / self.refresh_hz
        # A frame presented within half a period of the previous one replaces it (never scanned out).
        while self._vsync_t and self._vsync_t[-1] > t_v - 0.5 * period:
            self._vsync_t.pop()
            self._vsync_id.pop()
            replaced = self._vsync_frame.pop()
            self.shown.pop(replaced, None)
        # Nothing new for more than a frame period: the panel repeated the last frame at each period.
        if self._vsync_t:
            t = self._vsync_t[-1] + period
            while t < t_v - 0.5 * period:
                self._vsync_t.append(round(t * 1e6) / 1e6)
                self._vsync_id.append(self._vsync_id[-1])
                self._vsync_frame.append(-1)
                t += period
        self._vsync_t.append(t_v)
        self._vsync_id.append(index % 256)
        self._vsync_frame.append(index)
        self.shown[index] = t_v

    def state_at(self, t_device: float) -> tuple[int, float, int]:
        """(FrameCount, FrameTimestamp, FrameID) an IN report sampled at ``t_device`` carries."""
        i = bisect.bisect_right(self._vsync_t, t_device) - 1
        if i < 0:
            return 0, 0.0, 0
        fid = self._vsync_id[i]
        if t_device - self._vsync_t[i] < self.id_settle_s and i > 0:
            fid = self._vsync_id[i - 1]  # the pixel is read during the scan: the old value for a moment
        return i + 1, self._vsync_t[i], fid

    def states_at(self, t_device: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        vt = np.asarray(self._vsync_t, dtype=float)
        vid = np.asarray(self._vsync_id, dtype=np.int64)
        i = np.searchsorted(vt, t_device, side="right") - 1
        ok = i >= 0
        ic = np.clip(i, 0, None)
        count = np.where(ok, i + 1, 0)
        ts = np.where(ok, vt[ic] if vt.size else 0.0, 0.0)
        fid = np.where(ok, vid[ic] if vid.size else 0, 0)
        settling = ok & (i > 0) & (t_device - ts < self.id_settle_s)
        prev = vid[np.clip(i - 1, 0, None)] if vid.size else fid
        fid = np.where(settling, prev, fid)
        return count, ts, fid


@dataclass
class SyntheticRun:
    reports: np.ndarray  # REPORT_DTYPE, arrival order
    frames: list[FrameRecord]
    panel: SimulatedPanel
    clock: DeviceClock
    t_present_device: dict[int, float]  # truth


def synthetic_run(
    delay_s: float,
    seconds: float = 12.0,
    fps: float = 75.0,
    seed: int = 0,
    clock: DeviceClock | None = None,
    jitter: TransportJitter | None = None,
    skip_every: int = 37,
    double_every: int = 53,
) -> SyntheticRun:
    """A whole run in numpy: 1 kHz reports, frames at ``fps``, a panel delaying each by ``delay_s``.

    Every ``skip_every``-th frame is late by 1.5 periods (the panel repeats the last frame), every
    ``double_every``-th frame is followed 1 ms later by another one (the first is never shown).
    """
    from riftd.drivers.base import REPORT_DTYPE

    rng = np.random.default_rng(seed)
    clock = clock or DeviceClock(host0=1000.0, skew=80e-6, drift_per_s=-1e-6)
    jitter = jitter or TransportJitter()
    panel = SimulatedPanel(delay_s=delay_s)
    frames: list[FrameRecord] = []
    truth: dict[int, float] = {}
    t = clock.host0 + 0.5
    k = 0
    period = 1.0 / fps
    while t < clock.host0 + seconds - 0.2:
        t_present = t + rng.uniform(0.0, 1.5e-3)
        t_imu_dev = round(float(clock.device(t_present - 4e-3 - rng.uniform(0, 1e-3))) * 1e6) / 1e6
        t_pose = float(clock.host(t_imu_dev)) + 0.4e-3 + rng.uniform(0, 0.3e-3)
        t_dispatch = t_pose + 0.2e-3
        frames.append(FrameRecord(k, t_imu_dev, t_pose, t_dispatch, t_present))
        truth[k] = float(clock.device(t_present))
        panel.present(k, truth[k])
        k += 1
        if double_every and k % double_every == 0:
            t_present2 = t_present + 1e-3
            t_imu2 = round(float(clock.device(t_present2 - 3e-3)) * 1e6) / 1e6
            frames.append(FrameRecord(k, t_imu2, t_present2 - 2e-3, t_present2 - 1.8e-3, t_present2))
            truth[k] = float(clock.device(t_present2))
            panel.present(k, truth[k])
            k += 1
        t += 1.5 * period if (skip_every and k % skip_every == 0) else period
    # Reports: one per device millisecond; the newest sample's timestamp is the emission time.
    t_dev = np.arange(0.0, float(clock.device(clock.host0 + seconds)), 1e-3)
    t_emit_host = np.asarray(clock.host(t_dev))
    t_arrive = jitter.delays(t_emit_host, rng)
    count, ts, fid = panel.states_at(t_dev)
    rows = np.zeros(t_dev.size, REPORT_DTYPE)
    rows["t_host_s"] = t_arrive
    rows["t_device_s"] = t_dev
    rows["sample_count"] = np.arange(t_dev.size)
    rows["num_samples"] = 1
    rows["frame_count"] = count
    rows["frame_t_device_s"] = ts
    rows["frame_id"] = fid
    return SyntheticRun(rows, frames, panel, clock, truth)


def truth_present_to_vsync(run: SyntheticRun) -> dict[int, float]:
    """Injected delay per shown frame (exact, from the panel): first vsync minus present, device clock."""
    return {k: run.panel.shown[k] - run.t_present_device[k] for k in run.panel.shown}
