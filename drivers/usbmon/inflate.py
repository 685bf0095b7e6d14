"""The decompressed byte stream of a capture file, bounded: a regular file or stdin (``-``), gzip
recognised by its magic and inflated chunk by chunk with a bounded output per call, never more than a
limit in all (a gzip bomb or a runaway pipe stops with an error in bounded time and memory)."""

from __future__ import annotations

import os
import stat
import sys
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

GZIP_MAGIC = b"\x1f\x8b"
_CHUNK = 1 << 16


def too_big(path: str | Path, limit: int) -> ValueError:
    return ValueError(
        f"{path}: more than {limit} bytes (decompressed); refusing to read further "
        "(a larger capture needs a larger bound: --max-capture-mb, or max_capture_mb= in a replay: spec)"
    )


def open_input(path: str | Path) -> BinaryIO:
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


class ByteSource:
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
            raise too_big(self.path, self.limit)
        return piece

    def read(self, n: int) -> bytes:
        """``n`` bytes, fewer only at the end of the stream."""
        parts, have = [self._left], len(self._left)
        if not self.compressed:  # one buffer, read in place
            data = self._left + self._fh.read(n - have)
            self.total += len(data) - have
            if self.total > self.limit:
                raise too_big(self.path, self.limit)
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
                raise too_big(path, limit)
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
