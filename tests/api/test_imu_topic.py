"""The imu topic on a virtual clock: every sample fed reaches a subscriber in order, none twice, batched
at its rate; a subscriber whose socket is full holds one message and counts what the ring overwrote
meanwhile; the fusion state rides along."""

from __future__ import annotations

import itertools
import json

import numpy as np

from riftd.api.subscriptions import IMU_MAX_MESSAGE, IMU_RING, Subscriptions
from riftd.core.contracts import FusionState, JsonObject, PoseSnapshot
from riftd.core.sensor import REPORT_DTYPE, SAMPLE_DTYPE, SampleBatch

from .conftest import Inbox, VirtualLoop


class Topics:
    def pose_message(self) -> tuple[object, bytes] | None:
        return None

    def last_frame(self) -> JsonObject | None:
        return None

    def status(self) -> JsonObject:
        return {"state": "connected"}


class Feeder:
    """What the reader thread does: batches of consecutive samples at 1000 Hz, as the DK2 sends them."""

    def __init__(self, subs: Subscriptions) -> None:
        self.subs = subs
        self.count = 0

    def feed(self, n: int) -> None:
        s = np.zeros(n, SAMPLE_DTYPE)
        k = np.arange(self.count, self.count + n)
        s["sample_count"] = k
        s["t_device_s"] = k * 1e-3
        s["accel"] = np.stack([k * 0.5, -k * 0.25, np.full(n, 9.80665)], axis=1)
        s["gyro"][:, 1] = k * 1e-4
        s["mag"][:, 0] = 0.3
        s["temperature_c"] = 30.0 + k * 1e-3
        self.count += n
        self.subs.on_batch(SampleBatch(s, np.zeros(0, REPORT_DTYPE)))


def _setup(loop: VirtualLoop) -> tuple[Subscriptions, Feeder, Inbox]:
    subs = Subscriptions(loop, Topics())
    return subs, Feeder(subs), Inbox(loop)


def _imu(inbox: Inbox) -> list[JsonObject]:
    return [p for _, method, p in inbox.got if method == "imu"]


def _counts(msgs: list[JsonObject]) -> list[int]:
    out: list[int] = []
    for m in msgs:
        sc = m["sample_count"]
        assert isinstance(sc, list)
        out += [int(x) for x in sc]
    return out


def _int(m: JsonObject, key: str) -> int:
    v = m[key]
    assert isinstance(v, int), (key, v)
    return v


def _run(loop: VirtualLoop, feeder: Feeder, seconds: float, per_batch: int = 1) -> None:
    """``seconds`` of samples at 1000 Hz, ``per_batch`` per read, the loop running between reads."""
    for _ in range(round(seconds * 1000 / per_batch)):
        loop.run_until(loop.now + per_batch * 1e-3)
        feeder.feed(per_batch)


def test_every_sample_arrives_once_in_order_batched_at_the_rate(vloop: VirtualLoop) -> None:
    subs, feeder, inbox = _setup(vloop)
    feeder.feed(5)  # before the subscription: not sent
    subs.subscribe(inbox, "imu", 50.0)
    t0 = vloop.now
    _run(vloop, feeder, 2.0, per_batch=2)
    vloop.run_until(vloop.now + 0.05)
    msgs = _imu(inbox)
    assert _counts(msgs) == list(range(5, feeder.count))  # all, in order, none twice
    times = [t for t, method, _ in inbox.got if method == "imu"]
    assert len(msgs) <= 2.0 * 50 + 2  # batched: about 20 samples per notification, not 1000 a second
    assert all(b - a >= 0.02 - 1e-9 for a, b in itertools.pairwise(times))
    assert times[0] >= t0
    seqs = [_int(m, "seq") for m in msgs]
    ns = [_int(m, "n") for m in msgs]
    assert all(n > 0 for n in ns)
    assert seqs == [sum(ns[:i]) for i in range(len(ns))]  # seq counts from the subscription's first
    sub = inbox.subs["imu"]
    assert sub.imu_sent == feeder.count - 5 and sub.missed == 0 and sub.dropped == 0
    first = msgs[0]
    accel, gyro, t = first["accel"], first["gyro"], first["t_device_s"]
    assert isinstance(accel, list) and isinstance(gyro, list) and isinstance(t, list)
    assert accel[0] == [2.5, -1.25, 9.80665] and gyro[0] == [0.0, 5e-4, 0.0] and t[0] == 5e-3
    assert first["mag"] == [[0.3, 0.0, 0.0]] * len(t) and first["missed"] == 0


def test_nothing_new_sends_nothing(vloop: VirtualLoop) -> None:
    subs, feeder, inbox = _setup(vloop)
    subs.subscribe(inbox, "imu", 100.0)
    vloop.run_until(vloop.now + 1.0)
    assert _imu(inbox) == []
    feeder.feed(3)
    vloop.run_until(vloop.now + 1.0)
    assert _counts(_imu(inbox)) == [0, 1, 2]


