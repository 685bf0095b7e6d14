"""Stream pcap / pcapng / gzip containers as windows of columnar usbmon packets.

The (decompressed) file is read in bounded windows (``WINDOW_BYTES``); each window's complete blocks
are walked into columns (where each packet's usbmon header starts in the window, its captured length,
interface and timestamp in integer nanoseconds), and a block that straddles the window's end is
carried into the next. Runs of equal-sized pcapng blocks (what riftd writes) are walked with numpy
strides, anything else block by block; the walker's state (section byte order, interfaces,
if_tsresol, comments) lives across windows. A truncated or corrupt file stops the walk at the bad
block and records its byte offset in the decompressed stream; what came before stays usable.
"""

from __future__ import annotations

import gzip
import math
import struct
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from riftd.drivers.usbmon.inflate import ByteSource, open_input
from riftd.drivers.usbmon.walkers import (
    I64_MAX,
    PCAP_MAGICS,
    PCAPNG_SHB,
    Columns,
    Interface,
    PcapngWalker,
    PcapWalker,
    Walker,
)

#: The most bytes a capture may hold once decompressed. Reading streams in windows and keeps only the
#: DK2's reports (about 100 B each), so memory follows what is kept, not the file: the bound is for a
#: gzip bomb (a few MB inflating without end) or a runaway pipe, stopped with an error after bounded
#: time. 4 GiB holds a 7 h riftd
#: recording (160 B per report block), which keeps ~2.7 GB of reports, the most memory a capture
#: under the default can take; a bus capture with other devices keeps far less. ``max_bytes``
#: (``--max-capture-mb``, ``replay:PATH?max_capture_mb=N``) sets another bound.
DEFAULT_MAX_CAPTURE_BYTES = 4 << 30
#: Decompressed bytes walked per window: large enough that the per-window Python work is noise next
#: to the numpy work, small enough to stay in cache-friendly, bounded memory.
WINDOW_BYTES = 4 << 20


def max_capture_bytes(mb: float) -> int:
    """``max_capture_mb`` (MiB, as users give it: ``--max-capture-mb``, ``?max_capture_mb=``) as
    ``max_bytes``."""
    if not (math.isfinite(mb) and mb > 0):
        raise ValueError(f"max_capture_mb must be a positive number of MiB, got {mb:g}")
    return int(mb * (1 << 20))


@dataclass
class RawPackets:
    """One window's packets in columns. ``offset`` indexes ``buf`` (the window's bytes);
    ``block_offset`` is absolute in the decompressed stream (for messages); ``iface`` indexes
    ``interfaces`` (the stream's, so far)."""

    buf: bytes
    interfaces: list[Interface]
    offset: NDArray[np.int64]  # offset of the packet data (the usbmon header) in ``buf``
    caplen: NDArray[np.int64]
    iface: NDArray[np.int32]  # index into ``interfaces``
    t_ns: NDArray[np.int64]  # host timestamp, ns since the epoch
    block_offset: NDArray[np.int64]  # offset of the enclosing block/record in the decompressed stream


