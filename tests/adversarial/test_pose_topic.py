"""The pose topic is driven by the poses themselves (the pipeline's on_pose), rate-limited by a token
bucket: every new pose reaches a subscriber whose rate allows it, none arrives twice or out of order,
a fast publisher cannot push a slow subscriber past its rate, and the newest pose is not stranded
when the rate held it back. The bound itself is checked on injected times; over the socket, what
arrives is counted against the server's own count."""

from __future__ import annotations

import json
import random

import pytest

from riftd.api.subscriptions import POSE_BURST, Subscription

from .conftest import MakeRaw, Raw, Serve


def _next_pose(c: Raw) -> float:
    while True:
        msg = c.read()
        params = msg.get("params")
        if msg.get("method") == "pose" and isinstance(params, dict):
            t = params["t"]
            assert isinstance(t, float)
            return t


class _Nobody:
    """A subscriber that is never sent anything: the bucket is driven on its own."""

    def __init__(self) -> None:
        self.subs: dict[str, Subscription] = {}

    def notify(self, topic: str, data: bytes, sub: Subscription) -> None:
        raise AssertionError("not sent")

    def drop_pending(self, topic: str) -> None:
        pass

    def has_pending(self, topic: str) -> bool:
        return False


def test_every_new_pose_reaches_a_subscriber_at_the_sample_rate(served: Serve, raw: MakeRaw) -> None:
    _, path, pipe = served()
    c = raw(path)
    assert c.request("subscribe", {"topic": "pose", "rate_hz": 1000})["result"] == {
        "topic": "pose",
        "rate_hz": 1000.0,
        "method": "pose",
    }
    assert _next_pose(c) == 1.0  # the stand-in's pose, sent at once on subscribing
    got = []
    for k in range(200):
        # published back to back, faster than 1000 Hz at times: a pose the bucket holds back is sent
        # when its token comes, so none is lost however the two clocks line up
        pipe.publish(2.0 + k * 1e-3)
        got.append(_next_pose(c))
    assert got == [2.0 + k * 1e-3 for k in range(200)]
    assert c.request("unsubscribe", {"topic": "pose"})["result"] == {
        "topic": "pose",
        "delivered": 201,
        "dropped": 0,
    }


@pytest.mark.parametrize("rate", [50.0, 333.0, 1000.0])
def test_a_fast_publisher_cannot_push_a_subscriber_past_its_rate(rate: float) -> None:
    """The token bucket on injected times: a publisher 40 times faster than the rate, with jitter and
    bursts. In every window of T seconds at most rate x T + POSE_BURST poses go (each window checked:
    for the last message j of a window, the worst first message i is the one maximising rate t_i - i),
    and over the whole run the subscriber gets its rate, not less."""
    rng = random.Random(int(rate))
    sub = Subscription(_Nobody(), "pose", rate, now=0.0)
    now, sent = 0.0, []
    while now < 2.0:
        now += rng.choice((0.0, rng.uniform(0.0, 1.0 / (20.0 * rate))))
        if sub.admit(now) == 0.0:
            sent.append(now)
    best_i = worst = float("-inf")
    for j, t in enumerate(sent):
        best_i = max(best_i, rate * t - j)
        worst = max(worst, (j + 1 - rate * t) + best_i)
    assert worst <= POSE_BURST + 1e-6
    assert rate * now <= len(sent) <= rate * now + POSE_BURST


@pytest.mark.realtime
def test_a_fast_publisher_over_the_socket_gets_what_the_server_counts(served: Serve, raw: MakeRaw) -> None:
    """End to end: poses published as fast as the test can, then a last one while the rate holds the
    subscriber back. The last one comes (the server retries when its token is due); every pose that
    came is counted by the server as delivered, none as dropped, in order, none twice."""
    _, path, pipe = served()
    c = raw(path)
    rate = 50.0
    c.request("subscribe", {"topic": "pose", "rate_hz": rate})
    assert _next_pose(c) == 1.0  # the pose at hand, sent at once: it takes the bucket's first token
    n_published = 2000
    for k in range(n_published):
        pipe.publish(2.0 + k)
    pipe.publish(-1.0)  # the last pose, published once while the rate holds the subscriber back
    last, seen = None, []
    while last != -1.0:  # must come: the server retries when the token is due
        last = _next_pose(c)
        seen.append(last)
    un = c.request("unsubscribe", {"topic": "pose"})["result"]
    assert un == {"topic": "pose", "delivered": len(seen) + 1, "dropped": 0}
    assert len(seen) < n_published  # the rate held most of them back
    ts = seen[:-1]
    assert ts == sorted(set(ts))  # in order, none twice


def test_bench_serve_reads_the_servers_pose_notification_without_json(served: Serve, raw: MakeRaw) -> None:
    """`bench serve` takes ``t`` from a pose notification by its form (json.loads costs the load
    process more than the server spends sending it); that form is the server's own."""
    from riftd.cli.bench.serve_load import _POSE_T

    _, path, pipe = served()
    c = raw(path)
    c.request("subscribe", {"topic": "pose", "rate_hz": 1000})
    for t in (1.0, -2.5e-7, 123456.789):
        if t != 1.0:
            pipe.publish(t)
        line = c.line().rstrip(b"\n")
        m = _POSE_T.match(line)
        assert m is not None, line
        assert float(m.group(1)) == json.loads(line)["params"]["t"] == t
