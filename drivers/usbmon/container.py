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
import os
import stat
import struct
import sys
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

PCAPNG_SHB = 0x0A0D0D0A
PCAPNG_IDB = 1
PCAPNG_OPB = 2  # obsolete packet block
PCAPNG_SPB = 3
PCAPNG_EPB = 6
PCAPNG_BOM = 0x1A2B3C4D
PCAP_MAGICS = {
    b"\xd4\xc3\xb2\xa1": ("<", 1000),  # microsecond, little-endian
    b"\xa1\xb2\xc3\xd4": (">", 1000),
    b"\x4d\x3c\xb2\xa1": ("<", 1),  # nanosecond
    b"\xa1\xb2\x3c\x4d": (">", 1),
}
GZIP_MAGIC = b"\x1f\x8b"

#: The most bytes a capture may hold once decompressed. Reading streams in windows and keeps only the
#: DK2's reports (about 100 B each), so memory no longer follows the file, and the old 1 GiB (set when
#: the whole file sat in memory) is raised: the bound is now for a gzip bomb (a few MB inflating
#: without end) or a runaway pipe, stopped with an error after bounded time. 4 GiB holds a 7 h riftd
#: recording (160 B per report block), which keeps ~2.7 GB of reports, the most memory a capture
#: under the default can take; a bus capture with other devices keeps far less. ``max_bytes``
#: (``--max-capture-mb``, ``replay:PATH?max_capture_mb=N``) sets another bound.
DEFAULT_MAX_CAPTURE_BYTES = 4 << 30
#: Decompressed bytes walked per window: large enough that the per-window Python work is noise next
#: to the numpy work, small enough to stay in cache-friendly, bounded memory.
WINDOW_BYTES = 4 << 20
#: The largest pcapng block taken as real (64 MiB, the bound pcap records have below): a longer
#: declared length is corruption, reported at its byte offset, never a buffer of that size.
MAX_BLOCK_BYTES = 1 << 26
#: pcap records: captured length above this is corrupt (libpcap's own sanity bound is lower).
MAX_PCAP_CAPLEN = 0x4000000
_CHUNK = 1 << 16


def max_capture_bytes(mb: float) -> int:
    """``max_capture_mb`` (MiB, as users give it: ``--max-capture-mb``, ``?max_capture_mb=``) as
    ``max_bytes``."""
    if not (math.isfinite(mb) and mb > 0):
        raise ValueError(f"max_capture_mb must be a positive number of MiB, got {mb:g}")
    return int(mb * (1 << 20))


@dataclass
class Interface:
    linktype: int
    byteorder: str  # "<" or ">"
    ts_num: int = 1000  # timestamp unit = ts_num / ts_den nanoseconds
    ts_den: int = 1


@dataclass
class RawPackets:
    """One window's packets in columns. ``offset`` indexes ``buf`` (the window's bytes);
    ``block_offset`` is absolute in the decompressed stream (for messages); ``iface`` indexes
    ``interfaces`` (the stream's, so far)."""

    buf: bytes
    interfaces: list[Interface]
    offset: np.ndarray  # i8: offset of the packet data (the usbmon header) in ``buf``
    caplen: np.ndarray  # i8
    iface: np.ndarray  # i4: index into ``interfaces``
    t_ns: np.ndarray  # i8: host timestamp, ns since the epoch
    block_offset: np.ndarray  # i8: offset of the enclosing block/record in the decompressed stream


#: offset, caplen, iface, t_ns, block_offset
_Columns = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


