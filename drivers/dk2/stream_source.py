"""The SensorSource properties the stream-backed sources (live link, replay) share.

Their reader thread updates state, device info and the SampleStream while other threads (the daemon's
status, the socket) read them, so each read goes through the lock that guards it.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

from riftd.core.device_info import DeviceInfo
from riftd.core.sensor import LinkState, StreamStats

if TYPE_CHECKING:
    from riftd.drivers.dk2.stream import SampleStream


class StreamSourceState:
    """Mixin (list it before SensorSource): ``state``, ``stats`` and ``device`` read under the source's
    locks. The source sets ``_lock`` (guards ``_state`` and ``_device``), ``_stream_lock`` (guards
    ``_stream``; may be the same lock), ``_state``, ``_device`` and ``_stream``."""

    _lock: threading.Lock
    _stream_lock: threading.Lock
    _state: LinkState
    _device: DeviceInfo
    _stream: SampleStream

    @property
    def state(self) -> LinkState:
        with self._lock:
            return self._state

    @property
    def stats(self) -> StreamStats:
        with self._stream_lock:
            return self._stream.stats_snapshot()

    @property
    def device(self) -> DeviceInfo:
        with self._lock:
            return self._device
