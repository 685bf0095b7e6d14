"""Panel vsyncs from the report stream: the settled FrameID, counters going backwards, unreported vsyncs."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from riftd.core.sensor import REPORT_DTYPE
from riftd.latency import VsyncExtractor


def _reports(rows: list[tuple[float, int, float, int]]) -> NDArray[np.void]:
    """REPORT_DTYPE rows from (t_host_s = t_device_s, frame_count, frame_t_device_s, frame_id)."""
    r = np.zeros(len(rows), REPORT_DTYPE)
    for i, (t_host, count, t_v, fid) in enumerate(rows):
        r[i]["t_host_s"] = t_host
        r[i]["t_device_s"] = t_host
        r[i]["frame_count"] = count
        r[i]["frame_t_device_s"] = t_v
        r[i]["frame_id"] = fid
    return r


def test_vsync_extractor_uses_the_settled_frame_id_and_counts_backwards() -> None:
    ex = VsyncExtractor()
    out = ex.feed(
        _reports([(0.0, 1, 0.0, 9), (0.001, 1, 0.0, 10), (0.002, 2, 0.013, 10), (0.003, 1, 0.0, 3)])
    )
    assert list(out["frame_count"]) == [1] and list(out["frame_id"]) == [10]
    assert ex.backwards == 1
    out = ex.feed(_reports([(0.02, 5, 0.05, 11)]))
    assert list(out["frame_count"]) == [2] and ex.skipped_counts == 2
    bad = _reports([(0.03, 6, 0.06, 12)])
    bad["frame_t_device_s"] = np.nan
    assert len(ex.feed(bad)) == 0 and ex.non_finite == 1
    last = ex.flush()
    assert list(last["frame_count"]) == [5] and list(last["unreported_before"]) == [2]
