"""PNG output of the frame loop: `snapshot` requests and ``--out`` frames, encoded on a writer thread.

PNG encoding (zlib) takes milliseconds per frame; on the frame thread it would delay the next frame,
so images are handed to a thread of their own through a bounded queue. The image itself must be read
back on the frame thread (it owns the GL context), so requests wait there until the frame thread
serves them between frames.
"""

from __future__ import annotations

import concurrent.futures
import logging
import queue
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("riftd.daemon.snapshots")

_Item = tuple[np.ndarray, Path, "concurrent.futures.Future[str] | None"]


class SnapshotWriter:
    """Pending snapshot requests and the writer thread that encodes PNGs."""

    def __init__(self, queue_size: int = 8, on_out_error: Callable[[str], None] | None = None) -> None:
        """``on_out_error(message)``: called once, on the first ``--out`` frame that cannot be written."""
        self.on_out_error = on_out_error
        self.out_failures = 0
        self._lock = threading.Lock()
        self._requests: list[tuple[Path, concurrent.futures.Future[str]]] = []
        self._q: queue.Queue[_Item | None] = queue.Queue(maxsize=queue_size)
        self._thread: threading.Thread | None = None
        self.last_image: np.ndarray | None = None  # kept at the end of a run for late requests
        self.closed = False

    def start(self) -> threading.Thread:
        self._thread = threading.Thread(target=self._loop, name="riftd-writer", daemon=True)
        self._thread.start()
        return self._thread

    @property
    def pending(self) -> bool:
        return bool(self._requests)

    def request(self, path: Path) -> concurrent.futures.Future[str]:
        """Queue a snapshot; the frame thread serves it (``serve``). The future gives the path written.
        After ``close`` (the run is over) it is answered at once from the last image."""
        fut: concurrent.futures.Future[str] = concurrent.futures.Future()
        with self._lock:
            closed = self.closed
            if not closed:
                self._requests.append((Path(path), fut))
        if closed:
            self._answer([(Path(path), fut)], self.last_image, inline=True)
        return fut

    def fail(self, reason: str) -> concurrent.futures.Future[str]:
        fut: concurrent.futures.Future[str] = concurrent.futures.Future()
        fut.set_exception(RuntimeError(reason))
        return fut

    def serve(self, read_image: Callable[[], Any] | None) -> None:
        """Frame thread: answer every pending request with ``read_image()`` (the newest frame), or with
        the last image kept when there is none to read."""
        with self._lock:
            requests, self._requests = self._requests, []
        if not requests:
            return
        try:
            image = self.last_image if read_image is None else read_image()
        except Exception as exc:  # every request gets the answer, never a wait to the client's timeout
            for _path, fut in requests:
                fut.set_exception(RuntimeError(f"the frame could not be read back: {exc}"))
            raise
        self._answer(requests, image, inline=False)

    def _answer(
        self, requests: list[tuple[Path, concurrent.futures.Future[str]]], image: Any, inline: bool
    ) -> None:
        for path, fut in requests:
            if image is None:
                fut.set_exception(RuntimeError("no frame has been rendered yet"))
            elif inline:
                write_png(image, path, fut)  # the writer thread is gone
            else:
                self._q.put((image, path, fut))

    def write(self, image: np.ndarray, path: Path) -> None:
        """An ``--out`` frame (errors are logged: there is nobody to answer)."""
        self._q.put((image, path, None))

    def close(self) -> None:
        """No more frames: the writer finishes what it holds and ends; requests still pending, and any
        made later, are answered from ``last_image`` on the caller's thread."""
        with self._lock:
            self.closed = True
            requests, self._requests = self._requests, []
        self._q.put(None)
        self._answer(requests, self.last_image, inline=True)

    def _loop(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            error = write_png(*item)
            if error is not None and item[2] is None:  # an --out frame: nobody else hears of it
                self.out_failures += 1
                if self.on_out_error is not None and self.out_failures == 1:
                    self.on_out_error(error)


def write_png(image: np.ndarray, path: Path, fut: concurrent.futures.Future[str] | None) -> str | None:
    """Encode in memory, then write atomically (temporary file + rename, never following a link): a
    full disk leaves no truncated PNG, and a link planted at the name is replaced, not written
    through. Returns the error (also set on ``fut``), or None."""
    try:
        import io

        from PIL import Image

        from riftd.core.paths import write_atomic

        path.parent.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG")
        write_atomic(path, buf.getvalue())
        if fut is not None:
            fut.set_result(str(path))
        return None
    except Exception as exc:
        if fut is not None:
            fut.set_exception(exc)
        else:
            log.error("could not write %s: %s", path, exc)
        return str(exc)
