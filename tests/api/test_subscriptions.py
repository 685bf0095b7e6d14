"""Subscriptions on a virtual clock: the pose topic's token bucket (checked exactly, every window), the
retry that keeps the newest pose from being stranded, the frames/status timer, and ending them."""

from __future__ import annotations

import math
import random

from riftd.api import rpc
from riftd.api.subscriptions import POSE_BURST, Subscription, Subscriptions
from riftd.core.contracts import JsonObject, PoseSnapshot

from .conftest import Inbox, VirtualLoop, pose_at


class Topics:
    """A TopicSource whose content the test sets; counts how often each message is built."""

    def __init__(self) -> None:
        self.pose: JsonObject | None = pose_at(1.0)
        self.frame: JsonObject | None = {"index": 0, "t": 0.0}
        self.state = "connected"
        self.builds = {"pose": 0, "frame": 0, "status": 0}

    def pose_message(self) -> tuple[object, bytes] | None:
        self.builds["pose"] += 1
        return None if self.pose is None else (self.pose["t"], rpc.dumps(self.pose)[:-1])

    def last_frame(self) -> JsonObject | None:
        self.builds["frame"] += 1
        return self.frame

    def status(self) -> JsonObject:
        self.builds["status"] += 1
        return {"state": self.state}


SNAPSHOT = PoseSnapshot(0.0, 0.0, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, "connected")


def _setup(loop: VirtualLoop) -> tuple[Subscriptions, Topics, Inbox]:
    topics = Topics()
    return Subscriptions(loop, topics), topics, Inbox(loop)


def _publish(subs: Subscriptions, topics: Topics, t: float) -> None:
    """What the reader thread does per fused batch: a new pose, then on_pose."""
    topics.pose = pose_at(t)
    subs.on_pose(SNAPSHOT)


def _at_most_rate_t_plus_burst(times: list[float], rate: float) -> None:
    """In every window [times[i], times[j]] (i <= j): at most rate x (its length) + POSE_BURST messages,
    i.e. (j - i + 1) - rate (t_j - t_i) <= POSE_BURST. The worst i for each j is the one that maximises
    rate t_i - i, kept as a running maximum, so every window is checked in one pass."""
    best_i, worst = -math.inf, -math.inf
    for j, t in enumerate(times):
        best_i = max(best_i, rate * t - j)
        worst = max(worst, (j + 1 - rate * t) + best_i)
    assert worst <= POSE_BURST + 1e-6, worst


def test_a_subscriber_at_the_sample_rate_gets_every_pose(vloop: VirtualLoop) -> None:
    subs, topics, inbox = _setup(vloop)
    subs.subscribe(inbox, "pose", 1000.0)
    vloop.run_until(vloop.now)
    assert inbox.poses() == [(vloop.now, 1.0)]  # the current pose at once
    rng = random.Random(3)
    t0 = vloop.now
    published = []
    for k in range(2000):  # 1 kHz with +-0.4 ms of jitter: at times two poses come 0.2 ms apart
        t = 2.0 + k * 1e-3
        vloop.run_until(t0 + (k + 1) * 1e-3 + rng.uniform(-4e-4, 4e-4))
        _publish(subs, topics, t)
        published.append(t)
        vloop.run_until(vloop.now)
    vloop.run_until(vloop.now + 0.01)
    got = [t for _, t in inbox.poses()[1:]]
    assert got == published  # every one, in order, none twice
    assert inbox.subs["pose"].delivered == 2001 and inbox.subs["pose"].dropped == 0


def test_a_fast_publisher_cannot_push_a_subscriber_past_its_rate(vloop: VirtualLoop) -> None:
    rate = 50.0
    subs, topics, inbox = _setup(vloop)
    subs.subscribe(inbox, "pose", rate)
    t0 = vloop.now
    for k in range(4000):  # 2 s at 2 kHz, 40 times the subscriber's rate
        vloop.run_until(t0 + k * 5e-4)
        _publish(subs, topics, 2.0 + k)
    last = 2.0 + 3999
    vloop.run_until(vloop.now + 1.0)  # the last pose is due when its token is
    sent = inbox.poses()
    times = [when for when, _ in sent]
    _at_most_rate_t_plus_burst(times, rate)
    ts = [t for _, t in sent]
    assert ts == sorted(set(ts)) and ts[-1] == last  # in order, none twice, the newest not stranded
    assert rate * 2.0 <= len(sent) <= rate * 2.0 + POSE_BURST  # the rate, not less
    assert vloop.pending() == 0  # nothing left scheduled once the newest pose went


