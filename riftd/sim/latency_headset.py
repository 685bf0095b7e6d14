"""The headset's part in the FrameID loop, simulated: a live fake DK2 for the window and daemon tests, and
whole runs in numpy for the latency estimator's tests.

The headset has its own microsecond clock (``DeviceClock``), which runs ``skew`` fast or slow against
the host's (crystals differ by tens of ppm) and may drift. Reports reach the host after a transport
delay that is never below a fixed minimum and has a one-sided tail (``TransportJitter``). The panel
(``riftd.sim.panel.SimPanel.after_present``) starts scanning out a presented frame a chosen ``delay_s``
after it was presented (device clock), keeps the last frame on when nothing new came (a repeated
FrameID), and drops frames that were replaced before their vsync; every IN report carries the
(FrameCount, FrameTimestamp, FrameID) of the latest vsync, with FrameID settling ``id_settle_s`` after
it (the firmware reads the pixel during the scan).

``FakeHeadset`` is the fake DK2 (``riftd.sim.dk2.FakeHidDevice``) set up for the loop;
``synthetic_run`` builds a whole run (REPORT_DTYPE rows plus frame records plus the truth);
``riftd.sim.latency_loop`` runs the loop through a presenter in this process.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from riftd.core.sensor import REPORT_DTYPE, LatencyTester, SensorError
from riftd.drivers.dk2 import codec
from riftd.latency import PresentedFrame
from riftd.sim.device_clock import DeviceClock
from riftd.sim.dk2 import FakeHidDevice
from riftd.sim.imu_reports import LiveReports, StillImu
from riftd.sim.panel import SimPanel

F64 = NDArray[np.float64]


class FakeHeadset(FakeHidDevice):
    """The fake DK2 as the FrameID loop needs it (a preset of ``FakeHidDevice``, which does all the work).

    A still IMU streams one report per millisecond of the headset's own clock (up for 1 s, running
    ``skew`` fast), reaching the host ``min_delay_s`` after its sample; the panel starts each frame the
    presentation path reports (``delivered(green, t_present_host)``) ``delay_s`` after its present. The
    Display report (13) is the headset's at power-up: rolling shutter, ReadPixel off, so FrameID reads 0
    until the latency tester switches it on. Feature GET/SET, keep-alive, plugging and the 64-report
    hidraw queue are the base's. Works with ``FakeHidModule`` and Dk2Link.
    """

    def __init__(
        self,
        delay_s: float,
        clock: Callable[[], float] | None = None,
        skew: float = 80e-6,
        min_delay_s: float = 50e-6,
    ):
        features = codec.default_feature_reports()
        display = codec.Display(brightness=255, flags=0x43, persistence=345, total_rows=1920)  # RP off
        features[13] = codec.encode_report(display)
        clock = clock or time.monotonic
        t0 = clock()
        device_clock = DeviceClock(host0=t0 - 1.0, skew=skew)  # the device has been up for 1 s
        super().__init__(
            features=features,
            source=LiveReports(StillImu(), device_clock, t0, min_delay_s=min_delay_s),
            panel=SimPanel.after_present(delay_s),
            device_clock=device_clock,
            clock=clock,
        )
        self.host_clock: Callable[[], float] = clock


class HidFeatures:
    """``get_feature``/``set_feature`` and ``latency_tester`` of a SensorSource over a hidapi-like device."""

    def __init__(self, device: FakeHidDevice):
        self.device = device

    def latency_tester(self) -> LatencyTester | None:
        from riftd.drivers.dk2.latency_tester import ReadPixelSwitch

        return ReadPixelSwitch(self)

    def get_feature(self, report_id: int) -> bytes:
        return bytes(self.device.get_feature_report(report_id, codec.FEATURE_SIZES[report_id]))

    def set_feature(self, data: bytes) -> None:
        """hidapi's -1 is a failure, as the live link treats it (``send_feature_report`` never raises)."""
        if self.device.send_feature_report(bytes(data)) < 0:
            raise SensorError(f"SET feature report {data[0]} failed: hidapi returned -1")


@dataclass
class TransportJitter:
    """USB + scheduling delay: min_s + exponential(mean_s), plus rare late spikes and whole stalls."""

    min_s: float = 80e-6
    mean_s: float = 300e-6
    spike_p: float = 0.02
    spike_s: float = 4e-3
    stall_every_s: float = 3.0  # a reader stall: every report in stall_s arrives at its end
    stall_s: float = 40e-3

    def delays(self, t_emit_host: F64, rng: np.random.Generator) -> F64:
        """Arrival times [N] of reports emitted at ``t_emit_host`` [N] (host s, ascending)."""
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
        out: F64 = np.maximum.accumulate(arrive)  # one pipe: reports never overtake each other
        return out