class _Cols:
    def __init__(self) -> None:
        self.parts: list[tuple[np.ndarray, ...]] = []
        self.off: list[int] = []
        self.cap: list[int] = []
        self.ifc: list[int] = []
        self.ts: list[int] = []
        self.blk: list[int] = []

    def add(self, off: int, cap: int, ifc: int, ts_ns: int, blk: int) -> None:
        self.off.append(off)
        self.cap.append(cap)
        self.ifc.append(ifc)
        self.ts.append(ts_ns)
        self.blk.append(blk)

    def flush(self) -> None:
        if self.off:
            self.parts.append(
                (
                    np.array(self.off, np.int64),
                    np.array(self.cap, np.int64),
                    np.array(self.ifc, np.int32),
                    np.array(self.ts, np.int64),
                    np.array(self.blk, np.int64),
                )
            )
            self.off, self.cap, self.ifc, self.ts, self.blk = [], [], [], [], []

    def add_arrays(self, *cols: np.ndarray) -> None:
        self.flush()
        self.parts.append(cols)

    def result(self) -> _Columns:
        self.flush()
        if not self.parts:
            return (
                np.zeros(0, np.int64),
                np.zeros(0, np.int64),
                np.zeros(0, np.int32),
                np.zeros(0, np.int64),
                np.zeros(0, np.int64),
            )
        off, cap, ifc, ts, blk = (np.concatenate([p[i] for p in self.parts]) for i in range(5))
        return off, cap, ifc, ts, blk


def _too_big(path: str | Path, limit: int) -> ValueError:
    return ValueError(
        f"{path}: more than {limit} bytes (decompressed); refusing to read further "
        "(a larger capture needs a larger bound: --max-capture-mb, or max_capture_mb= in a replay: spec)"
    )


def _open_input(path: str | Path) -> BinaryIO:
    """The file to read: a regular file, or stdin for ``-``. A FIFO would block, a device such as
    /dev/zero never ends: both are refused unless asked for explicitly as ``-``."""
    if str(path) == "-":
        return sys.stdin.buffer
    st = os.stat(path)
    if not stat.S_ISREG(st.st_mode):
        kind = (
            "a FIFO"
            if stat.S_ISFIFO(st.st_mode)
            else "a character device"
            if stat.S_ISCHR(st.st_mode)
            else "a block device"
            if stat.S_ISBLK(st.st_mode)
            else "a directory"
            if stat.S_ISDIR(st.st_mode)
            else "a socket"
            if stat.S_ISSOCK(st.st_mode)
            else "not a regular file"
        )
        raise ValueError(
            f"{path} is {kind}, not a capture file (to read a pipe, give - and pipe it to stdin)"
        )
    return open(path, "rb")


class _Source:
    """The decompressed byte stream of a capture, read ``n`` bytes at a time, never more than
    ``limit`` bytes in all (ValueError past it). Gzip is recognised by its magic; its errors (with
    the compressed byte offset) go to ``errors`` and end the stream."""

    def __init__(self, fh: BinaryIO, path: str | Path, limit: int):
        self.path, self.limit = path, limit
        self.errors: list[tuple[int, str]] = []
        head = fh.read(2)
        self.compressed = head == GZIP_MAGIC
        self.total = 0 if self.compressed else len(head)  # decompressed bytes read so far
        self._fh = fh
        self._pieces = _gunzip(fh, head, self.errors, path, limit) if self.compressed else iter(())
        self._left = b"" if self.compressed else head

    def _next_piece(self) -> bytes:
        piece = next(self._pieces, b"")
        self.total += len(piece)
        if self.total > self.limit:
            raise _too_big(self.path, self.limit)
        return piece

    def read(self, n: int) -> bytes:
        """``n`` bytes, fewer only at the end of the stream."""
        parts, have = [self._left], len(self._left)
        if not self.compressed:  # one buffer, read in place
            data = self._left + self._fh.read(n - have)
            self.total += len(data) - have
            if self.total > self.limit:
                raise _too_big(self.path, self.limit)
            self._left = b""
            return data
        while have < n:
            piece = self._next_piece()
            if not piece:
                break
            parts.append(piece)
            have += len(piece)
        data = b"".join(parts)
        if len(data) <= n:  # the usual case: no copy for the slice
            self._left = b""
            return data
        self._left = data[n:]
        return data[:n]

    def skip(self, n: int) -> int:
        """Read and drop up to ``n`` bytes (bounded memory); how many there were."""
        got = 0
        while got < n:
            piece = self.read(min(n - got, _CHUNK * 16))
            if not piece:
                break
            got += len(piece)
        return got


