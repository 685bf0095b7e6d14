"""The simulated HIL bench (``riftd hil --headset sim [--probe sim]``): a ``riftd.hil.bench.Bench`` whose
headset is the fake DK2 following the rig (``riftd.sim.headset``), read through the real DK2 link, whose
panel is a ``riftd.sim.panel.SimPanel`` on the free-running 75 Hz grid, and whose light probe is the
simulated photodiode (``riftd.sim.probe``) watching that panel over a pty, read by the real probe driver.

Everything on the headset's side runs ``hold_s`` behind real time (``riftd.sim.headset``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Protocol

from riftd.drivers.probe import LightProbe
from riftd.drivers.rig import RigError, RigStatus
from riftd.hil.bench import HeadsetSide
from riftd.sim.device_clock import HeldClock
from riftd.sim.dk2 import FakeHidModule
from riftd.sim.headset import RigFollowingImu, rig_headset
from riftd.sim.panel import SimPanel
from riftd.sim.probe import SimProbe

#: The panel's first vsync, after the bench's clock starts (any phase will do; not 0, so that vsyncs
#: and the presenter's frame slots do not line up by accident).
VSYNC_PHASE_S = 0.0037


class PositionSource(Protocol):
    """What the simulated headset needs of a rig (a ``riftd.drivers.rig.Rig``): its reported positions."""

    def add_listener(self, fn: Callable[[RigStatus], None]) -> None: ...


@dataclass
class SimOptions:
    """The simulated headset and probe (``--sim-*``)."""

    mount_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    delay_ms: float = 0.0
    gyro_noise_rad_s: float = 0.002
    gyro_bias_rad_s: tuple[float, float, float] = (0.002, -0.001, 0.0015)
    probe_delay_ms: float = 13.0
    hold_s: float = 0.15


class SimBench:
    """``probe``: "sim" (the simulated photodiode on the simulated panel), a pyserial URL of a real
    probe, or None."""

    def __init__(self, options: SimOptions | None = None, probe: str | None = None):
        self.options = options or SimOptions()
        self.probe = probe
        self.clock = HeldClock(self.options.hold_s)
        self.panel: SimPanel | None = None
        self.imu: RigFollowingImu | None = None
        self._sims: list[SimProbe] = []

    @property
    def needs_window(self) -> bool:
        return False  # the patch is on the simulated panel

    def meta(self) -> dict[str, object]:
        return {"sim": asdict(self.options) | {"note": "headset side runs hold_s behind real time"}}

    def open_headset(self, rig: PositionSource) -> HeadsetSide:
        from riftd.drivers import open_source

        s = self.options
        self.panel = SimPanel.free_running(self.clock() + VSYNC_PHASE_S)
        self.imu = RigFollowingImu(
            mount_rpy_deg=s.mount_rpy_deg,
            delay_s=s.delay_ms / 1000.0,
            gyro_noise_rad_s=s.gyro_noise_rad_s,
            gyro_bias_rad_s=s.gyro_bias_rad_s,
        )
        rig.add_listener(self.imu.feed)
        device = rig_headset(self.imu, self.clock, self.panel)
        link = open_source("dk2:", hid_module=FakeHidModule(device), clock=self.clock, path=device.path)
        link.open()
        return HeadsetSide(link, self.clock, self.panel, None)

    def open_probe(self, headset: HeadsetSide) -> LightProbe | None:
        from riftd.drivers.probe.serial_probe import SerialProbe

        if self.probe is None:
            return None
        url = self.probe
        if url == "sim":
            if self.panel is None:
                raise RigError("--probe sim watches the simulated panel: open the headset first")
            sim = SimProbe(self.panel, self.clock, delay_s=self.options.probe_delay_ms / 1000.0).start()
            self._sims.append(sim)
            url = sim.path
        probe = SerialProbe(url, clock=headset.clock)
        probe.open()
        return probe

    def close(self) -> None:
        for sim in self._sims:
            sim.close()
        self._sims.clear()
