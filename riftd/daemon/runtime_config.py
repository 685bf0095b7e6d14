"""Runtime config changes (``config.set``): one snapshot per change, applied at one frame slot.

Every latch carries the :class:`riftd.daemon.frame_slots.Settings` (snapshot and version) current when
it was latched, and its frame is made with it, so prediction, frame rate and render settings all change
at one slot. Each accepted change is a :class:`riftd.core.contracts.ConfigChange` whose
``first_frame`` resolves, once that frame is made, to the index of the first frame made with it.
"""

from __future__ import annotations

import concurrent.futures
import threading
from collections.abc import Callable, Mapping

from riftd.core.contracts import ConfigChange
from riftd.daemon.config import Config, from_dotted, validate
from riftd.daemon.frame_slots import Settings


class RuntimeConfig:
    """The live config (``config``, what ``config.get`` reads) and the snapshot frames use
    (``current``, swapped whole: any thread reads it without a lock)."""

    def __init__(self, config: Config):
        self.config = config
        self._lock = threading.Lock()
        self.current = Settings(config.snapshot(), 0)
        self._pending: list[ConfigChange] = []

    def change(
        self, params: Mapping[str, object], check_scene: Callable[[str, Config], None] | None = None
    ) -> ConfigChange:
        """Validate and apply a runtime change (raises ConfigError, and ``check_scene``'s ConfigError
        for a scene that does not load under this config's scene bounds). It applies from the next
        slot latched."""
        changes = validate(from_dotted(params), source="config.set", runtime=True)
        scene = changes.get("render", {}).get("scene")
        if scene is not None and check_scene is not None:
            check_scene(scene, self.config)  # raises ConfigError naming the scene file's problem
        with self._lock:
            self.config.set(changes)
            version = self.current.version + 1
            change = ConfigChange(changes, version, concurrent.futures.Future())
            self._pending.append(change)
            self.current = Settings(self.config.snapshot(), version)
        return change

    def made(self, version: int, index: int) -> None:
        """Frame ``index`` was made with the settings of ``version``: each change up to that version
        learns its first frame."""
        if not self._pending:
            return
        with self._lock:
            done = [c for c in self._pending if c.version <= version]
            self._pending = [c for c in self._pending if c.version > version]
        for change in done:
            change.first_frame.set_result(index)