def _gunzip(
    fh: BinaryIO, head: bytes, errors: list[tuple[int, str]], path: str | Path, limit: int
) -> Iterator[bytes]:
    """Decompress chunk by chunk with a bounded output per call (``max_length``); concatenated gzip
    members are legal. A chunk's output is handed on once the chunk decompressed cleanly, so data
    corrupt in a chunk costs that chunk, and the offset named is where the chunk starts."""
    consumed = 0  # compressed bytes fed so far
    start = 0  # where the current member started
    d = zlib.decompressobj(16 + zlib.MAX_WBITS)
    pending = head
    piece_start = 0  # compressed offset of the chunk ``pending`` came from
    held: list[bytes] = []
    out_total = 0
    at_eof = False
    while True:
        if not pending:
            yield from held
            held = []
            if at_eof:
                break
            piece_start = consumed
            pending = fh.read(_CHUNK)
            if not pending:
                at_eof = True
                break
        try:
            piece = d.decompress(pending, _CHUNK * 4)
        except zlib.error as exc:
            errors.append(
                (piece_start, f"gzip data corrupt near compressed byte offset {piece_start}: {exc}")
            )
            return
        if piece:
            out_total += len(piece)
            if out_total > limit:  # checked here too: a bomb's chunk must not inflate whole first
                raise _too_big(path, limit)
            held.append(piece)
        # At a member's end the input after it is in unused_data (and unconsumed_tail may still
        # hold a stale copy of it under max_length: it is not input left to feed).
        rest = b"" if d.eof else d.unconsumed_tail
        consumed += len(pending) - len(rest) - (len(d.unused_data) if d.eof else 0)
        if d.eof:
            yield from held
            held = []
            tail = d.unused_data
            if not tail:
                tail = fh.read(_CHUNK)
            if not tail.startswith(GZIP_MAGIC[: len(tail)]) or not tail:
                return  # the end (trailing bytes after a member are ignored)
            d = zlib.decompressobj(16 + zlib.MAX_WBITS)
            start = piece_start = consumed
            pending = tail
            continue
        pending = rest
    if not d.eof:
        errors.append(
            (
                consumed,
                f"gzip stream truncated at compressed byte offset {consumed} (member started at {start})",
            )
        )


class _Walker:
    """What a container walker does with one window: walk its complete blocks into ``cols``."""

    container = "unknown"
    max_block = MAX_BLOCK_BYTES

    def __init__(self) -> None:
        self.interfaces: list[Interface] = []
        self.errors: list[tuple[int, str]] = []
        self.comments: list[str] = []
        self.stopped = False  # an error ended the walk
        self.need = 0  # bytes the block at the stop point needs, when the window ran out
        self.block_type = 0

    def walk(self, buf: bytes, base: int, eof: bool, cols: _Cols) -> int:
        """Walk ``buf`` (stream offset ``base``); the bytes used (complete blocks). At ``eof`` a
        partial block is an error; before it, ``need`` says how many bytes the next block takes."""
        raise NotImplementedError

    def _error(self, off: int, msg: str) -> None:
        self.errors.append((off, msg))
        self.stopped = True

    def _short(self, at: int, need: int, left: int, eof: bool, message: str | None = None) -> None:
        """Only ``left`` of the ``need`` bytes the block at ``at`` takes are in the window: the next
        window brings more, or at the end of the stream it is truncated (``message``, or the
        container's own wording of a truncated block)."""
        self.need = need
        if eof:
            self._error(at, message if message is not None else self._truncated(at, left))

    def oversized(self, off: int, left: int) -> None:
        """The block at ``off`` declares more than ``max_block`` bytes; ``left`` is what the stream
        still held from ``off``: fewer is a truncation, as for any block; more, corruption."""
        if left < self.need:
            self._error(off, self._truncated(off, left))
        else:
            self._error(
                off,
                f"corrupt {self.container} block at byte offset {off}: length {self.need} is more than "
                f"the {self.max_block} bytes a block may have",
            )

    def _truncated(self, off: int, left: int) -> str:
        raise NotImplementedError