@dataclass
class SyntheticRun:
    reports: NDArray[np.void]  # REPORT_DTYPE, arrival order
    frames: list[PresentedFrame]
    panel: SimPanel
    clock: DeviceClock
    t_present_device: dict[int, float]  # truth


def _present_frames(
    panel: SimPanel,
    clock: DeviceClock,
    rng: np.random.Generator,
    seconds: float,
    fps: float,
    skip_every: int,
    double_every: int,
) -> tuple[list[PresentedFrame], dict[int, float]]:
    """Frames at ``fps`` from 0.5 s on, each presented on ``panel``: (frame records, device present times)."""
    frames: list[PresentedFrame] = []
    truth: dict[int, float] = {}
    t = clock.host0 + 0.5
    k = 0
    period = 1.0 / fps
    while t < clock.host0 + seconds - 0.2:
        t_present = t + rng.uniform(0.0, 1.5e-3)
        t_imu_dev = round(clock.device(t_present - 4e-3 - rng.uniform(0, 1e-3)) * 1e6) / 1e6
        t_pose = clock.host(t_imu_dev) + 0.4e-3 + rng.uniform(0, 0.3e-3)
        t_dispatch = t_pose + 0.2e-3
        frames.append(PresentedFrame(k, t_imu_dev, t_pose, t_dispatch, t_present))
        truth[k] = clock.device(t_present)
        panel.present_frame(k, truth[k])
        k += 1
        if double_every and k % double_every == 0:
            t_present2 = t_present + 1e-3
            t_imu2 = round(clock.device(t_present2 - 3e-3) * 1e6) / 1e6
            frames.append(PresentedFrame(k, t_imu2, t_present2 - 2e-3, t_present2 - 1.8e-3, t_present2))
            truth[k] = clock.device(t_present2)
            panel.present_frame(k, truth[k])
            k += 1
        t += 1.5 * period if (skip_every and k % skip_every == 0) else period
    return frames, truth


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
    rng = np.random.default_rng(seed)
    clock = clock or DeviceClock(host0=1000.0, skew=80e-6, drift_per_s=-1e-6)
    jitter = jitter or TransportJitter()
    panel = SimPanel.after_present(delay_s)
    frames, truth = _present_frames(panel, clock, rng, seconds, fps, skip_every, double_every)
    # Reports: one per device millisecond; the newest sample's timestamp is the emission time.
    t_dev = np.arange(0.0, clock.device(clock.host0 + seconds), 1e-3)
    t_emit_host = clock.host(t_dev)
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


def write_run_capture(
    run: SyntheticRun, path: str | os.PathLike[str], device_t0_us: int = 4_294_000_000
) -> None:
    """Record a synthetic run like ``riftd run --record``: the IN reports as a usbmon pcapng and the frame
    records beside it (``frame_log_path``). ``device_t0_us`` near 2^32 makes the device clock wrap."""
    from riftd.drivers.usbmon import CaptureWriter
    from riftd.latency import FrameLogWriter, frame_log_path

    with CaptureWriter(path) as w:
        for row in run.reports:
            rep = codec.TrackerReport(
                num_samples=1,
                sample_count=int(row["sample_count"]) & 0xFFFF,
                temperature_c=30.0,
                timestamp_us=(device_t0_us + round(float(row["t_device_s"]) * 1e6)) & 0xFFFFFFFF,
                accel=((0.0, 9.81, 0.0), (0.0, 0.0, 0.0)),
                frame_count=int(row["frame_count"]) & 0xFFFF,
                frame_timestamp_us=(device_t0_us + round(float(row["frame_t_device_s"]) * 1e6)) & 0xFFFFFFFF,
                frame_id=int(row["frame_id"]),
            )
            w.write_in(float(row["t_host_s"]), codec.encode_report(rep))
    with FrameLogWriter(
        frame_log_path(Path(path)), {"display": "synthetic", "capture_clock_offset_s": 0.0}
    ) as log:
        for f in run.frames:
            log.write(f)


__all__ = [
    "FakeHeadset",
    "HidFeatures",
    "SyntheticRun",
    "TransportJitter",
    "synthetic_run",
    "truth_present_to_vsync",
    "write_run_capture",
]
