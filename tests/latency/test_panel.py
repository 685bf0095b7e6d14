"""Panel scan timing from the HMD config's [panel] section."""

from __future__ import annotations

from pathlib import Path

import pytest

from riftd.latency import ScanTiming


def test_scan_timing_from_config(tmp_path: Path) -> None:
    cfg = tmp_path / "dk2.toml"
    cfg.write_text("[panel]\nrefresh_hz = 90.0\nfirst_to_last_scanline_s = 0.012\n")
    t = ScanTiming.from_hmd_config(cfg)
    assert t.refresh_hz == 90.0 and t.scan_out_s == 0.012 and t.vsync_to_first_row_s == 27.3e-6
    assert ScanTiming.from_hmd_config() == ScanTiming()  # the bundled dk2.toml says what the doc says
    assert ScanTiming().column_time_s(1919) == pytest.approx(27.3e-6)
    assert ScanTiming().column_time_s(0) == pytest.approx(27.3e-6 + 13.1e-3)
    cfg.write_text("[panel]\nrefresh_hz = -1\n")
    with pytest.raises(ValueError, match=r"panel\.refresh_hz"):
        ScanTiming.from_hmd_config(cfg)
    cfg.write_text("[display\n")
    with pytest.raises(ValueError, match=r"dk2\.toml"):
        ScanTiming.from_hmd_config(cfg)