class _PcapWalker(_Walker):
    container = "pcap"
    max_block = 16 + MAX_PCAP_CAPLEN

    def __init__(self, magic: bytes) -> None:
        super().__init__()
        self.e, self.unit_ns = PCAP_MAGICS[magic]
        self.rec = struct.Struct(self.e + "IIII")
        self.started = False

    def _truncated(self, off: int, left: int) -> str:
        return f"pcap record truncated at byte offset {off} (needs {self.need} bytes, {left} left)"

    def walk(self, buf: bytes, base: int, eof: bool, cols: _Cols) -> int:
        off, end = 0, len(buf)
        if not self.started:
            if end < 24:
                self._short(
                    base + end, 24, end, eof, f"pcap file header truncated at byte offset {base + end}"
                )
                return 0
            linktype = struct.unpack_from(self.e + "I", buf, 20)[0] & 0x0FFFFFFF
            self.interfaces.append(Interface(linktype & 0xFFFF, self.e, self.unit_ns, 1))
            self.started, off = True, 24
        frac_scale = self.unit_ns
        while off < end:
            at = base + off
            if end - off < 16:
                self._short(
                    at,
                    16,
                    end - off,
                    eof,
                    f"pcap record header truncated at byte offset {at} ({end - off} of 16 bytes)",
                )
                return off
            sec, frac, incl, _orig = self.rec.unpack_from(buf, off)
            if incl > MAX_PCAP_CAPLEN:
                self._error(
                    at, f"corrupt pcap record at byte offset {at}: captured length {incl} is impossible"
                )
                return off
            if off + 16 + incl > end:
                self._short(at, 16 + incl, end - off, eof)
                return off
            cols.add(off + 16, incl, 0, sec * 1_000_000_000 + frac * frac_scale, at)
            off += 16 + incl
        self.need = 0
        return off


