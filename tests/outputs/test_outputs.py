"""The output registry and sender: spec parsing with clear refusals, loopback by default, latest-only
sending that never blocks the producer, counted send errors."""

from __future__ import annotations

import os
import socket
import threading

import pytest

from riftd.core.contracts import PoseSnapshot
from riftd.core.errors import UserError
from riftd.outputs import OUTPUTS, open_output, open_outputs, parse_output
from riftd.outputs.base import OutputTarget, PoseSender


def _pose(i: int) -> PoseSnapshot:
    return PoseSnapshot(float(i), i * 1e-3, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), i, "connected")


def test_parse_defaults_to_loopback_and_the_scheme_port() -> None:
    t = parse_output("opentrack:")
    assert (t.scheme, t.host, t.port, t.rate_hz) == ("opentrack", "127.0.0.1", 4242, 60.0)
    t = parse_output("opentrack:192.168.1.20:5555?rate=120")
    assert (t.host, t.port, t.rate_hz) == ("192.168.1.20", 5555, 120.0)
    assert parse_output("osc::9001").host == "127.0.0.1"
    assert parse_output("osc:[::1]:9001").host == "::1"
    assert parse_output("opentrack:4243").port == 4243  # a lone number is the port
    assert parse_output("opentrack").port == 4242  # a bare scheme takes every default
    assert set(OUTPUTS) == {"opentrack", "osc", "vrpn"}


@pytest.mark.parametrize(
    "spec,match",
    [
        (
            "opentrak:127.0.0.1:4242",
            "unknown output; known: opentrack:HOST:PORT, osc:HOST:PORT, vrpn:HOST:PORT",
        ),
        ("opentrak", "unknown output"),
        ("opentrack:127.0.0.1:http", "port must be a number"),
        ("opentrack:127.0.0.1:70000", "port must be 1..65535"),
        ("opentrack:127.0.0.1:4242?rate=0", r"rate must be in \(0, 1000\]"),
        ("opentrack:127.0.0.1:4242?rate=fast", "rate must be a number"),
        ("opentrack:127.0.0.1:4242?hz=60", "unknown parameter hz"),
        ("osc:a:b:c", "expected osc:HOST:PORT"),
    ],
)
def test_bad_specs_are_refused_by_name(spec: str, match: str) -> None:
    with pytest.raises(UserError, match=match):
        parse_output(spec)


def test_an_unresolvable_host_is_a_user_error_and_opened_outputs_are_closed() -> None:
    def senders() -> int:
        return sum(t.name.startswith("riftd-output") and t.is_alive() for t in threading.enumerate())

    before = senders()
    with pytest.raises(UserError, match=r"cannot send to no-such-host\.invalid"):
        open_outputs(["osc:127.0.0.1:9", "osc:no-such-host.invalid:9000"])
    assert senders() == before  # the first output's thread was stopped again


def test_on_pose_never_waits_for_a_stuck_sender() -> None:
    """The encoder blocks (a receiver that never drains, a stalled network): the producer keeps going,
    the sender later sends only the newest pose and counts what was superseded."""
    release = threading.Event()
    encoded: list[int] = []

    def slow_encode(pose: PoseSnapshot) -> bytes:
        release.wait(30)
        encoded.append(pose.sample_count)
        return b"x"

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    sender = PoseSender(OutputTarget("test", "127.0.0.1", rx.getsockname()[1], 1000.0, "test"), slow_encode)
    for i in range(1, 5001):
        sender.on_pose(_pose(i))  # returns although the sender thread is stuck in slow_encode
    assert sender.received == 5000
    release.set()
    sender.close()
    rx.close()
    assert encoded[-1] == 5000  # the newest pose went out last
    assert len(encoded) < 5000 and sender.stats()["superseded"] == 5000 - len(encoded)


def test_send_errors_are_counted_not_raised(caplog: pytest.LogCaptureFixture) -> None:
    def bad_encode(pose: PoseSnapshot) -> bytes:
        raise ValueError("not an orientation")

    sender = PoseSender(OutputTarget("test", "127.0.0.1", 9, 1000.0, "test"), bad_encode)
    [tid] = sender.thread_ids()  # the sender thread, one of this process's (its priority is raised by id)
    assert os.path.exists(f"/proc/self/task/{tid}") or not os.path.exists("/proc/self/task")
    sender.on_pose(_pose(1))
    sender.close()
    assert sender.stats() == {"received": 1, "sent": 0, "superseded": 0, "errors": 1}
    assert "send failed: not an orientation" in caplog.text


def test_open_output_builds_a_sender_for_each_scheme() -> None:
    for scheme in OUTPUTS:
        out = open_output(f"{scheme}:127.0.0.1:9?rate=10")
        assert out.target.rate_hz == 10.0
        out.on_pose(_pose(1))
        out.close()  # sends the unsent pose on close (port 9 discards; no receiver is not an error)
        assert out.stats()["received"] == 1
