"""The socket's eleven methods (docs/api.md, "Methods"), with their parameter checks, over the
pipeline's :class:`riftd.core.contracts.PipelineView`.

Each handler takes (the caller's connection, the params object) and returns a JSON value, a
:class:`riftd.api.rpc.RawJson`, or a coroutine giving one (the methods that wait: ``frames``,
``config.set``, ``snapshot``); a refusal is an :class:`riftd.api.rpc.RpcError`.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import enum
import math
import os
import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import Literal

from riftd import PROTOCOL_VERSION, __version__
from riftd.api.rpc import INVALID_PARAMS, SERVER_ERROR, Handler, Limits, RawJson, RpcError, dumps
from riftd.api.shm import PoseShmWriter
from riftd.api.subscriptions import DEFAULT_RATE_HZ, MAX_RATE_HZ, TOPICS, Scheduler, Subscriber, Subscriptions
from riftd.core import paths
from riftd.core.contracts import JsonObject, PipelineView
from riftd.core.errors import ConfigError
from riftd.tracking.history import PoseOutOfWindow

__all__ = [
    "APPLIES_WAIT_S",
    "CONFIG_SET_TIMEOUT_S",
    "FRAMES_PER_CHUNK",
    "SNAPSHOT_NAME",
    "Methods",
    "default_snapshot_dir",
]

FRAMES_PER_CHUNK = 32  # frame records serialised per loop turn (each turn well under a millisecond)
CONFIG_SET_TIMEOUT_S = 10.0  # a config.set that loads a scene runs off the loop, for at most this long
#: How long config.set waits for the first frame made with its settings before answering null.
APPLIES_WAIT_S = 2.0
SNAPSHOT_TIMEOUT_S = 30.0  # how long a snapshot waits for the frame thread to write it
SNAPSHOT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}\.png")


def default_snapshot_dir(configured: str) -> Path:
    """``[render] snapshot_dir``, or ``$XDG_STATE_HOME/riftd/snapshots`` when it is empty."""
    if configured:
        return Path(configured).expanduser()
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "riftd" / "snapshots"


class Methods:
    """The handlers, and the content of the notifications (the subscriptions' TopicSource).

    ``clients`` and ``socket_label`` fill ``status``'s ``"clients"`` and ``"socket"``; ``pose_channel``
    its ``"pose_channel"`` (None: no shared-memory channel is served).
    """

    def __init__(
        self,
        view: PipelineView,
        scheduler: Scheduler,
        *,
        limits: Limits,
        snapshot_dir: Path,
        status_rate_hz: float,
        clients: Callable[[], int],
        socket_label: Callable[[], str],
        pose_channel: PoseShmWriter | None = None,
        wall_clock: Callable[[], float] = time.time,
    ):
        self.view = view
        self.limits = limits
        self.snapshot_dir = snapshot_dir
        self.status_rate_hz = status_rate_hz
        self.clients = clients
        self.socket_label = socket_label
        self.pose_channel = pose_channel
        self.wall_clock = wall_clock  # names snapshots taken without a name
        self.subscriptions = Subscriptions(scheduler, self)
        self._pose_cache: tuple[JsonObject, bytes] | None = None

    def table(self) -> dict[str, Handler[Subscriber]]:
        """Method name -> handler."""
        return {
            "version": self.version,
            "status": self.m_status,
            "pose": self.pose,
            "stats": self.stats,
            "frames": self.frames,
            "config.get": self.config_get,
            "config.set": self.config_set,
            "recenter": self.recenter,
            "snapshot": self.snapshot,
            "subscribe": self.subscribe,
            "unsubscribe": self.unsubscribe,
        }

    # what the notifications show -------------------------------------------------
    def status(self) -> JsonObject:
        """The pipeline's status with the server's own part: clients, socket, pose channel."""
        st = self.view.status()
        st["clients"] = self.clients()
        st["socket"] = self.socket_label()
        st["pose_channel"] = None if self.pose_channel is None else self.pose_channel.status()
        return st

    def pose_json(self, pose: JsonObject) -> bytes:
        """The newest pose serialised once, for every ``pose`` reply and notification made from it
        (the pipeline publishes a new object per update, so identity says when it changed)."""
        cached = self._pose_cache
        if cached is None or cached[0] is not pose:
            cached = self._pose_cache = (pose, dumps(pose)[:-1])
        return cached[1]

    def pose_message(self) -> tuple[object, bytes] | None:
        pose = self.view.pose_snapshot
        if pose is None:
            return None
        return pose.get("t"), self.pose_json(pose)

    def last_frame(self) -> JsonObject | None:
        return self.view.last_frame()

    # the methods -----------------------------------------------------------------
    def version(self, conn: Subscriber, params: JsonObject) -> JsonObject:
        _no_params(params)
        return {"riftd": __version__, "protocol": PROTOCOL_VERSION}

    def m_status(self, conn: Subscriber, params: JsonObject) -> JsonObject:
        _no_params(params)
        return self.status()

    def pose(self, conn: Subscriber, params: JsonObject) -> JsonObject | RawJson:
        _only(params, {"at"})
        at = _finite(params.get("at"))
        if at is _INVALID:
            raise RpcError(INVALID_PARAMS, "invalid params: at must be a finite number (device seconds)")
        try:
            pose = self.view.pose(at)
        except PoseOutOfWindow as exc:  # the message and data name the window held
            raise RpcError(INVALID_PARAMS, f"invalid params: {exc}", exc.window()) from None
        except ValueError as exc:
            raise RpcError(INVALID_PARAMS, f"invalid params: {exc}") from None
        if pose is None:
            raise RpcError(SERVER_ERROR, f"no pose yet: no samples have arrived (state: {self.view.state()})")
        if at is None:
            return RawJson(self.pose_json(pose))
        return pose

    def stats(self, conn: Subscriber, params: JsonObject) -> JsonObject:
        _no_params(params)
        return self.view.stats()

    async def frames(self, conn: Subscriber, params: JsonObject) -> RawJson:
        """Serialised FRAMES_PER_CHUNK records per loop turn, so a large ``last`` never holds the
        loop; the reply is bounded by [server] max_reply_bytes."""
        _only(params, {"last"})
        n = params.get("last", 10)
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise RpcError(INVALID_PARAMS, "invalid params: last must be a non-negative integer")
        frames = self.view.recent_frames(min(n, 1 << 20))
        limit = self.limits.max_reply_bytes
        parts: list[bytes] = []
        size, budget = 2, limit - 64  # 64: room for the envelope
        for i in range(0, len(frames), FRAMES_PER_CHUNK):
            if i:
                await asyncio.sleep(0)
            chunk = dumps(frames[i : i + FRAMES_PER_CHUNK])[1:-2]  # the elements, without [ ] and newline
            size += len(chunk) + 1
            if size > budget:
                raise RpcError(
                    INVALID_PARAMS,
                    f"invalid params: {len(frames)} frames would take over {budget} bytes "
                    f"([server] max_reply_bytes); ask for fewer (about {max(1, i)} fit)",
                    {"limit": limit},
                )
            parts.append(chunk)
        return RawJson(b"[" + b",".join(parts) + b"]")

    def config_get(self, conn: Subscriber, params: JsonObject) -> object:
        _only(params, {"key"})
        key = params.get("key")
        if key is not None and not isinstance(key, str):
            raise RpcError(INVALID_PARAMS, 'invalid params: key must be a string like "render.mode"')
        try:
            return self.view.config_get(key)
        except ConfigError as exc:
            raise RpcError(
                INVALID_PARAMS, f"invalid params: {exc}", {"key": exc.key, "reason": exc.reason}
            ) from None

    async def config_set(self, conn: Subscriber, params: JsonObject) -> JsonObject:
        """Runs on a worker thread: a change of scene reads and parses a file, which must not hold
        the loop (the pipeline checks the file before it opens it)."""
        if not params:
            raise RpcError(INVALID_PARAMS, 'invalid params: nothing to set (e.g. {"render.mode": "full"})')
        work = asyncio.get_running_loop().run_in_executor(None, self.view.change_config, params)
        try:
            change = await asyncio.wait_for(work, CONFIG_SET_TIMEOUT_S)
        except TimeoutError:
            raise RpcError(
                SERVER_ERROR, f"config.set took over {CONFIG_SET_TIMEOUT_S:g} s; not applied"
            ) from None
        except ConfigError as exc:
            raise RpcError(
                INVALID_PARAMS,
                f"invalid params: {exc.key}: {exc.reason}",
                {"key": exc.key, "reason": exc.reason},
            ) from None
        # The index of the first frame made with the new settings, once that frame exists. Bounded: a
        # paused or starved renderer answers null (the frame records carry the mode they used).
        # shield: a timeout must not cancel the pipeline's future, which the frame thread resolves.
        first: int | None
        try:
            first = await asyncio.wait_for(
                asyncio.shield(asyncio.wrap_future(change.first_frame)), APPLIES_WAIT_S
            )
        except TimeoutError:
            first = None
        return {"changed": change.changes, "applies_from_frame": first}

    def recenter(self, conn: Subscriber, params: JsonObject) -> JsonObject:
        _no_params(params)
        if self.view.pose_snapshot is None:
            raise RpcError(SERVER_ERROR, "cannot recenter: no samples have arrived yet")
        self.view.recenter()
        pose = self.view.pose_snapshot
        return {"recentered": True, "t": None if pose is None else pose.get("t")}

    async def snapshot(self, conn: Subscriber, params: JsonObject) -> JsonObject:
        """Snapshots go to one directory, fixed at start; a client names a file in it, never a path."""
        _only(params, {"name"})
        frame = self.view.last_frame()
        index = frame.get("index", 0) if frame else 0
        if not isinstance(index, int):
            index = 0
        name = params.get("name")
        if name is not None and (not isinstance(name, str) or not SNAPSHOT_NAME.fullmatch(name)):
            raise RpcError(
                INVALID_PARAMS,
                "invalid params: name must be a file name ending in .png (letters, digits, . _ -), "
                "not a path: snapshots are written to the snapshot directory set at start "
                "([render] snapshot_dir)",
                {"snapshot_dir": str(self.snapshot_dir)},
            )
        try:
            paths.private_dir(self.snapshot_dir)
        except paths.UnsafePathError as exc:
            raise RpcError(SERVER_ERROR, f"cannot write snapshots: {exc}") from None
        target = self.snapshot_dir / (name or f"snapshot_{int(self.wall_clock())}_{index:06d}.png")
        fut = self.view.request_snapshot(target)
        try:
            written = await asyncio.wait_for(asyncio.wrap_future(fut), SNAPSHOT_TIMEOUT_S)
        except concurrent.futures.CancelledError:
            raise RpcError(SERVER_ERROR, "snapshot cancelled") from None
        except TimeoutError:
            raise RpcError(SERVER_ERROR, "snapshot timed out (frame thread busy)") from None
        return {"path": written, "frame": index}

    def subscribe(self, conn: Subscriber, params: JsonObject) -> JsonObject:
        _only(params, {"topic", "rate_hz"})
        topic = params.get("topic")
        if not isinstance(topic, str) or topic not in TOPICS:
            raise RpcError(INVALID_PARAMS, f"invalid params: topic must be one of {sorted(TOPICS)}")
        default = DEFAULT_RATE_HZ[topic] if topic != "status" else self.status_rate_hz
        rate = _finite(params.get("rate_hz", default))
        if rate is _INVALID or rate is None or not 0 < rate <= MAX_RATE_HZ:
            raise RpcError(INVALID_PARAMS, f"invalid params: rate_hz must be in (0, {MAX_RATE_HZ:g}]")
        self.subscriptions.subscribe(conn, topic, rate)
        return {"topic": topic, "rate_hz": rate, "method": TOPICS[topic]}

    def unsubscribe(self, conn: Subscriber, params: JsonObject) -> JsonObject:
        _only(params, {"topic"})
        topic = params.get("topic")
        sub = self.subscriptions.unsubscribe(conn, topic) if isinstance(topic, str) else None
        if sub is None:
            raise RpcError(INVALID_PARAMS, f"invalid params: not subscribed to {topic!r}")
        out: JsonObject = {"topic": topic, "delivered": sub.delivered, "dropped": sub.dropped}
        if topic == "imu":  # the samples it was sent and those the ring let go before it could take them
            out["samples"], out["missed"] = sub.imu_sent, sub.missed
        return out


class _Invalid(enum.Enum):
    """What :func:`_finite` answers for a value that is there but not a finite number."""

    INVALID = 0


_INVALID = _Invalid.INVALID


def _finite(v: object) -> float | Literal[_Invalid.INVALID] | None:
    """``v`` as a finite float, None if absent, or _INVALID (bools, strings, NaN, and integers too
    large for a float, which ``math.isfinite`` would answer with OverflowError)."""
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float):
        return _INVALID
    try:
        f = float(v)
    except OverflowError:
        return _INVALID
    return f if math.isfinite(f) else _INVALID


def _no_params(params: JsonObject) -> None:
    if params:
        raise RpcError(INVALID_PARAMS, f"invalid params: this method takes none (got {sorted(params)})")


def _only(params: JsonObject, allowed: set[str]) -> None:
    extra = set(params) - allowed
    if extra:
        raise RpcError(
            INVALID_PARAMS, f"invalid params: unknown {sorted(extra)} (allowed: {sorted(allowed)})"
        )