def test_a_full_socket_holds_one_message_and_counts_what_the_ring_overwrote(vloop: VirtualLoop) -> None:
    subs, feeder, inbox = _setup(vloop)
    subs.subscribe(inbox, "imu", 50.0)
    _run(vloop, feeder, 0.5)
    inbox.full = True
    _run(vloop, feeder, 5.0)  # far longer than the ring holds
    assert len(inbox.pending) == 1 and inbox.subs["imu"].dropped == 0  # one message held, none replaced
    held, _ = inbox.pending["imu"]
    assert held.count(b"\n") == 1 and json.loads(held)["params"]["n"] <= 21  # one tick's samples
    assert subs._imu_held < IMU_RING + 2  # the shared ring is bounded
    inbox.drain()
    _run(vloop, feeder, 0.5)
    vloop.run_until(vloop.now + 0.05)
    msgs = _imu(inbox)
    got = _counts(msgs)
    assert got == sorted(set(got))  # in order, none twice
    sub = inbox.subs["imu"]
    assert sub.missed > 0 and sub.missed == feeder.count - len(got)  # every sample: sent or counted
    assert len(got) > IMU_RING  # after the drain: the whole ring (in messages of IMU_MAX_MESSAGE), then on
    assert msgs[-1]["missed"] == sub.missed
    delivered = 0
    for m in msgs:  # seq: the samples before it, delivered or missed
        assert _int(m, "seq") == delivered + _int(m, "missed")
        delivered += _int(m, "n")
    gap = next(i for i in range(1, len(got)) if got[i] != got[i - 1] + 1)
    assert got[gap] - got[gap - 1] - 1 == sub.missed  # the missed are the ones the ring let go
    assert max(_int(m, "n") for m in msgs) == IMU_MAX_MESSAGE


def test_the_fusion_state_of_the_newest_pose_rides_along(vloop: VirtualLoop) -> None:
    subs, feeder, inbox = _setup(vloop)
    subs.subscribe(inbox, "imu", 50.0)
    feeder.feed(4)
    vloop.run_until(vloop.now + 0.05)
    assert _imu(inbox)[-1]["fusion"] is None  # no pose yet
    fusion = FusionState((0.01, -0.02, 0.003), True, False, True, False)
    subs.on_pose(PoseSnapshot(0.0, 0.004, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 4, "connected", fusion))
    feeder.feed(4)
    vloop.run_until(vloop.now + 0.05)
    assert _imu(inbox)[-1]["fusion"] == {
        "t": 0.004,
        "bias": [0.01, -0.02, 0.003],
        "rest": True,
        "mag_disturbed": False,
        "gyro_saturated": True,
        "accel_clipped": False,
    }


def test_two_subscribers_share_each_message_and_the_ring_empties_without_them(vloop: VirtualLoop) -> None:
    subs, feeder, a = _setup(vloop)
    b = Inbox(vloop)
    subs.subscribe(a, "imu", 50.0)
    subs.subscribe(b, "imu", 50.0)
    _run(vloop, feeder, 0.2)
    vloop.run_until(vloop.now + 0.05)
    assert _counts(_imu(a)) == _counts(_imu(b)) == list(range(feeder.count))
    c = Inbox(vloop)
    subs.subscribe(c, "imu", 50.0)  # a later subscriber: its seq starts at 0 with its first sample
    start = feeder.count
    _run(vloop, feeder, 0.1)
    vloop.run_until(vloop.now + 0.05)
    assert _imu(c)[0]["seq"] == 0 and _counts(_imu(c)) == list(range(start, feeder.count))
    subs.unsubscribe(c, "imu")
    subs.unsubscribe(a, "imu")
    subs.unsubscribe(b, "imu")
    feeder.feed(10)
    assert subs._imu_held == 0 and not subs._imu_chunks  # nothing kept without a subscriber


def test_the_topic_is_listed_with_its_default_rate(vloop: VirtualLoop) -> None:
    from riftd.api.subscriptions import DEFAULT_RATE_HZ, TOPICS

    assert TOPICS["imu"] == "imu" and DEFAULT_RATE_HZ["imu"] == 50.0


def test_a_huge_batch_keeps_only_the_ring_and_goes_out_in_bounded_messages(vloop: VirtualLoop) -> None:
    subs, feeder, inbox = _setup(vloop)
    subs.subscribe(inbox, "imu", 50.0)
    feeder.feed(3)
    feeder.feed(3 * IMU_RING + 7)  # a replay read at full speed: one read, many seconds of samples
    assert subs._imu_held <= 2 * IMU_RING
    vloop.run_until(vloop.now + 0.5)
    msgs = _imu(inbox)
    got = _counts(msgs)
    assert got == list(range(feeder.count - IMU_RING, feeder.count))  # the newest, in order
    assert [_int(m, "n") for m in msgs] == [IMU_MAX_MESSAGE] * (IMU_RING // IMU_MAX_MESSAGE)
    times = [t for t, method, _ in inbox.got if method == "imu"]
    assert all(b - a >= 0.02 - 1e-9 for a, b in itertools.pairwise(times))  # one per tick
    assert inbox.subs["imu"].missed == feeder.count - IMU_RING == _int(msgs[-1], "missed")


def test_values_keep_six_decimals_and_non_finite_ones_go_out_as_null(vloop: VirtualLoop) -> None:
    subs, _, inbox = _setup(vloop)
    subs.subscribe(inbox, "imu", 50.0)
    s = np.zeros(2, SAMPLE_DTYPE)
    s["accel"][0] = [0.123456789, 1234 * 1e-4, -9.80665]
    s["mag"][1] = [np.nan, 0.0, np.inf]  # what a guard would reject still goes out as it was fed
    subs.on_batch(SampleBatch(s, np.zeros(0, REPORT_DTYPE)))
    vloop.run_until(vloop.now + 0.05)
    (m,) = _imu(inbox)
    accel, mag = m["accel"], m["mag"]
    assert isinstance(accel, list) and isinstance(mag, list)
    assert accel[0] == [0.123457, 0.1234, -9.80665] and mag[1] == [None, 0.0, None]