class _PcapngWalker(_Walker):
    container = "pcapng"

    def __init__(self) -> None:
        super().__init__()
        self.section: list[int] = []  # this section's interface ids -> global index
        self.e = "<"

    def _truncated(self, off: int, left: int) -> str:
        return (
            f"pcapng block truncated at byte offset {off} "
            f"(type {self.block_type:#x} needs {self.need} bytes, {left} left)"
        )

    def walk(self, buf: bytes, base: int, eof: bool, cols: _Cols) -> int:
        off, end = 0, len(buf)
        ifcs, errors = self.interfaces, self.errors
        while off < end:
            at = base + off
            if end - off < 12:
                self._short(
                    at,
                    12,
                    end - off,
                    eof,
                    f"pcapng block truncated at byte offset {at} ({end - off} bytes left, 12 needed)",
                )
                return off
            btype = struct.unpack_from("<I", buf, off)[0]
            e = self.e
            if btype == PCAPNG_SHB:
                if end - off < 28:
                    self._short(
                        at, 28, end - off, eof, f"pcapng section header truncated at byte offset {at}"
                    )
                    return off
                bom = buf[off + 8 : off + 12]
                if bom == b"\x4d\x3c\x2b\x1a":
                    e = "<"
                elif bom == b"\x1a\x2b\x3c\x4d":
                    e = ">"
                else:
                    self._error(
                        at,
                        f"corrupt pcapng section header at byte offset {at}: bad byte-order magic {bom.hex()}",
                    )
                    return off
            blen = struct.unpack_from(e + "I", buf, off + 4)[0]
            if blen < 12 or blen % 4:
                self._error(at, f"corrupt pcapng block at byte offset {at}: length {blen} (type {btype:#x})")
                return off
            if off + blen > end:
                self.block_type = btype  # named by the truncation message
                self._short(at, blen, end - off, eof)
                return off
            if btype == PCAPNG_SHB:  # the block is whole: its section begins
                self.e, self.section = e, []
            section = self.section
            btype = struct.unpack_from(e + "I", buf, off)[0]
            if struct.unpack_from(e + "I", buf, off + blen - 4)[0] != blen:
                self._error(
                    at, f"corrupt pcapng block at byte offset {at}: trailing length does not match {blen}"
                )
                return off
            if btype == PCAPNG_EPB:
                n = _epb_run(buf, off, blen, e, section, ifcs, cols, base) if blen >= 32 else 0
                if n:
                    off += n * blen
                    continue
                if blen < 32:
                    self._error(at, f"corrupt pcapng packet block at byte offset {at}: length {blen}")
                    return off
                ifid, tsh, tsl, cap, _orig = struct.unpack_from(e + "IIIII", buf, off + 8)
                if ifid >= len(section) or 28 + cap > blen - 4:
                    self._error(
                        at, f"corrupt pcapng packet block at byte offset {at}: interface {ifid}, length {cap}"
                    )
                    return off
                gi = section[ifid]
                cols.add(off + 28, cap, gi, _ts_to_ns((tsh << 32) | tsl, ifcs[gi]), at)
            elif btype == PCAPNG_IDB:
                if blen < 20:
                    self._error(at, f"corrupt pcapng interface block at byte offset {at}")
                    return off
                linktype = struct.unpack_from(e + "H", buf, off + 8)[0]
                ifc = Interface(linktype, e)
                for code, val in _options(buf, off + 16, off + blen - 4, e):
                    if code == 9 and val:
                        resol = _parse_tsresol(val[0])
                        if resol is None:  # keep the default (microseconds), say so, read on
                            errors.append(
                                (
                                    at,
                                    f"interface block at byte offset {at}: if_tsresol {val[0]:#04x} is not a usable "
                                    "timestamp resolution; its timestamps are read as microseconds",
                                )
                            )
                        else:
                            ifc.ts_num, ifc.ts_den = resol
                section.append(len(ifcs))
                ifcs.append(ifc)
            elif btype == PCAPNG_SPB:
                if section:
                    cap = struct.unpack_from(e + "I", buf, off + 8)[0]
                    cols.add(off + 12, min(cap, blen - 16), section[0], 0, at)
            elif btype == PCAPNG_OPB and blen >= 32:
                ifid = struct.unpack_from(e + "H", buf, off + 8)[0]
                tsh, tsl, cap = struct.unpack_from(e + "III", buf, off + 12)
                if ifid < len(section) and 28 + cap <= blen - 4:
                    gi = section[ifid]
                    cols.add(off + 28, cap, gi, _ts_to_ns((tsh << 32) | tsl, ifcs[gi]), at)
            elif btype == PCAPNG_SHB:
                for code, val in _options(buf, off + 24, off + blen - 4, e):
                    if code == 1:
                        self.comments.append(val.decode("utf-8", "replace"))
            off += blen
        self.need = 0
        return off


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
            self._fh = _open_input(path)
        except OSError as exc:
            raise ValueError(f"cannot read capture {path}: {exc.strerror or exc}") from exc
        try:
            self._src = _Source(self._fh, path, limit)
            self._first = self._read(self.window_bytes)
        except BaseException:
            self.close()
            raise
        self._eof = len(self._first) < self.window_bytes
        head = self._first[:4]
        self.walker: _Walker
        if len(head) == 4 and struct.unpack("<I", head)[0] == PCAPNG_SHB:
            self.walker = _PcapngWalker()
        elif head in PCAP_MAGICS:
            self.walker = _PcapWalker(head)
        elif not self._first and self._src.errors:
            self.walker = _Walker()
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
        while not w.stopped:
            cols = _Cols()
            used = w.walk(buf, base, eof, cols)
            if cols.parts or cols.off:
                yield RawPackets(buf, self.interfaces, *cols.result())
            if w.stopped and not eof and self.compressed:
                # Read the rest, dropping it: a gzip error further on is what explains this damage.
                self._skip(_I64_MAX)
            if w.stopped or eof:
                return
            rest, base = buf[used:], base + used
            buf = b""  # this window is done with (the caller drops its RawPackets too)
            if w.need > w.max_block:  # count what is left without holding it
                w.oversized(base, len(rest) + self._skip(w.need - len(rest)))
                if self.compressed:
                    self._skip(_I64_MAX)  # as above: a gzip error may explain it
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


_I64_MAX = (1 << 63) - 1


