"""A host-clock jump inside a capture: a discontinuity with bounded work, counted and warned about."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from riftd.core.device_info import DeviceInfo
from riftd.core.sensor import (
    REPORT_DTYPE,
    SAMPLE_DTYPE,
    EndOfStream,
    LinkState,
    SampleBatch,
    SensorSource,
    SourceCapabilities,
    StreamStats,
)
from riftd.daemon.config import Config
from riftd.daemon.pipeline import Pipeline

from .conftest import HANG_GUARD_S


class JumpySource(SensorSource):
    """2 s of 1000 Hz samples whose host time jumps by ``jump_s`` after the first second."""

    kind = "replay"
    capabilities = SourceCapabilities(virtual_clock=True, finite=True)

    def __init__(self, jump_s: float) -> None:
        n = 2000
        s = np.zeros(n, SAMPLE_DTYPE)
        s["t_device_s"] = np.arange(n) / 1000.0
        s["t_host_s"] = 1000.0 + s["t_device_s"] + 0.002
        s["t_host_s"][n // 2 :] += jump_s
        s["sample_count"] = np.arange(n)
        s["accel"][:, 1] = 9.81
        self.all, self._i = s, 0
        self._stats = StreamStats()

    def open(self) -> None:
        pass

    def read(self, timeout_s: float = 0.1) -> SampleBatch | None:
        if self._i >= len(self.all):
            raise EndOfStream
        s = self.all[self._i : self._i + 50]
        self._i += len(s)
        self._stats.samples += len(s)
        r = np.zeros(len(s) // 2, REPORT_DTYPE)
        r["t_host_s"] = s["t_host_s"][::2]
        return SampleBatch(s, r)

    def close(self) -> None:
        pass

    @property
    def state(self) -> LinkState:
        return LinkState.CONNECTED

    @property
    def stats(self) -> StreamStats:
        return self._stats

    @property
    def device(self) -> DeviceInfo:
        return DeviceInfo(serial="JUMP", product="jumpy capture")

    def clock(self) -> float:
        return float(self.all["t_host_s"][max(0, self._i - 1)])


@pytest.mark.parametrize("jump_s", [1e6, -1e6, 3.0e9])
def test_host_clock_jump_is_bounded_counted_and_warned(
    jump_s: float, caplog: pytest.LogCaptureFixture
) -> None:
    config = Config.load(None, user_file=Path("/nonexistent/riftd.toml"))
    p = Pipeline(JumpySource(jump_s), config, renderer_factory=None, realtime=False)
    p.start()
    assert p.join(HANG_GUARD_S), "the replay did not finish: slots are being latched across the jump"
    st = p.status()
    assert st["samples"] == 2000 and p.error is None
    assert st["host_clock_jumps"] == 1
    # Two seconds of capture latch about 150 slots (75 Hz), not 75 per second of the jump.
    assert p.frames <= 2 * 75 + 10
    assert any("host time jumped" in r.getMessage() for r in caplog.records)
