"""The eleven methods (riftd.api.methods) called directly over a stand-in view: results, parameter
checks and the errors they name. No socket; the asynchronous ones run on a fresh event loop."""

from __future__ import annotations

import asyncio
import json
import math
import stat
from collections.abc import Coroutine
from pathlib import Path

import pytest

from riftd.api import methods as methods_mod
from riftd.api.methods import Methods
from riftd.api.rpc import Limits, RawJson, RpcError, dumps
from riftd.api.shm import PoseShmWriter
from riftd.core.contracts import JsonObject

from .conftest import Inbox, StandInView, VirtualLoop, pose_at


def _methods(view: StandInView, tmp_path: Path, pose_channel: PoseShmWriter | None = None) -> Methods:
    return Methods(
        view,
        VirtualLoop(),
        limits=Limits(max_line_bytes=65536, max_batch=64, max_reply_bytes=1 << 20),
        snapshot_dir=tmp_path / "snaps",
        status_rate_hz=2.5,
        clients=lambda: 3,
        socket_label=lambda: "/run/test.sock",
        wall_clock=lambda: 1700000000.9,
        pose_channel=pose_channel,
    )


def _run(coro: object) -> object:
    assert asyncio.iscoroutine(coro)
    return asyncio.run(coro)


def _refused(call: object) -> RpcError:
    """The RpcError a handler raised, at once or from its coroutine."""
    with pytest.raises(RpcError) as info:
        if asyncio.iscoroutine(call):
            asyncio.run(call)
    return info.value


def _error(m: Methods, method: str, params: JsonObject) -> RpcError:
    handler = m.table()[method]
    with pytest.raises(RpcError) as info:
        out = handler(Inbox(VirtualLoop()), params)
        if isinstance(out, Coroutine):
            asyncio.run(out)
    return info.value


@pytest.fixture
def m(view: StandInView, tmp_path: Path) -> Methods:
    return _methods(view, tmp_path)


def test_the_eleven_methods(m: Methods) -> None:
    assert sorted(m.table()) == [
        "config.get",
        "config.set",
        "frames",
        "pose",
        "recenter",
        "snapshot",
        "stats",
        "status",
        "subscribe",
        "unsubscribe",
        "version",
    ]
    version = m.version(Inbox(VirtualLoop()), {})
    assert version["protocol"] == 1 and isinstance(version["riftd"], str)


def test_status_is_the_views_with_the_servers_part(view: StandInView, tmp_path: Path) -> None:
    view.extra_status = {"render_process": {"state": "running"}, "recording": {"path": "r.pcapng"}}
    st = _methods(view, tmp_path).status()
    assert st["source"] == "stand-in" and st["render_process"] == {"state": "running"}
    assert st["recording"] == {"path": "r.pcapng"}
    assert st["clients"] == 3 and st["socket"] == "/run/test.sock" and st["pose_channel"] is None
    writer = PoseShmWriter(tmp_path / "rt" / "riftd.pose")
    try:
        channel = _methods(view, tmp_path, pose_channel=writer).status()["pose_channel"]
        assert channel == writer.status() and isinstance(channel, dict)
        assert channel["path"] == str(tmp_path / "rt" / "riftd.pose") and channel["layout_version"] == 1
    finally:
        writer.close()


def test_methods_without_params_refuse_any(m: Methods) -> None:
    for method in ("version", "status", "stats", "recenter"):
        err = _error(m, method, {"x": 1})
        assert err.code == -32602 and err.message == "invalid params: this method takes none (got ['x'])"


def test_unknown_params_are_named_with_the_allowed_ones(m: Methods) -> None:
    err = _error(m, "pose", {"at": 1.0, "when": 2})
    assert err.code == -32602 and err.message == "invalid params: unknown ['when'] (allowed: ['at'])"


def test_pose_is_the_newest_serialised_once(m: Methods, view: StandInView) -> None:
    conn = Inbox(VirtualLoop())
    first = m.pose(conn, {})
    assert isinstance(first, RawJson) and json.loads(first.data) == pose_at(1.0)
    again = m.pose(conn, {})
    assert isinstance(again, RawJson) and again.data is first.data  # the same pose: not encoded again
    view.pose_snapshot = pose_at(1.001)
    newer = m.pose(conn, {})
    assert isinstance(newer, RawJson) and json.loads(newer.data)["t"] == 1.001
    assert m.pose_message() == (1.001, dumps(pose_at(1.001))[:-1])