class CaptureStream:
    """A capture file read window by window: ``with CaptureStream(path) as cs: for raw in cs.windows()``.

    Opening reads the first window and decides the container; it raises ValueError for a file that
    is neither pcap nor pcapng, is not a regular file (``-`` reads stdin), cannot be read, or holds
    more than ``max_bytes`` once decompressed (also raised mid-stream, when the bound is passed).
    The walk never raises for a bad file body: ``errors`` (gzip ones first: they explain the
    truncation that follows) and ``comments`` are complete once ``windows()`` is exhausted."""

    def __init__(self, path: str | Path, max_bytes: int | None = None, window_bytes: int = WINDOW_BYTES):
        self.path = path
        self.window_bytes = max(64, int(window_bytes))
        limit = DEFAULT_MAX_CAPTURE_BYTES if max_bytes is None else int(max_bytes)
        try:
            self._fh = open_input(path)
        except OSError as exc:
            raise ValueError(f"cannot read capture {path}: {exc.strerror or exc}") from exc
        try:
            self._src = ByteSource(self._fh, path, limit)
            self._first = self._read(self.window_bytes)
        except BaseException:
            self.close()
            raise
        self._eof = len(self._first) < self.window_bytes
        head = self._first[:4]
        self.walker: Walker
        if len(head) == 4 and struct.unpack("<I", head)[0] == PCAPNG_SHB:
            self.walker = PcapngWalker()
        elif head in PCAP_MAGICS:
            self.walker = PcapWalker(head)
        elif not self._first and self._src.errors:
            self.walker = Walker()
            self.walker.stopped = True
        else:
            self.close()
            raise ValueError(
                f"{path}: not a pcap or pcapng capture (starts with {self._first[:8].hex(' ') or 'nothing'})"
            )
        self.container = self.walker.container
        self.compressed = self._src.compressed
        self.interfaces = self.walker.interfaces

    def _read(self, n: int) -> bytes:
        try:
            return self._src.read(n)
        except OSError as exc:
            raise ValueError(f"cannot read capture {self.path}: {exc.strerror or exc}") from exc
        except (EOFError, gzip.BadGzipFile) as exc:
            raise ValueError(f"{self.path}: not a readable gzip file: {exc}") from exc

    @property
    def errors(self) -> list[tuple[int, str]]:
        return self._src.errors + self.walker.errors

    @property
    def comments(self) -> list[str]:
        return self.walker.comments

    def windows(self) -> Iterator[RawPackets]:
        """Each window's packets (windows without packets are skipped)."""
        w, buf, base, eof = self.walker, self._first, 0, self._eof
        self._first = b""
        while not w.is_stopped():
            cols = Columns()
            used = w.walk(buf, base, eof, cols)
            if cols.parts or cols.off:
                yield RawPackets(buf, self.interfaces, *cols.result())
            if w.is_stopped() and not eof and self.compressed:
                # Read the rest, dropping it: a gzip error further on is what explains this damage.
                self._skip(I64_MAX)
            if w.is_stopped() or eof:
                return
            rest, base = buf[used:], base + used
            buf = b""  # this window is done with (the caller drops its RawPackets too)
            if w.need > w.max_block:  # count what is left without holding it
                w.oversized(base, len(rest) + self._skip(w.need - len(rest)))
                if self.compressed:
                    self._skip(I64_MAX)  # as above: a gzip error may explain it
                return
            want = max(self.window_bytes, w.need - len(rest))
            more = self._read(want)
            eof = len(more) < want
            buf = rest + more

    def _skip(self, n: int) -> int:
        try:
            return self._src.skip(n)
        except OSError as exc:
            raise ValueError(f"cannot read capture {self.path}: {exc.strerror or exc}") from exc

    def close(self) -> None:
        fh = getattr(self, "_fh", None)
        if fh is not None and fh is not sys.stdin.buffer:
            fh.close()

    def __enter__(self) -> CaptureStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def gather_rows(buf: bytes, offsets: NDArray[np.int64], width: int) -> NDArray[np.uint8]:
    """``buf[o : o + width]`` for every offset, as uint8 [N, width] (zero-padded past the end).

    Gathers 32-bit words (a quarter of the index work of a byte gather), grouping the offsets by
    their remainder mod 4 so any offset works.
    """
    offsets = np.asarray(offsets, np.int64)
    n, total = len(offsets), len(buf)
    out = np.zeros((n, width), np.uint8)
    if n == 0 or width == 0:
        return out
    w4 = (width + 3) // 4
    safe = offsets + 4 * w4 <= total
    for r in range(4):
        sel = np.flatnonzero(safe & (offsets % 4 == r))
        if not len(sel):
            continue
        words = np.frombuffer(buf, np.uint32, count=(total - r) // 4, offset=r)
        idx = ((offsets[sel] - r) // 4)[:, None] + np.arange(w4)
        out[sel] = words[idx].view(np.uint8)[:, :width]
    rest = np.flatnonzero(~safe)
    if len(rest):
        raw = np.frombuffer(buf, np.uint8)
        idx = offsets[rest][:, None] + np.arange(width)
        ok = idx < total
        out[rest] = np.where(ok, raw[np.where(ok, idx, 0)], 0)
    return out
