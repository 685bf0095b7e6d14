"""riftd ctl, riftd watch --once and riftd.api.client against a served pipeline (fakes behind it)."""

from __future__ import annotations

import io
import json
import time

import pytest

from riftd.api.client import Client, RpcError
from riftd.api.server import Server
from riftd.cli.main import main
from riftd.daemon.pipeline import Pipeline


@pytest.fixture
def served(fakes, config, sock_path):
    p = Pipeline(
        fakes["source"](seconds=60.0, speed=1.0),
        config,
        renderer_factory=fakes["renderer"],
        tracker_factory=lambda c, d: fakes["tracker"](),
        realtime=True,
    )
    p.start()
    srv = Server(p, sock_path)
    srv.start()
    deadline = time.monotonic() + 30
    while p.frames < 2:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    yield p
    srv.stop()
    p.stop()
    p.join(10)


def test_ctl_prints_results_and_errors(served, sock_path, capsys):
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


def test_watch_once_shows_pose_fps_and_rays(served, sock_path, capsys):
    assert main(["watch", "--once", "--socket", str(sock_path)]) == 0
    out = capsys.readouterr().out
    for word in ("samples", "frames", "fps", "yaw", "primary rays", "rays total"):
        assert word in out


def test_watch_prints_plain_lines_when_stdout_is_not_a_terminal(served, sock_path, capsys, monkeypatch):
    from riftd.cli.commands import watch

    polled = []

    def lines(poll):  # what run() hands over when stdout is not a terminal (capsys: a pipe)
        polled.append(watch.plain_line(*poll()))
        return 0

    monkeypatch.setattr(watch, "watch_lines", lines)
    assert main(["watch", "--socket", str(sock_path)]) == 0
    assert len(polled) == 1 and "samples" in polled[0] and "fps" in polled[0] and "yaw" in polled[0]
    assert "\x1b" not in polled[0]


def test_watch_lines_once_per_second_until_riftd_goes_away():
    from riftd.cli.commands import watch

    status = {
        "source": "replay",
        "state": "connected",
        "samples": 5,
        "dropped_samples": 0,
        "malformed_reports": 0,
    }
    stats = {"frames": 3, "fps": 74.5, "rays_total": 1000}
    polls = iter([(status, stats, None), (status, stats, {"t": 1.5, "q": [1, 0, 0, 0]})])

    def poll():
        try:
            return next(polls)
        except StopIteration:
            raise ConnectionError("gone") from None

    slept, out = [], io.StringIO()
    assert watch.watch_lines(poll, out, slept.append) == 1
    lines = out.getvalue().splitlines()
    assert len(lines) == 3 and slept == [1.0, 1.0] and lines[-1] == "riftd went away"
    assert "no pose yet" in lines[0] and "t 1.500 s yaw +0.00" in lines[1] and "74.5 fps" in lines[1]


def test_client_call_and_subscribe(served, sock_path):
    with Client(sock_path) as c:
        assert c.call("version")["protocol"] == 1
        assert c.call("frames", last=1)[0]["index"] >= 0
        with pytest.raises(RpcError) as e:
            c.call("nope")
        assert e.value.code == -32601
        it = c.subscribe("frames", rate_hz=50)
        a, b = next(it), next(it)
        assert b["index"] > a["index"]
        assert (
            c.call("unsubscribe", topic="frames")["delivered"] >= 2
        )  # replies still found amid notifications