def test_pose_at_a_time(m: Methods) -> None:
    conn = Inbox(VirtualLoop())
    assert m.pose(conn, {"at": 0.75}) == {**pose_at(0.75), "predicted": False}
    assert m.pose(conn, {"at": 1}) == {**pose_at(1.0), "predicted": False}  # an integer is a time too
    assert m.pose(conn, {"at": 1.05}) == {**pose_at(1.05), "predicted": True}


@pytest.mark.parametrize("at", ["soon", True, math.nan, math.inf, 10**400, [1.0]])
def test_pose_at_must_be_a_finite_number(m: Methods, at: object) -> None:
    err = _error(m, "pose", {"at": at})
    assert err.code == -32602 and err.message == "invalid params: at must be a finite number (device seconds)"


def test_pose_outside_the_window_names_it(m: Methods) -> None:
    err = _error(m, "pose", {"at": 30.0})
    assert (
        err.code == -32602 and err.message.startswith("invalid params: ") and "history holds t" in err.message
    )
    assert isinstance(err.data, dict) and set(err.data) == {"oldest_t", "newest_t", "latest_at"}
    assert err.data["oldest_t"] == 0.5 and err.data["newest_t"] == 1.0


def test_no_pose_yet(m: Methods, view: StandInView) -> None:
    view.pose_snapshot = None
    err = _error(m, "pose", {})
    assert err.code == -32000 and err.message == "no pose yet: no samples have arrived (state: connected)"
    err = _error(m, "recenter", {})
    assert err.code == -32000 and err.message == "cannot recenter: no samples have arrived yet"


def test_recenter(m: Methods, view: StandInView) -> None:
    assert m.recenter(Inbox(VirtualLoop()), {}) == {"recentered": True, "t": 1.0}
    assert view.recentered == 1


def test_frames_in_chunks_and_bounded(view: StandInView, tmp_path: Path) -> None:
    view.frames = [{"index": i, "pad": "x" * 100} for i in range(100)]
    m = _methods(view, tmp_path)
    conn = Inbox(VirtualLoop())
    out = _run(m.frames(conn, {"last": 70}))
    assert isinstance(out, RawJson) and [f["index"] for f in json.loads(out.data)] == list(range(30, 100))
    default = _run(m.frames(conn, {}))
    assert isinstance(default, RawJson) and len(json.loads(default.data)) == 10
    none = _run(m.frames(conn, {"last": 0}))
    assert isinstance(none, RawJson) and none.data == b"[]"
    m.limits.max_reply_bytes = 4000
    err = _refused(m.frames(conn, {"last": 100}))
    assert err.code == -32602 and "([server] max_reply_bytes); ask for fewer" in err.message
    assert err.data == {"limit": 4000}


@pytest.mark.parametrize("last", [-1, True, "3", 2.0, None])
def test_frames_last_must_be_a_non_negative_integer(m: Methods, last: object) -> None:
    err = _error(m, "frames", {"last": last})
    assert err.code == -32602 and err.message == "invalid params: last must be a non-negative integer"


def test_config_get(m: Methods) -> None:
    conn = Inbox(VirtualLoop())
    assert m.config_get(conn, {"key": "render.mode"}) == "adaptive"
    whole = m.config_get(conn, {})
    assert isinstance(whole, dict) and whole["render"]["fps"] == 75
    err = _error(m, "config.get", {"key": 3})
    assert err.code == -32602 and err.message == 'invalid params: key must be a string like "render.mode"'
    err = _error(m, "config.get", {"key": "render.nope"})
    assert err.code == -32602 and "render.nope" in err.message and "unknown key" in err.message
    assert err.data == {"key": "render.nope", "reason": "unknown key"}


def test_config_set(m: Methods, view: StandInView, monkeypatch: pytest.MonkeyPatch) -> None:
    conn = Inbox(VirtualLoop())
    out = _run(m.config_set(conn, {"render.mode": "full"}))
    assert out == {"changed": {"render": {"mode": "full"}}, "applies_from_frame": len(view.frames)}
    assert view.config.get("render.mode") == "full"
    err = _refused(m.config_set(conn, {"render.density": 99}))
    assert err.code == -32602 and err.message.startswith("invalid params: render.density: ")
    assert (
        isinstance(err.data, dict) and err.data["key"] == "render.density" and "out of range" in str(err.data)
    )
    err = _refused(m.config_set(conn, {}))
    assert err.code == -32602 and "nothing to set" in err.message
    view.resolve_first_frame = False  # no frame is made: the reply does not wait for one forever
    monkeypatch.setattr(methods_mod, "APPLIES_WAIT_S", 0.0)
    out = _run(m.config_set(conn, {"render.mode": "adaptive"}))
    assert out == {"changed": {"render": {"mode": "adaptive"}}, "applies_from_frame": None}


