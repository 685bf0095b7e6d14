"""The bench a HIL run measures: the headset on the rig and the light probe, and the panel the probe
patch is shown on. ``riftd.hil.runner`` reaches them only through ``Bench``: ``RealBench`` here opens
real devices (any headset source spec, a probe on a pyserial URL, the patch in a window on the DK2's
monitor); the command line injects a simulated one for ``--headset sim`` (``riftd.sim.bench``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from riftd.core.sensor import ConnectHook, LatencyTester, SensorSource
from riftd.drivers.probe import LightProbe
from riftd.drivers.rig import Rig
from riftd.hil.panel import HilPanel

log = logging.getLogger("riftd.hil")


@dataclass
class HeadsetSide:
    """The opened headset: its link (reading, recording to the run's capture), the host clock everything
    on the headset's side of the bench is timed on, the panel the bench simulates (None: a real headset,
    whose patch the runner shows in a window) and its latency tester switch (None: off or none)."""

    link: SensorSource
    clock: Callable[[], float]
    panel: HilPanel | None = None
    read_pixel: LatencyTester | None = None


class Bench(Protocol):
    """What ``riftd.hil.runner.run_hil`` needs of the headset and the probe."""

    @property
    def needs_window(self) -> bool:
        """Whether the probe patch goes in a window on the DK2's monitor (opened before the rig moves)."""
        ...

    def meta(self) -> dict[str, object]:
        """What run.json records about this bench (beyond the headset and probe specs)."""
        ...

    def open_headset(self, rig: Rig) -> HeadsetSide:
        """Open the headset (the rig is connected; a simulated headset follows its reports)."""
        ...

    def open_probe(self, headset: HeadsetSide) -> LightProbe | None:
        """Open the light probe, timed on the headset side's clock (None: the run has none)."""
        ...

    def close(self) -> None:
        """Free what the bench started (the run has closed the link and the probe)."""
        ...


class RealBench:
    """Real devices: the headset per its source spec (``dk2:`` ...), the probe on a pyserial URL."""

    def __init__(self, headset: str = "dk2:", probe: str | None = None):
        self.headset = headset
        self.probe = probe

    @property
    def needs_window(self) -> bool:
        return self.probe is not None

    def meta(self) -> dict[str, object]:
        return {}

    def open_headset(self, rig: Rig) -> HeadsetSide:
        """With a probe, ReadPixel goes on (after every open and reconnect), so the reports carry the
        FrameID of the window's frames."""
        from riftd.drivers import open_source

        link = open_source(self.headset)
        switch = None
        hooked = False  # the source runs the hook after every open and reconnect
        if self.probe is not None and link.capabilities.latency_tester:
            switch = link.latency_tester()
            if switch is not None:
                hooked = link.add_connect_hook(_enable_on_connect(switch))
        elif self.probe is not None:
            log.warning("the headset %s has no latency tester: FrameID latency will be missing", self.headset)
        link.open()
        if switch is not None and not hooked:
            switch.enable()
        return HeadsetSide(link, time.monotonic, None, switch)

    def open_probe(self, headset: HeadsetSide) -> LightProbe | None:
        if self.probe is None:
            return None
        from riftd.drivers.probe.serial_probe import SerialProbe

        probe = SerialProbe(self.probe, clock=headset.clock)
        probe.open()
        return probe

    def close(self) -> None:
        """Nothing of its own to free."""


def _enable_on_connect(switch: LatencyTester) -> ConnectHook:
    def hook(_source: SensorSource) -> None:
        switch.enable()

    return hook
