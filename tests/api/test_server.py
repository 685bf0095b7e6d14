"""The socket API against a pipeline fed by fakes, through a plain JSON-RPC socket client. The pipeline
runs in real time (a replay at speed 1), so these tests are marked realtime: they wait for events or
for conditions (hang-guarded), and assert on counts and orderings."""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import os
import random
import socket
import stat
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from riftd.api import admission
from riftd.api.rpc import Limits
from riftd.api.server import Server, Settings
from riftd.api.unix_socket import ServerError
from riftd.cli.replies import Reply
from riftd.core import contracts
from riftd.core.errors import ConfigError
from riftd.daemon.config import Config
from riftd.daemon.pipeline import Pipeline
from riftd.tracking import Tracker
from tests.support.daemon import FakeRenderer, FakeSource, FakeTracker, RawClient
from tests.support.wallclock import WaitUntil

from .conftest import StandInView

HANG_GUARD_S = 30.0
MakeClient = Callable[[Path], RawClient]


def _pipeline(config: Config, tracker: Callable[[], contracts.Tracker] = FakeTracker) -> Pipeline:
    return Pipeline(
        FakeSource(seconds=120.0, speed=1.0),
        config,
        renderer_factory=FakeRenderer,
        tracker_factory=lambda c, d: tracker(),
        realtime=True,
    )


@pytest.fixture
def served(
    wait_until: WaitUntil, config: Config, sock_path: Path, tmp_path: Path
) -> Iterator[tuple[Pipeline, Server]]:
    p = _pipeline(config)
    p.start()
    srv = Server(p, sock_path, snapshot_dir=tmp_path / "snaps")
    srv.start()
    wait_until(lambda: p.frames >= 2, "first frames")
    yield p, srv
    srv.stop()
    p.stop()
    p.join(10)


@pytest.mark.realtime
def test_every_method_answers(
    wait_until: WaitUntil,
    served: tuple[Pipeline, Server],
    raw_client: MakeClient,
    sock_path: Path,
    tmp_path: Path,
) -> None:
    c = raw_client(sock_path)
    v = c.call("version")
    assert v["protocol"] == 1 and isinstance(v["riftd"], str)
    st = c.call("status")
    assert st["source"] == "replay" and st["state"] == "connected" and st["samples"] > 0
    assert {"device", "uptime_s", "dropped_samples", "malformed_reports", "frames"} <= set(st)
    pose = c.call("pose")
    assert len(pose["q"]) == 4 and len(pose["angular_velocity"]) == 3 and pose["predicted"] is False
    past = c.call("pose", {"at": pose["t"] - 0.05})
    future = c.call("pose", {"at": pose["t"] + 0.05})
    assert past["predicted"] is False
    # The replay runs in real time: 'at' is predicted exactly when it is newer than the newest sample at
    # the call. If it was not predicted, the stream must have moved past it (no wall-clock assumption).
    assert future["predicted"] is True or c.call("pose")["t"] >= pose["t"] + 0.05
    stats = c.call("stats")
    assert stats["frames"] >= 2 and stats["rays_total"] > 0
    lf = stats["last_frame"]
    for k in (
        "index",
        "t",
        "mode",
        "chroma",
        "rays",
        "pixels_reconstructed",
        "gpu_ms",
        "wall_ms",
        "prediction_s",
    ):
        assert k in lf
    assert {"primary", "primary_by_eye", "primary_by_tier", "shadow", "reflection"} <= set(lf["rays"])
    frames = c.call("frames", {"last": 2})
    assert len(frames) == 2 and frames[1]["index"] > frames[0]["index"]
    assert c.call("config.get", {"key": "render.mode"}) == "adaptive"
    assert c.call("config.get")["render"]["fps"] == 75
    res = c.call("config.set", {"render.mode": "full"})
    assert res["changed"] == {"render": {"mode": "full"}}
    wait_until(lambda: c.call("stats")["last_frame"]["mode"] == "full", "mode change in frames")
    # applies_from_frame: the index of the first frame made with the new settings (the fake renderer
    # is quick, so it is known within the server's wait), and the frame before it used the old mode.
    first = res["applies_from_frame"]
    assert isinstance(first, int)
    by_index = {f["index"]: f for f in c.call("frames", {"last": 1024})}
    assert by_index[first]["mode"] == "full"
    if first - 1 in by_index:
        assert by_index[first - 1]["mode"] == "adaptive"
    bad = c.request("config.set", {"render.density": 99})
    assert bad["error"]["code"] == -32602 and "out of range" in bad["error"]["message"]
    assert bad["error"]["data"]["key"] == "render.density"
    bad = c.request("config.set", {"server.socket": "/x"})
    assert bad["error"]["code"] == -32602
    assert c.call("recenter")["recentered"] is True
    q = c.call("pose")["q"]
    assert abs(q[0]) > 0.999  # yaw zeroed
    snap = c.call("snapshot")
    assert os.path.exists(snap["path"]) and snap["path"].startswith(str(tmp_path))
    sub = c.call("subscribe", {"topic": "pose", "rate_hz": 200})
    assert sub["method"] == "pose"
    msg = c.read_msg()
    assert msg["method"] == "pose" and "id" not in msg and len(msg["params"]["q"]) == 4
    c.call("subscribe", {"topic": "frames"})
    c.call("subscribe", {"topic": "status", "rate_hz": 50})
    seen: set[object] = set()
    while not {"pose", "frame", "status"} <= seen:  # each read is bounded by the client's timeout
        seen.add(c.read_msg().get("method"))
    un = c.call("unsubscribe", {"topic": "pose"})
    assert un["delivered"] >= 1
    assert c.request("unsubscribe", {"topic": "pose"})["error"]["code"] == -32602
    assert c.request("nope")["error"]["code"] == -32601
    assert c.request("pose", {"at": "soon"})["error"]["code"] == -32602
    assert c.request("frames", {"last": -1})["error"]["code"] == -32602
    assert c.request("subscribe", {"topic": "pose", "rate_hz": 5000})["error"]["code"] == -32602


