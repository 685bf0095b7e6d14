"""The one simulated panel (riftd.sim.panel.SimPanel) in both its uses: the HIL bench's free-running
75 Hz panel and the FrameID loop's panel that scans out a chosen delay after each present."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from riftd.drivers.rig import RigStatus

from riftd.sim.bench import SimBench
from riftd.sim.latency_headset import FakeHeadset, synthetic_run
from riftd.sim.panel import SimPanel

PERIOD = 1 / 75


class _Rig:
    """The one call the simulated bench makes on a rig: a listener for its positions."""

    def __init__(self) -> None:
        self.listeners: list[Callable[[RigStatus], None]] = []

    def add_listener(self, fn: Callable[[RigStatus], None]) -> None:
        self.listeners.append(fn)


def test_the_latency_loop_and_the_hil_bench_use_the_same_panel_model() -> None:
    headset = FakeHeadset(delay_s=0.01)
    assert type(headset.panel) is SimPanel and headset.panel.delay_s == 0.01
    assert type(synthetic_run(0.01, seconds=1.0).panel) is SimPanel
    bench = SimBench()
    rig = _Rig()
    side = bench.open_headset(rig)
    try:
        assert type(side.panel) is SimPanel and side.panel is bench.panel
        assert bench.panel is not None and bench.panel.t_origin is not None and bench.panel.clock == "host"
        assert bench.imu is not None and rig.listeners == [bench.imu.feed]
    finally:
        side.link.close()
        bench.close()


def test_free_running_vsyncs_come_on_the_grid_whatever_is_presented() -> None:
    p = SimPanel.free_running(t_origin=10.0)
    count, t_v, fid = p.state_at(10.0 + 3.5 * PERIOD)
    assert (count, fid) == (3, 0) and t_v == pytest.approx(10.0 + 3 * PERIOD)  # nothing presented yet
    p.present(10.0 + 3.2 * PERIOD, 7, white=True)  # scanned out from vsync 4 on
    assert p.state_at(10.0 + 3.9 * PERIOD)[2] == 0
    count, _, fid = p.state_at(10.0 + 6.5 * PERIOD)  # repeated at every vsync until the next frame
    assert (count, fid) == (6, 7)
    scanned = p.frame_scanned_before(10.0 + 4.1 * PERIOD)
    assert scanned is not None and scanned.white and scanned.frame_id == 7
    assert scanned.t_vsync == pytest.approx(10.0 + 4 * PERIOD)


def test_a_frame_replaced_before_its_vsync_is_never_shown_on_either_timing() -> None:
    grid = SimPanel.free_running(t_origin=0.0)
    grid.present(0.2 * PERIOD, 1)
    grid.present(0.6 * PERIOD, 2)  # same vsync: the first never reaches the panel
    assert grid.state_at(1.5 * PERIOD)[2] == 2 and len(grid.shown) == 1
    late = SimPanel.after_present(delay_s=0.005)
    late.present_frame(0, 1.000)
    late.present_frame(1, 1.003)  # within half a period of frame 0's pending vsync: replaces it
    assert set(late.shown) == {1} and late.shown[1] == pytest.approx(1.008)


def test_after_present_the_panel_repeats_and_the_frame_id_settles() -> None:
    p = SimPanel.after_present(delay_s=0.010)
    p.present_frame(0, 1.0)
    p.present_frame(1, 1.0 + 3 * PERIOD)  # two periods with nothing new: two repeats between
    assert p._vsync_frame == [0, -1, -1, 1]
    t1 = p.shown[1]
    assert p.state_at(t1 + 0.001) == (4, t1, 0)  # the pixel is read during the scan: the old ID first
    assert p.state_at(t1 + 0.002) == (4, t1, 1)
    count, ts, fid = p.states_at(np.array([0.5, t1 + 0.001, t1 + 0.002]))
    assert count.tolist() == [0, 4, 4] and fid.tolist() == [0, 0, 1] and ts[1] == t1
