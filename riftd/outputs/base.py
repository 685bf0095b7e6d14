"""What every pose output shares: a pipeline observer that keeps only the newest pose and a thread of
its own that sends it at a fixed rate, so a slow or absent receiver never holds up the pipeline.

An output module (``riftd/outputs/<name>.py``) defines ``DEFAULT_PORT``, ``encode(pose) -> bytes`` (one
UDP datagram) and ``OUTPUT = PoseOutput(DEFAULT_PORT, encode)``, the entry ``riftd.outputs.OUTPUTS``
names; :func:`riftd.outputs.open_output` builds a :class:`PoseSender` from it.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from riftd.core.contracts import PoseSnapshot
from riftd.core.logs import RateLimitedLog

log = logging.getLogger("riftd.outputs")

MAX_RATE_HZ = 1000.0


#: The head's position (m, world frame) for an orientation (w, x, y, z): the composition root passes the
#: tracker's neck model, which outputs may not import (docs/architecture.md).
HeadPosition = Callable[[tuple[float, float, float, float]], tuple[float, float, float]]


class OutputSink(Protocol):
    """What ``--output`` opens: a pose observer that reports what it sent (``sent``, ``superseded``,
    ``errors``, and any counts of its own)."""

    name: str
    target: OutputTarget

    def on_pose(self, pose: PoseSnapshot) -> None: ...
    def close(self) -> None: ...
    def stats(self) -> dict[str, int]: ...
    def thread_ids(self) -> list[int]:
        """Native ids of the threads it runs, so the daemon can raise their priority with its own."""
        ...


@dataclass(frozen=True)
class PoseOutput:
    """One kind of output: the port it sends to by default and how it encodes a pose as one datagram.
    An output that is a server rather than a datagram sender (VRPN) gives ``serve``, which opens its
    sink from the target (and the head-position function, for a server that reports position), and the
    extra ``?KEY=`` parameters it takes in ``params``."""

    default_port: int
    encode: Callable[[PoseSnapshot], bytes]
    serve: Callable[[OutputTarget, HeadPosition | None], OutputSink] | None = None
    params: tuple[str, ...] = ()


@dataclass(frozen=True)
class OutputTarget:
    """A parsed ``--output`` spec: ``scheme:HOST:PORT?rate=HZ``."""

    scheme: str
    host: str
    port: int
    rate_hz: float
    text: str = ""
    params: dict[str, str] = field(default_factory=dict)


class PoseSender:
    """``on_pose`` (the pipeline's reader thread) only swaps in the newest pose; the sender thread wakes
    ``rate_hz`` times a second and sends it if it is new. Poses that arrive between two sends are
    superseded (counted), never queued. ``close`` sends the newest pose if it is still unsent, stops the
    thread and closes the socket. Send errors (no receiver: ECONNREFUSED on loopback) are counted and
    logged rate-limited; they never stop the output or the pipeline."""

    def __init__(
        self,
        target: OutputTarget,
        encode: Callable[[PoseSnapshot], bytes],
        *,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.target, self.name = target, target.text or target.scheme
        self._encode = encode
        self._clock = clock
        infos = socket.getaddrinfo(target.host, target.port, type=socket.SOCK_DGRAM)
        family, _, _, _, addr = infos[0]
        self._addr = addr
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        self._sock.settimeout(0.5)  # a send never hangs the sender thread for long
        self._latest: PoseSnapshot | None = None
        self._sent_pose: PoseSnapshot | None = None
        self._send_lock = threading.Lock()  # the sender thread and close() never send at once
        self.received = 0
        self.sent = 0
        self.errors = 0
        self._faults = RateLimitedLog(log)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"riftd-output-{target.scheme}", daemon=True)
        self._thread.start()

    # -- observer ------------------------------------------------------------------------------------
    def on_pose(self, pose: PoseSnapshot) -> None:
        self._latest = pose  # one reference swap: never blocks
        self.received += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._send_newest()
        self._sock.close()
        log.info(
            "output closed",
            extra={"fields": {"output": self.name, **self.stats()}},
        )

    # -- sender thread ------------------------------------------------------------------------------
    def _run(self) -> None:
        period = 1.0 / self.target.rate_hz
        next_t = self._clock()
        while not self._stop.is_set():
            next_t += period
            now = self._clock()
            if next_t < now:  # fell behind (a stalled machine): skip ahead, do not burst
                next_t = now
            if self._stop.wait(max(0.0, next_t - now)):
                return
            self._send_newest()

    def _send_newest(self) -> None:
        with self._send_lock:
            pose = self._latest
            if pose is None or pose is self._sent_pose:
                return
            self._sent_pose = pose
            try:
                data = self._encode(pose)
                self._sock.sendto(data, self._addr)
                self.sent += 1
            except (OSError, ValueError) as exc:  # no receiver yet, network down, a pose it cannot encode
                self.errors += 1
                self._faults("send", f"output {self.name}: send failed: {exc}")

    def thread_ids(self) -> list[int]:
        tid = self._thread.native_id
        return [] if tid is None else [tid]

    def stats(self) -> dict[str, int]:
        return {
            "received": self.received,
            "sent": self.sent,
            "superseded": max(0, self.received - self.sent - self.errors),
            "errors": self.errors,
        }
