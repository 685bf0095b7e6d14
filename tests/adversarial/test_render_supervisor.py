"""The render supervisor's logic with stand-in processes (no GL) on an injected clock: a fault costs
frames, not the daemon; restarts back off; a shutdown ends waits at once, for its own daemon only."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from riftd.core.contracts import empty_rays
from riftd.daemon.config import Config
from riftd.daemon.render_process import RenderFault
from riftd.daemon.supervisor import BACKOFF_FIRST_S, FrameWatch, SupervisedRenderer, SupervisedRenderers
from tests.support.daemon import StandInStarts

Q = np.array([1.0, 0.0, 0.0, 0.0])


class Clock:
    """Monotonic seconds that move only when the test says so."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _config() -> Config:
    return Config.load(None, user_file=Path("/nonexistent/riftd.toml"))


def test_a_dead_render_process_costs_frames_then_is_restarted_with_backoff() -> None:
    clock, starts = Clock(), StandInStarts()
    sup = SupervisedRenderer(_config(), start=starts, clock=clock)
    assert sup.render(Q).rays["primary"] == 10
    first = starts.procs[0]
    first.broken = True
    stats = sup.render(Q)  # the fault: an unrendered frame, not an exception
    assert stats.rays == empty_rays() and stats.unrendered is True
    assert first.closed and sup.health["state"] == "restarting" and "died" in str(sup.health["reason"])
    assert sup.health.get("retry_in_s") == BACKOFF_FIRST_S
    assert sup.render(Q).unrendered and len(starts.procs) == 1  # still inside the backoff: no restart
    starts.fail_next = 1  # the first restart fails too: the backoff doubles
    clock.t += BACKOFF_FIRST_S
    assert sup.render(Q).unrendered and sup.health.get("retry_in_s") == 2 * BACKOFF_FIRST_S
    clock.t += BACKOFF_FIRST_S
    assert sup.render(Q).unrendered and len(starts.stopping) == 2  # the doubled wait is not over
    clock.t += BACKOFF_FIRST_S
    assert sup.render(Q).rays["primary"] == 10  # restarted
    assert sup.health["restarts"] == 1 and sup.health["state"] == "running"
    assert sup.health["pid"] == starts.procs[1].pid and sup.health.get("retry_in_s") is None
    assert sup.unrendered == 4 and sup.health.get("unrendered_frames") == sup.unrendered
    sup.close()
    assert sup.health["state"] == "closed" and starts.procs[1].closed


def test_overdue_reply_is_reported_and_a_hang_is_a_fault() -> None:
    clock = Clock()
    sup = SupervisedRenderer(_config(), start=StandInStarts(), clock=clock)
    sup.warm = True
    watch = FrameWatch(sup, "frame 7", budget_s=0.001)
    clock.t += 0.5  # waited 500 budgets
    watch.check()
    assert sup.health["state"] == "overdue" and "frame 7 overdue" in str(sup.health["reason"])
    assert sup.health.get("overdue_replies") == 1
    clock.t += sup.hang_s
    with pytest.raises(RenderFault, match="stopped or hung"):
        watch.check()
    sup.close()


def test_a_fresh_process_gets_longer_for_its_first_frame() -> None:
    clock = Clock()
    sup = SupervisedRenderer(_config(), start=StandInStarts(), clock=clock)
    watch = FrameWatch(sup, "frame 0", budget_s=0.01)  # not warm: shaders compile on the first frame
    clock.t += sup.hang_s + 1.0
    watch.check()  # overdue, but not yet a hang
    assert sup.health["state"] == "overdue"
    sup.close()


def test_a_frame_the_process_answers_with_an_error_is_lost_not_the_run() -> None:
    starts = StandInStarts()
    sup = SupervisedRenderer(_config(), start=starts)
    starts.procs[0].erring = True
    stats = sup.render(Q)
    assert stats.unrendered and sup.health["state"] == "error" and "density" in str(sup.health["reason"])
    assert sup.health.get("frame_errors") == 1 and sup.health["restarts"] == 0  # alive: no restart
    starts.procs[0].erring = False
    assert sup.render(Q).rays["primary"] == 10 and sup.health["state"] == "running"
    sup.close()


def test_a_shutdown_stops_its_own_daemons_renderers_and_leaves_another_alone() -> None:
    """Each daemon's supervision is its own: one stopped earlier in the same interpreter (tests,
    in-process CLI runs) must not leave the next one's renderer 'shutting down' before its first frame."""
    starts = StandInStarts()
    before = SupervisedRenderers(start=starts)
    stopped = before(_config())
    assert starts.stopping[0] is before.supervision.stopping  # the process it starts waits on it too
    before.supervision.shutdown()
    assert stopped.stopping.is_set()
    starts.procs[0].broken = True
    assert stopped.render(Q).unrendered  # a fault after the shutdown is final: no restart
    assert stopped.health["state"] == "stopped" and len(starts.procs) == 1
    after = SupervisedRenderers(start=starts)
    assert after.supervision.status() is None  # nothing built yet
    renderer = after(_config())
    assert not renderer.stopping.is_set()
    assert renderer.render(Q).rays["primary"] == 10
    status = after.supervision.status()
    assert status is not None and status["state"] == "running"
    before_status = before.supervision.status()
    assert before_status is not None and before_status["state"] == "stopped"
