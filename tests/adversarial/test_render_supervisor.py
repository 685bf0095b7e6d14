"""The render supervisor's logic with a stand-in process (no GL): a fault costs frames, not the
daemon; restarts back off; a shutdown ends waits at once."""

from __future__ import annotations

import time
from pathlib import Path

from riftd.daemon import render_stage
from riftd.daemon.config import Config
from riftd.daemon.render_stage import RenderFault, SupervisedRenderer


class StandInProcess:
    """Renders until told to fail; counts what was asked of it."""

    started = 0
    fail_next_starts = 0

    def __init__(self, config, display=None):
        if StandInProcess.fail_next_starts:
            StandInProcess.fail_next_starts -= 1
            raise RuntimeError("render process: cannot create an EGL context")
        StandInProcess.started += 1
        self.pid = 1000 + StandInProcess.started
        self.priority = {}
        self.broken = False
        self.erring = False
        self.closed = False

    def render(self, q, eye_positions=None, gaze=None, index=0, watch=None):
        if self.broken:
            raise RenderFault(f"the render process died (exit code -9), pid {self.pid}")
        if self.erring:
            raise RuntimeError("render process: ValueError: RenderSettings: density must be in [0.1, 3]")
        return render_stage._Stats(
            {"rays": {"primary": 10}, "pixels_reconstructed": 0, "gpu_ms": 1.0, "wall_ms": 1.0}
        )

    def read_image(self, watch=None):
        return b"image"

    def apply(self, config, watch=None):
        pass

    def close(self, deadline_s=0.0):
        self.closed = True


def _config() -> Config:
    return Config.load(None, user_file=Path("/nonexistent/riftd.toml"))


def test_a_dead_render_process_costs_frames_then_is_restarted_with_backoff(monkeypatch):
    StandInProcess.started, StandInProcess.fail_next_starts = 0, 0
    monkeypatch.setattr(render_stage, "BACKOFF_FIRST_S", 0.05)
    sup = SupervisedRenderer(_config(), start=StandInProcess)
    assert sup.render([1, 0, 0, 0]).rays == {"primary": 10}
    first = sup._proc
    first.broken = True
    stats = sup.render([1, 0, 0, 0])  # the fault: an unrendered frame, not an exception
    assert stats.rays == {} and stats.extra["unrendered"] is True
    assert first.closed and sup.health["state"] == "restarting" and "died" in sup.health["reason"]
    assert sup.render([1, 0, 0, 0]).rays == {}  # still inside the backoff: no restart yet
    StandInProcess.fail_next_starts = 1  # the first restart fails too: the backoff doubles
    deadline = time.monotonic() + 10
    while sup.health["restarts"] < 1 and time.monotonic() < deadline:
        sup.render([1, 0, 0, 0])
        time.sleep(0.01)
    assert sup.health["restarts"] == 1 and sup.health["state"] == "running"
    assert sup.render([1, 0, 0, 0]).rays == {"primary": 10}
    assert sup.unrendered >= 2 and sup.health["unrendered_frames"] == sup.unrendered
    sup.close()
    assert sup.health["state"] == "closed"


def test_overdue_reply_is_reported_and_a_hang_is_a_fault():
    sup = SupervisedRenderer(_config(), start=StandInProcess)
    sup.warm = True
    watch = render_stage.FrameWatch(sup, "frame 7", budget_s=0.001)
    watch.t0 -= 0.5  # waited 500 budgets
    watch.check()
    assert sup.health["state"] == "overdue" and "frame 7 overdue" in sup.health["reason"]
    watch.t0 -= sup.hang_s
    try:
        watch.check()
    except RenderFault as exc:
        assert "stopped or hung" in str(exc)
    else:
        raise AssertionError("a reply overdue past hang_s must be a fault")
    sup.close()


def test_a_frame_the_process_answers_with_an_error_is_lost_not_the_run():
    sup = SupervisedRenderer(_config(), start=StandInProcess)
    sup._proc.erring = True
    stats = sup.render([1, 0, 0, 0])
    assert stats.rays == {} and sup.health["state"] == "error" and "density" in sup.health["reason"]
    assert sup.health["frame_errors"] == 1 and sup.health["restarts"] == 0  # alive: no restart
    sup._proc.erring = False
    assert sup.render([1, 0, 0, 0]).rays == {"primary": 10} and sup.health["state"] == "running"
    sup.close()


def test_a_shutdown_stops_the_live_renderers_and_leaves_later_ones_alone():
    """shutdown() reaches every render process alive in this interpreter, and nothing else: a daemon
    stopped earlier in the same process (tests, in-process CLI runs) must not leave the next
    renderer 'shutting down' before its first frame."""
    StandInProcess.started, StandInProcess.fail_next_starts = 0, 0
    before = SupervisedRenderer(_config(), start=StandInProcess)
    render_stage.shutdown()
    assert before.stopping.is_set()
    after = SupervisedRenderer(_config(), start=StandInProcess)
    assert not after.stopping.is_set()
    stats = after.render((1.0, 0.0, 0.0, 0.0))
    assert stats.rays["primary"] == 10