@pytest.mark.realtime
def test_bad_input_leaves_the_service_answering(
    wait_until: WaitUntil, served: tuple[Pipeline, Server], raw_client: MakeClient, sock_path: Path
) -> None:
    p, srv = served
    probe = raw_client(sock_path)
    before = probe.call("status")["samples"]

    # malformed JSON: -32700, same connection keeps working
    c = raw_client(sock_path)
    c.send_raw(b"{this is not json\n")
    assert c.read_msg()["error"]["code"] == -32700
    c.send_raw(b"\xff\xfe\x00garbage\n")
    assert c.read_msg()["error"]["code"] == -32700
    c.send_raw(b'[1, "x"]\n')
    assert all(r["error"]["code"] == -32600 for r in c.read_msg())
    c.send_raw(b'{"jsonrpc": "2.0", "id": 7}\n')
    assert c.read_msg()["error"]["code"] == -32600
    assert c.call("version")["protocol"] == 1

    # a request split over several writes is answered once complete (each piece on its own read:
    # tests/api/test_connection.py)
    c.send_raw(b'{"jsonrpc": "2.0", "id": 99, ')
    c.send_raw(b'"method": "version"}')
    c.send_raw(b"\n")
    assert c.read_msg()["id"] == 99

    # random bytes from several clients
    rng = random.Random(5)
    for _ in range(5):
        r = raw_client(sock_path)
        r.send_raw(bytes(rng.randrange(256) for _ in range(4096)) + b"\n")
        r.close()

    # oversized line: an error, then the server hangs up
    big = raw_client(sock_path)
    try:
        big.send_raw(b"[" + b"1," * 40_000)  # 80 KiB, no newline
        big.send_raw(b"1" * 100_000)
    except (BrokenPipeError, ConnectionResetError):
        pass  # the server may already have hung up: that is the point
    msg = big.read_msg()
    assert msg["error"]["code"] == -32003
    with pytest.raises(ConnectionError):
        big.read_msg()

    # 100 connect/disconnect cycles, half of them mid-request
    for i in range(100):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(str(sock_path))
        if i % 2:
            s.sendall(b'{"jsonrpc": "2.0", "id": 1, "method": "sta')
        s.close()

    wait_until(lambda: len(srv.connections) <= 3, "closed connections to be dropped")
    assert probe.call("version")["protocol"] == 1
    wait_until(lambda: probe.call("status")["samples"] > before, "samples to keep flowing")
    assert p.continuity()["lost_in_pipeline"] == 0 and p.error is None