def _ts_to_ns(ts: int, ifc: Interface) -> int:
    """Nanoseconds, clamped to int64 (a corrupt timestamp must not overflow the columns)."""
    return min(ts * ifc.ts_num // ifc.ts_den, _I64_MAX)


def _ts_column_to_ns(ts: np.ndarray, ifc: Interface) -> np.ndarray:
    """``_ts_to_ns`` over a uint64 column, exactly (so a block's time never depends on whether it was
    walked in a strided run or alone): split so a binary resolution (den = 2^v) does not overflow,
    and the timestamps past int64 (corrupt ones, at a coarse unit) go through Python integers."""
    num, den = ifc.ts_num, ifc.ts_den
    whole, frac = np.divmod(ts, np.uint64(den))
    fits = whole <= np.uint64((_I64_MAX - num) // num)
    if (den - 1) * num > _I64_MAX:  # frac * num could overflow: every row the exact way
        fits[:] = False
    out = np.empty(len(ts), np.int64)
    out[fits] = whole[fits].astype(np.int64) * num + frac[fits].astype(np.int64) * num // den
    rest = np.flatnonzero(~fits)
    if len(rest):
        out[rest] = [_ts_to_ns(int(v), ifc) for v in ts[rest].tolist()]
    return out


#: Usable if_tsresol exponents: 10^-0 .. 10^-18 s and 2^-0 .. 2^-62 s. Beyond, one tick is finer
#: than any clock a capture could come from, and the arithmetic would not fit in 64 bits.
MAX_TSRESOL_DECIMAL, MAX_TSRESOL_BINARY = 18, 62


def _parse_tsresol(v: int) -> tuple[int, int] | None:
    """if_tsresol byte -> (num, den) so that ns = ts * num // den; None if it is not usable."""
    exp = v & 0x7F
    if v & 0x80:
        return (10**9, 1 << exp) if exp <= MAX_TSRESOL_BINARY else None
    if exp > MAX_TSRESOL_DECIMAL:
        return None
    return (10 ** (9 - exp), 1) if exp <= 9 else (1, 10 ** (exp - 9))


def _options(buf: bytes, start: int, stop: int, e: str) -> Iterator[tuple[int, bytes]]:
    pos = start
    while pos + 4 <= stop:
        code, length = struct.unpack_from(e + "HH", buf, pos)
        if code == 0:
            return
        val = buf[pos + 4 : pos + 4 + length]
        yield code, val
        pos += 4 + length + ((-length) % 4)


def _epb_run(
    buf: bytes, off: int, blen: int, e: str, section: list[int], ifcs: list[Interface], cols: _Cols, base: int
) -> int:
    """Number of consecutive, identical-length, well-formed EPBs starting at ``off`` (numpy strides),
    appended to ``cols``; 0 when the run is too short to be worth it."""
    avail = (len(buf) - off) // blen
    if avail < 8:
        return 0
    ifid = struct.unpack_from(e + "I", buf, off + 8)[0]
    if ifid >= len(section):
        return 0
    take, n = min(avail, 256), 0
    while True:
        at = off + n * blen
        cnt = take - n

        def col(delta: int, at: int = at, cnt: int = cnt) -> np.ndarray:
            return np.ndarray((cnt,), e + "u4", buffer=buf, offset=at + delta, strides=(blen,))

        ok = (col(0) == PCAPNG_EPB) & (col(4) == blen) & (col(blen - 4) == blen) & (col(8) == ifid)
        ok &= 28 + col(20).astype(np.int64) <= blen - 4
        good = cnt if ok.all() else int(np.argmin(ok))
        n += good
        if good < cnt or take == avail:
            break
        take = min(avail, take * 2)  # doubling: the last window overshoots the run by at most 2x
    if n < 8:
        return 0
    gi = section[ifid]
    ifc = ifcs[gi]
    high = np.ndarray((n,), e + "u4", buffer=buf, offset=off + 12, strides=(blen,)).astype(np.uint64)
    low = np.ndarray((n,), e + "u4", buffer=buf, offset=off + 16, strides=(blen,)).astype(np.uint64)
    t_ns = _ts_column_to_ns((high << np.uint64(32)) | low, ifc)
    caps = np.ndarray((n,), e + "u4", buffer=buf, offset=off + 20, strides=(blen,)).astype(np.int64)
    blocks = off + np.arange(n, dtype=np.int64) * blen
    cols.add_arrays(blocks + 28, caps, np.full(n, gi, np.int32), t_ns, blocks + base)
    return n


def gather_rows(buf: bytes, offsets: np.ndarray, width: int) -> np.ndarray:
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