def test_the_token_bucket_is_the_rate_over_any_window() -> None:
    """Subscription.admit alone, on publish times of every spacing: the bound holds for each window
    and a subscriber that waits out its gap is never refused."""
    rng = random.Random(11)
    for rate in (1.0, 7.5, 60.0, 333.0, 1000.0):
        sub = Subscription(Inbox(VirtualLoop()), "pose", rate, now=0.0)
        now, sent = 0.0, []
        for _ in range(3000):
            now += rng.choice((0.0, 1e-5, 1e-3, rng.expovariate(rate)))
            if sub.admit(now) == 0.0:
                sent.append(now)
        _at_most_rate_t_plus_burst(sent, rate)
        wait = sub.admit(now)
        if wait > 0.0:
            assert sub.admit(now + wait) == 0.0  # the wait it names is enough


def test_a_pose_is_sent_once_and_the_loop_woken_once(vloop: VirtualLoop) -> None:
    subs, topics, inbox = _setup(vloop)
    subs.on_pose(SNAPSHOT)
    assert vloop.threadsafe_calls == 0  # no pose subscribers: the loop is not woken at all
    subs.subscribe(inbox, "pose", 1000.0)
    vloop.run_until(vloop.now)
    for _ in range(5):  # several poses before the loop runs: one wake-up
        _publish(subs, topics, 3.0)
    assert vloop.threadsafe_calls == 1
    vloop.run_until(vloop.now + 0.01)
    subs.on_pose(SNAPSHOT)  # no new pose since: nothing sent
    vloop.run_until(vloop.now + 0.01)
    assert [t for _, t in inbox.poses()] == [1.0, 3.0]
    assert vloop.threadsafe_calls == 2


def test_each_pose_is_built_once_for_every_subscriber(vloop: VirtualLoop) -> None:
    subs, topics, _ = _setup(vloop)
    inboxes = [Inbox(vloop) for _ in range(10)]
    for box in inboxes:
        subs.subscribe(box, "pose", 1000.0)
    vloop.run_until(vloop.now + 0.01)  # every bucket has its token again
    builds = topics.builds["pose"]
    _publish(subs, topics, 5.0)
    vloop.run_until(vloop.now)
    assert topics.builds["pose"] == builds + 1
    assert all([t for _, t in box.poses()][-1] == 5.0 for box in inboxes)


def test_frames_only_when_new_and_status_on_every_tick(vloop: VirtualLoop) -> None:
    subs, topics, inbox = _setup(vloop)
    t0 = vloop.now
    subs.subscribe(inbox, "frames", 10.0)
    subs.subscribe(inbox, "status", 4.0)
    vloop.run_until(t0 + 0.25)
    topics.frame = {"index": 1, "t": 0.1}
    vloop.run_until(t0 + 1.0 - 1e-9)
    frames = [(round(when - t0, 6), p["index"]) for when, m, p in inbox.got if m == "frame"]
    status = [round(when - t0, 6) for when, m, _ in inbox.got if m == "status"]
    assert frames == [(0.0, 0), (0.3, 1)]  # the first tick after it changed, and only then
    assert status == [0.0, 0.25, 0.5, 0.75]  # status at its rate, changed or not


def test_a_tick_builds_each_message_once_for_all_due_subscribers(vloop: VirtualLoop) -> None:
    subs, topics, _ = _setup(vloop)
    boxes = [Inbox(vloop) for _ in range(5)]
    for box in boxes:
        subs.subscribe(box, "status", 2.0)
    vloop.run_until(vloop.now)
    assert topics.builds["status"] == 1 and all(len(b.got) == 1 for b in boxes)


def test_unsubscribe_and_forget_end_the_subscriptions(vloop: VirtualLoop) -> None:
    subs, _, inbox = _setup(vloop)
    first = subs.subscribe(inbox, "pose", 10.0)
    again = subs.subscribe(inbox, "pose", 20.0)  # a new rate replaces the subscription
    assert inbox.subs == {"pose": again} and first not in subs.all and subs.pose_subscribers == 1
    subs.subscribe(inbox, "status", 1.0)
    assert subs.unsubscribe(inbox, "frames") is None
    assert subs.unsubscribe(inbox, "pose") is again and inbox.dropped_topics == ["pose"]
    assert subs.pose_subscribers == 0
    subs.forget(inbox)
    assert inbox.subs == {} and not subs.all
    vloop.run_until(vloop.now + 10.0)
    assert vloop.pending() == 0  # the timer stops with the last subscription


def test_a_retry_pending_at_stop_is_cancelled(vloop: VirtualLoop) -> None:
    subs, topics, inbox = _setup(vloop)
    subs.subscribe(inbox, "pose", 1.0)
    vloop.run_until(vloop.now)
    _publish(subs, topics, 9.0)
    vloop.run_until(vloop.now)  # held back: a retry is scheduled for its token
    subs.subscribe(inbox, "status", 1.0)
    assert vloop.pending() >= 1
    subs.cancel()
    vloop.run_until(vloop.now + 5.0)
    assert [t for _, t in inbox.poses()] == [1.0]