@pytest.mark.realtime
def test_a_client_that_never_reads_cannot_grow_memory(
    wait_until: WaitUntil, served: tuple[Pipeline, Server], raw_client: MakeClient, sock_path: Path
) -> None:
    p, srv = served
    lazy = raw_client(sock_path)
    for topic in ("pose", "frames", "status"):
        lazy.call("subscribe", {"topic": topic, "rate_hz": 1000})
    lazy.sock.setblocking(False)
    flood = b"".join(
        json.dumps({"jsonrpc": "2.0", "id": i, "method": "stats"}).encode() + b"\n" for i in range(2000)
    )
    sent = 0
    try:
        while sent < len(flood):
            sent += lazy.sock.send(flood[sent:])
    except BlockingIOError:
        pass  # the server stopped reading us: that is the backpressure
    wait_until(lambda: any(c.paused for c in list(srv.connections)), "server to pause the lazy client")
    conn = next(c for c in list(srv.connections) if c.paused)
    frames_then = p.frames
    wait_until(lambda: conn.subs["pose"].dropped > 10, "latest-only replacement of pose messages")
    # bounded: at most one pending message per topic, and the socket buffer stays at its limit
    assert len(conn.pending) <= 3
    assert conn.transport is not None and conn.transport.get_write_buffer_size() < 2 * 1024 * 1024
    other = raw_client(sock_path)
    assert other.call("version")["protocol"] == 1
    wait_until(lambda: p.frames > frames_then + 3, "frames to keep coming")
    assert p.continuity()["lost_in_pipeline"] == 0