def test_snapshot_names_a_file_in_its_directory(m: Methods, view: StandInView, tmp_path: Path) -> None:
    conn = Inbox(VirtualLoop())
    out = _run(m.snapshot(conn, {"name": "view.png"}))
    assert out == {"path": str(tmp_path / "snaps" / "view.png"), "frame": 7}
    assert stat.S_IMODE((tmp_path / "snaps").stat().st_mode) == 0o700
    out = _run(m.snapshot(conn, {}))
    assert out == {"path": str(tmp_path / "snaps" / "snapshot_1700000000_000007.png"), "frame": 7}
    for bad in ("../x.png", "a/b.png", ".png", "x.jpg", 5):
        err = _refused(m.snapshot(conn, {"name": bad}))
        assert err.code == -32602 and "not a path" in err.message
        assert err.data == {"snapshot_dir": str(tmp_path / "snaps")}
    assert _error(m, "snapshot", {"path": "/tmp/x.png"}).code == -32602
    assert view.snapshots == [
        tmp_path / "snaps" / "view.png",
        tmp_path / "snaps" / "snapshot_1700000000_000007.png",
    ]


def test_snapshot_directory_must_be_private(view: StandInView, tmp_path: Path) -> None:
    victim = tmp_path / "victim"
    victim.mkdir()
    (tmp_path / "snaps").symlink_to(victim)
    err = _refused(_methods(view, tmp_path).snapshot(Inbox(VirtualLoop()), {}))
    assert (
        err.code == -32000
        and err.message.startswith("cannot write snapshots: ")
        and "symbolic link" in err.message
    )
    assert view.snapshots == []


def test_subscribe_and_unsubscribe(m: Methods) -> None:
    conn = Inbox(VirtualLoop())
    assert m.subscribe(conn, {"topic": "pose"}) == {"topic": "pose", "rate_hz": 60.0, "method": "pose"}
    assert m.subscribe(conn, {"topic": "frames"}) == {"topic": "frames", "rate_hz": 75.0, "method": "frame"}
    assert m.subscribe(conn, {"topic": "status"}) == {"topic": "status", "rate_hz": 2.5, "method": "status"}
    assert m.subscribe(conn, {"topic": "pose", "rate_hz": 1000}) == {
        "topic": "pose",
        "rate_hz": 1000.0,
        "method": "pose",
    }
    assert set(conn.subs) == {"pose", "frames", "status"}
    assert m.unsubscribe(conn, {"topic": "pose"}) == {"topic": "pose", "delivered": 0, "dropped": 0}
    err = _error(m, "unsubscribe", {"topic": "pose"})
    assert err.code == -32602 and err.message == "invalid params: not subscribed to 'pose'"
    err = _error(m, "unsubscribe", {"topic": {}})
    assert err.code == -32602 and err.message == "invalid params: not subscribed to {}"


def test_the_imu_topic_and_its_unsubscribe_counts(m: Methods) -> None:
    conn = Inbox(VirtualLoop())
    assert m.subscribe(conn, {"topic": "imu"}) == {"topic": "imu", "rate_hz": 50.0, "method": "imu"}
    conn.subs["imu"].imu_sent, conn.subs["imu"].missed = 40, 3
    assert m.unsubscribe(conn, {"topic": "imu"}) == {
        "topic": "imu",
        "delivered": 0,
        "dropped": 0,
        "samples": 40,
        "missed": 3,
    }


@pytest.mark.parametrize("topic", ["poses", [], None, 1])
def test_subscribe_topic_must_be_known(m: Methods, topic: object) -> None:
    err = _error(m, "subscribe", {"topic": topic})
    assert (
        err.code == -32602
        and err.message == "invalid params: topic must be one of ['frames', 'imu', 'pose', 'status']"
    )


@pytest.mark.parametrize("rate", [0, -1, 1000.5, 5000, "fast", True, None, math.nan, 10**400])
def test_subscribe_rate_must_be_in_range(m: Methods, rate: object) -> None:
    err = _error(m, "subscribe", {"topic": "pose", "rate_hz": rate})
    assert err.code == -32602 and err.message == "invalid params: rate_hz must be in (0, 1000]"
