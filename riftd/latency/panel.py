"""When the DK2 panel lights its rows relative to vsync (the ``[panel]`` section of the HMD config)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import overload

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class ScanTiming:
    """When the DK2 panel lights its rows relative to vsync.

    Defaults from LibOVR 0.4.4's DK2 profile (`CreateDebugHMDInfo`; 75 Hz per the real device and Monado); the
    ``[panel]`` section of configs/hmd/dk2.toml holds the same values, ``from_hmd_config``.
    """

    refresh_hz: float = 75.0
    vsync_to_first_row_s: float = 27.3e-6
    scan_out_s: float = 13.1e-3  # first to last scanline
    persistence: float = 0.18  # fraction of the frame period each row stays lit

    @property
    def frame_period_s(self) -> float:
        return 1.0 / self.refresh_hz

    @property
    def mid_scan_s(self) -> float:
        """Vsync to the middle of the scan-out (the centre column of the landscape frame)."""
        return self.vsync_to_first_row_s + 0.5 * self.scan_out_s

    @overload
    def column_time_s(self, x: float, width: int = ...) -> float: ...
    @overload
    def column_time_s(self, x: NDArray[np.float64], width: int = ...) -> NDArray[np.float64]: ...

    def column_time_s(self, x: NDArray[np.float64] | float, width: int = 1920) -> NDArray[np.float64] | float:
        """Vsync to the moment landscape column(s) ``x`` (0 = left) are lit: the scan runs right to left."""
        frac = (width - 1 - np.asarray(x, dtype=float)) / max(width - 1, 1)
        t: NDArray[np.float64] | float = self.vsync_to_first_row_s + frac * self.scan_out_s
        return t

    @classmethod
    def from_hmd_config(cls, path: str | Path | None = None) -> ScanTiming:
        """Values from the ``[panel]`` section of the HMD config (default: the bundled one), defaults for
        keys it lacks. A broken file raises ValueError naming file, line and key."""
        from riftd.render.hmd_config import load_hmd_config

        section = load_hmd_config(path, partial=True).get("panel", {})
        keys = {  # dk2.toml [panel] key -> field (the HMD schema has checked each value)
            "refresh_hz": "refresh_hz",
            "vsync_to_first_scanline_s": "vsync_to_first_row_s",
            "first_to_last_scanline_s": "scan_out_s",
            "persistence": "persistence",
        }
        return cls(**{name: float(section[key]) for key, name in keys.items() if key in section})