@pytest.mark.realtime
def test_many_clients_at_once(
    served: tuple[Pipeline, Server], raw_client: MakeClient, sock_path: Path
) -> None:
    clients = [raw_client(sock_path) for _ in range(40)]
    q_lengths: list[int | None] = [None] * len(clients)

    def ask(i: int) -> None:
        q_lengths[i] = len(clients[i].call("pose")["q"])

    threads = [threading.Thread(target=ask, args=(i,)) for i in range(len(clients))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(HANG_GUARD_S)
    assert q_lengths == [4] * len(clients)


@pytest.mark.realtime
def test_socket_file_and_directory_modes(served: tuple[Pipeline, Server], sock_path: Path) -> None:
    assert stat.S_IMODE(os.stat(sock_path).st_mode) == 0o600
    assert stat.S_IMODE(os.stat(sock_path.parent).st_mode) == 0o700
    assert stat.S_ISSOCK(os.stat(sock_path).st_mode)


@pytest.mark.realtime
def test_other_uids_are_refused(
    served: tuple[Pipeline, Server], raw_client: MakeClient, sock_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(admission, "peer_credentials", lambda sock: (4242, os.getuid() + 1, 100))
    c = raw_client(sock_path)
    msg = c.read_msg()
    assert msg["error"]["code"] == -32001
    with pytest.raises(ConnectionError):
        c.read_msg()
    monkeypatch.undo()
    assert raw_client(sock_path).call("version")["protocol"] == 1


def test_second_instance_refused_and_stale_socket_replaced(config: Config, sock_path: Path) -> None:
    sock_path.parent.mkdir(mode=0o700)
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(sock_path))
    stale.close()  # the file stays: a crashed daemon's leftover
    p = Pipeline(FakeSource(seconds=1.0), config, tracker_factory=lambda c, d: FakeTracker())
    srv = Server(p, sock_path)
    srv.start()
    try:
        with pytest.raises(ServerError, match="another riftd"):
            Server(p, sock_path).start()
        assert sock_path.exists()
    finally:
        srv.stop()
    assert not sock_path.exists() and not sock_path.with_name("riftd.sock.lock").exists()
    sock_path.write_text("not a socket")
    with pytest.raises(ServerError, match="not a socket"):
        Server(p, sock_path).start()


@pytest.mark.realtime
def test_pipelined_requests_are_all_answered_in_order(
    served: tuple[Pipeline, Server], raw_client: MakeClient, sock_path: Path
) -> None:
    c = raw_client(sock_path)
    n = 500
    c.send_raw(
        b"".join(
            json.dumps({"jsonrpc": "2.0", "id": i, "method": "version"}).encode() + b"\n" for i in range(n)
        )
    )
    assert [c.read_msg()["id"] for _ in range(n)] == list(range(n))
    # and a client that sends its last request without a newline, then closes its side, gets it answered
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(HANG_GUARD_S)
    s.connect(str(sock_path))
    s.sendall(b'{"jsonrpc":"2.0","id":1,"method":"version"}\n{"jsonrpc":"2.0","id":2,"method":"version"}')
    s.shutdown(socket.SHUT_WR)
    data = b""
    while chunk := s.recv(4096):
        data += chunk
    s.close()
    assert [json.loads(x)["id"] for x in data.splitlines()] == [1, 2]


@pytest.mark.realtime
def test_pose_outside_the_window_is_invalid_params_naming_it(
    wait_until: WaitUntil, config: Config, sock_path: Path, tmp_path: Path, raw_client: MakeClient
) -> None:
    p = _pipeline(config, tracker=lambda: Tracker("6d", history_s=0.5))

    def a_second_fused() -> bool:
        pose = p.pose_snapshot
        return pose is not None and Reply.of(pose, "pose").number("t") > 1.0

    p.start()
    srv = Server(p, sock_path, snapshot_dir=tmp_path / "snaps")
    srv.start()
    try:
        wait_until(a_second_fused, "a second of samples")
        c = raw_client(sock_path)
        t = c.call("pose")["t"]
        assert c.call("pose", {"at": t - 0.1})["predicted"] is False  # inside the window: answered
        for at in (t - 30.0, t + 5.0):
            err = c.request("pose", {"at": at})["error"]
            assert err["code"] == -32602 and "history holds t" in err["message"]
            w = err["data"]
            assert w["oldest_t"] < w["newest_t"] < w["latest_at"] and w["newest_t"] >= t
    finally:
        srv.stop()
        p.stop()
        p.join(10)


class _OddView(StandInView):
    """A view whose config holds what no validated config does: a word where a count belongs."""

    def config_get(self, key: str | None = None) -> object:
        return "many" if key == "server.max_clients" else super().config_get(key)


def test_settings_come_from_the_view_with_the_arguments_in_their_place(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    view = StandInView()
    st = Settings.from_view(view)
    assert (st.max_clients, st.status_rate_hz, st.connect_rate_hz, st.insecure_socket_dir) == (
        64,
        1.0,
        200.0,
        False,
    )
    assert st.limits == Limits(max_line_bytes=65536, max_batch=64, max_reply_bytes=1 << 20)
    assert st.snapshot_dir == tmp_path / "state" / "riftd" / "snapshots"
    given = Settings.from_view(
        view,
        max_clients=3,
        max_line_bytes=100,
        status_rate_hz=7.0,
        snapshot_dir=tmp_path,
        insecure_socket_dir=True,
    )
    assert (given.max_clients, given.limits.max_line_bytes, given.status_rate_hz) == (3, 100, 7.0)
    assert given.snapshot_dir == tmp_path and given.insecure_socket_dir is True
    with pytest.raises(
        ConfigError, match=r"server\.max_clients: the server needs an integer here, got 'many'"
    ):
        Settings.from_view(_OddView())


class _StuckSnapshotView(StandInView):
    """A view whose snapshot never comes (a frame thread busy for as long as the test runs)."""

    def __init__(self) -> None:
        super().__init__()
        self.asked = threading.Event()

    def request_snapshot(self, path: Path) -> concurrent.futures.Future[str]:
        self.asked.set()
        return concurrent.futures.Future()


def test_stop_ends_the_tasks_still_running_so_none_is_destroyed_pending(
    sock_path: Path, tmp_path: Path
) -> None:
    """A request still waiting (a snapshot) when the daemon stops: its task is cancelled and awaited
    before the loop closes, never left for asyncio to destroy ("Task was destroyed but it is pending!")."""
    from .conftest import LineClient

    view = _StuckSnapshotView()
    srv = Server(view, sock_path, snapshot_dir=tmp_path / "snaps")
    srv.start()
    c = LineClient(sock_path)
    try:
        c.send(b'{"jsonrpc":"2.0","id":1,"method":"snapshot"}\n')
        assert view.asked.wait(HANG_GUARD_S), "the snapshot request never reached the view"
    finally:
        srv.stop()
        c.close()
    assert srv.loop.is_closed()
    assert [t for t in asyncio.all_tasks(srv.loop) if not t.done()] == []
