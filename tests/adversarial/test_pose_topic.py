"""The pose topic is driven by the poses themselves (the pipeline's on_pose), rate-limited by a token
bucket: every new pose reaches a subscriber whose rate allows it, none arrives twice or out of order,
a fast publisher cannot push a slow subscriber past its rate, and the newest pose is not stranded
when the rate held it back."""

from __future__ import annotations

import json
import time

from riftd.api.subscriptions import POSE_BURST


def _publish(pipe, t: float) -> None:
    """What the pipeline's reader thread does for each fused sample: a new snapshot, then on_pose."""
    pipe.pose_snapshot = {"t": t, "q": [1.0, 0.0, 0.0, 0.0], "angular_velocity": [0.0, 0.0, 0.0]}
    for obs in pipe.observers:
        obs.on_pose(pipe.pose_snapshot)


def _next_pose(c) -> float:
    while True:
        msg = c.read()
        if msg.get("method") == "pose":
            return msg["params"]["t"]


def test_every_new_pose_reaches_a_subscriber_at_the_sample_rate(served, raw):
    _, path, pipe = served()
    c = raw(path)
    assert c.request("subscribe", {"topic": "pose", "rate_hz": 1000})["result"]["topic"] == "pose"
    assert _next_pose(c) == 1.0  # the stand-in's pose, sent at once on subscribing
    got = []
    for k in range(200):
        # published back to back, faster than 1000 Hz at times: a pose the bucket holds back is sent
        # when its token comes, so none is lost however the two clocks line up
        _publish(pipe, 2.0 + k * 1e-3)
        got.append(_next_pose(c))
    assert got == [2.0 + k * 1e-3 for k in range(200)]
    un = c.request("unsubscribe", {"topic": "pose"})["result"]
    assert un["delivered"] == 201 and un["dropped"] == 0


def test_a_fast_publisher_cannot_push_a_subscriber_past_its_rate(served, raw):
    _, path, pipe = served()
    c = raw(path)
    rate = 50.0
    c.request("subscribe", {"topic": "pose", "rate_hz": rate})
    assert _next_pose(c) == 1.0  # the pose at hand, sent at once: it takes the bucket's first token
    t0 = time.monotonic()
    n_published = 0
    while time.monotonic() - t0 < 0.5:
        n_published += 1
        _publish(pipe, 2.0 + n_published)
        time.sleep(0.0005)
    _publish(pipe, -1.0)  # the last pose, published once while the rate holds the subscriber back
    last, seen = None, []
    while last != -1.0:  # must come: the server retries when the token is due
        last = _next_pose(c)
        seen.append(last)
    elapsed = time.monotonic() - t0
    un = c.request("unsubscribe", {"topic": "pose"})["result"]
    assert n_published > 5 * rate * 0.5  # the publisher did outrun the rate
    assert un["delivered"] == len(seen) + 1 and un["dropped"] == 0
    # the bucket was empty at t0 and holds at most POSE_BURST tokens
    assert len(seen) <= rate * elapsed + POSE_BURST
    ts = seen[:-1]
    assert ts == sorted(set(ts))  # in order, none twice


def test_bench_serve_reads_the_servers_pose_notification_without_json(served, raw):
    """`bench serve` takes ``t`` from a pose notification by its form (json.loads costs the load
    process more than the server spends sending it); that form is the server's own."""
    from riftd.cli.bench.serve import _POSE_T

    _, path, pipe = served()
    c = raw(path)
    c.request("subscribe", {"topic": "pose", "rate_hz": 1000})
    for t in (1.0, -2.5e-7, 123456.789):
        if t != 1.0:
            _publish(pipe, t)
        line = c.line().rstrip(b"\n")
        m = _POSE_T.match(line)
        assert m is not None, line
        assert float(m.group(1)) == json.loads(line)["params"]["t"] == t
