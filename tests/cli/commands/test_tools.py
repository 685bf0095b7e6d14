"""riftd ctl, riftd watch --once and riftd.api.client against a served pipeline (fakes behind it)."""

from __future__ import annotations

import io
import json
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from riftd.api.client import Client, RpcError
from riftd.api.server import Server
from riftd.cli.commands import watch
from riftd.cli.main import main
from riftd.cli.replies import Reply, ReplyError
from riftd.core.contracts import FrameRecord
from riftd.daemon.config import Config
from riftd.daemon.pipeline import Pipeline
from tests.support.daemon import FakeRenderer, FakeSource, FakeTracker

FIRST_FRAMES_GUARD_S = 30.0  # a pipeline that has not made its first frames this long after start has hung


class _Frames:
    """Sets ``ready`` once the pipeline has recorded ``n`` frames (an observer, on the frame thread)."""

    def __init__(self, n: int) -> None:
        self.n, self.seen = n, 0
        self.ready = threading.Event()

    def on_frame(self, record: FrameRecord) -> None:
        self.seen += 1
        if self.seen >= self.n:
            self.ready.set()


@pytest.fixture
def served(config: Config, sock_path: Path) -> Iterator[Pipeline]:
    frames = _Frames(2)
    p = Pipeline(
        FakeSource(seconds=60.0, speed=1.0),
        config,
        renderer_factory=FakeRenderer,
        tracker_factory=lambda c, d: FakeTracker(),
        realtime=True,
        observers=[frames],
    )
    p.start()
    srv = Server(p, sock_path)
    srv.start()
    assert frames.ready.wait(FIRST_FRAMES_GUARD_S), "no frames"
    yield p
    srv.stop()
    p.stop()
    p.join(10)


@pytest.mark.realtime
def test_ctl_prints_results_and_errors(
    served: Pipeline, sock_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["ctl", "status", "--socket", str(sock_path)]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["source"] == "replay" and st["samples"] > 0
    assert main(["ctl", "frames", '{"last": 2}', "--socket", str(sock_path)]) == 0
    assert len(json.loads(capsys.readouterr().out)) == 2
    assert main(["ctl", "config.set", '{"render.chroma": "blue"}', "--socket", str(sock_path)]) == 1
    err = capsys.readouterr().err
    assert "-32602" in err and "render.chroma" in err
    assert (
        main(
            [
                "ctl",
                "subscribe",
                '{"topic": "pose", "rate_hz": 100}',
                "--count",
                "3",
                "--socket",
                str(sock_path),
            ]
        )
        == 0
    )
    lines = capsys.readouterr().out.strip().splitlines()
    assert [json.loads(x)["method"] for x in lines[-3:]] == ["pose"] * 3
    assert main(["ctl", "status", "--socket", str(sock_path) + ".nope"]) == 2
    assert "cannot connect" in capsys.readouterr().err


@pytest.mark.realtime
def test_watch_once_shows_pose_fps_and_rays(
    served: Pipeline, sock_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["watch", "--once", "--socket", str(sock_path)]) == 0
    out = capsys.readouterr().out
    for word in ("samples", "frames", "fps", "yaw", "primary rays", "rays total"):
        assert word in out


@pytest.mark.realtime
def test_watch_prints_plain_lines_when_stdout_is_not_a_terminal(
    served: Pipeline, sock_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    polled = []

    def lines(poll: Callable[[], watch.Reading]) -> int:  # what run() hands over when stdout is a pipe
        polled.append(watch.plain_line(poll()))
        return 0

    monkeypatch.setattr(watch, "watch_lines", lines)
    assert main(["watch", "--socket", str(sock_path)]) == 0
    assert len(polled) == 1 and "samples" in polled[0] and "fps" in polled[0] and "yaw" in polled[0]
    assert "\x1b" not in polled[0]


def test_watch_lines_once_per_second_until_riftd_goes_away() -> None:
    status = {
        "source": "replay",
        "state": "connected",
        "samples": 5,
        "dropped_samples": 0,
        "malformed_reports": 0,
    }
    stats = {"frames": 3, "fps": 74.5, "target_fps": 75, "rays_total": 1000}
    pose = {"t": 1.5, "q": [1, 0, 0, 0], "angular_velocity": [0, 0, 0]}
    polls = iter([watch.Reading.parse(status, stats, None), watch.Reading.parse(status, stats, pose)])

    def poll() -> watch.Reading:
        try:
            return next(polls)
        except StopIteration:
            raise ConnectionError("gone") from None

    slept: list[float] = []
    out = io.StringIO()
    assert watch.watch_lines(poll, out, slept.append) == 1
    lines = out.getvalue().splitlines()
    assert len(lines) == 3 and slept == [1.0, 1.0] and lines[-1] == "riftd went away"
    assert "no pose yet" in lines[0] and "t 1.500 s yaw +0.00" in lines[1] and "74.5 fps" in lines[1]


def test_a_malformed_reply_is_one_line_naming_the_field() -> None:
    status = {"source": "replay", "state": "connected", "samples": "many", "dropped_samples": 0}
    with pytest.raises(ReplyError, match="riftd's status reply: 'samples' is not an integer: 'many'"):
        watch.Reading.parse(status, {}, None)
    good = {
        "source": "replay",
        "state": "connected",
        "samples": 1,
        "dropped_samples": 0,
        "malformed_reports": 0,
    }
    with pytest.raises(ReplyError, match="riftd's stats reply has no 'frames'"):
        watch.Reading.parse(good, {}, None)
    with pytest.raises(ReplyError, match="riftd's pose reply: 'q' is not a list of 4 numbers"):
        watch.Reading.parse(
            good, {"frames": 0, "fps": 0, "target_fps": 75, "rays_total": 0}, {"t": 0, "q": [1]}
        )


@pytest.mark.realtime
def test_client_call_and_subscribe(served: Pipeline, sock_path: Path) -> None:
    with Client(sock_path) as c:
        assert c.call("version")["protocol"] == 1
        assert c.call("frames", last=1)[0]["index"] >= 0
        with pytest.raises(RpcError) as e:
            c.call("nope")
        assert e.value.code == -32601
        it = c.subscribe("frames", rate_hz=50)
        a, b = next(it), next(it)
        assert Reply.of(b, "frames").integer("index") > Reply.of(a, "frames").integer("index")
        assert (
            c.call("unsubscribe", topic="frames")["delivered"] >= 2
        )  # replies still found amid notifications
