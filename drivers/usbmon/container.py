"""Walk pcap / pcapng / gzip containers into a columnar table of usbmon packets.

The result keeps the file's bytes and, per packet, where its usbmon header starts, its captured
length, its interface (link type, byte order) and its timestamp in integer nanoseconds. Runs of
equal-sized pcapng blocks (what riftd writes) are walked with numpy strides, so a million reports
parse in well under a second; anything else is walked block by block. A truncated or corrupt file
stops the walk at the bad block and records the byte offset; what came before stays usable.
"""

from __future__ import annotations

import gzip
import os
import stat
import struct
import sys
import zlib
from dataclasses import dataclass, field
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


@dataclass
class Interface:
    linktype: int
    byteorder: str  # "<" or ">"
    ts_num: int = 1000  # timestamp unit = ts_num / ts_den nanoseconds
    ts_den: int = 1


@dataclass
class RawPackets:
    """Columnar packets of one file; ``errors`` holds (byte offset, message) for what stopped the walk."""

    buf: bytes
    container: str  # "pcapng" | "pcap"
    compressed: bool
    interfaces: list[Interface]
    offset: np.ndarray  # i8: byte offset of the packet data (the usbmon header) in ``buf``
    caplen: np.ndarray  # i8
    iface: np.ndarray  # i4: index into ``interfaces``
    t_ns: np.ndarray  # i8: host timestamp, ns since the epoch
    block_offset: np.ndarray  # i8: offset of the enclosing block/record (for messages)
    errors: list[tuple[int, str]] = field(default_factory=list)
    comments: list[str] = field(default_factory=list)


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


#: The most bytes a capture may hold once decompressed: the file is parsed in memory, so a gzip bomb
#: (a few MB that inflate to gigabytes) or a runaway file must stop with an error, not take the RAM.
#: About two hours of DK2 traffic; callers pass ``max_bytes`` for more.
DEFAULT_MAX_CAPTURE_BYTES = 1 << 30
_CHUNK = 1 << 16


def _too_big(path: str | Path, limit: int) -> ValueError:
    return ValueError(
        f"{path}: more than {limit} bytes (decompressed); refusing to read further "
        "(a larger capture needs a larger max_bytes)"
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


def load_bytes(path: str | Path, max_bytes: int | None = None) -> tuple[bytes, bool, list[tuple[int, str]]]:
    """The file's bytes, gunzipped when it starts with the gzip magic, read in chunks and never more
    than ``max_bytes`` (default DEFAULT_MAX_CAPTURE_BYTES) after decompression. A truncated or corrupt
    gzip stream yields what decompressed, plus an error naming the compressed byte offset."""
    limit = DEFAULT_MAX_CAPTURE_BYTES if max_bytes is None else int(max_bytes)
    fh = _open_input(path)
    try:
        head = fh.read(2)
        if head != GZIP_MAGIC:
            return _read_plain(fh, head, path, limit), False, []
        return _gunzip(fh, head, path, limit)
    finally:
        if fh is not sys.stdin.buffer:
            fh.close()


def _read_plain(fh: BinaryIO, head: bytes, path: str | Path, limit: int) -> bytes:
    parts, total = [head], len(head)
    while True:
        chunk = fh.read(_CHUNK)
        if not chunk:
            return b"".join(parts)
        total += len(chunk)
        if total > limit:
            raise _too_big(path, limit)
        parts.append(chunk)


def _gunzip(
    fh: BinaryIO, head: bytes, path: str | Path, limit: int
) -> tuple[bytes, bool, list[tuple[int, str]]]:
    """Decompress chunk by chunk with a bounded output (``max_length``), so a bomb costs at most
    ``limit`` bytes; concatenated gzip members are legal."""
    out: list[bytes] = []
    errors: list[tuple[int, str]] = []
    total = 0
    consumed = 0  # compressed bytes fed so far
    start = 0  # where the current member started
    d = zlib.decompressobj(16 + zlib.MAX_WBITS)
    pending = head
    at_eof = False
    while True:
        if not pending:
            if at_eof:
                break
            pending = fh.read(_CHUNK)
            if not pending:
                at_eof = True
                break
        try:
            piece = d.decompress(pending, limit + 1 - total)
        except zlib.error as exc:
            errors.append((consumed, f"gzip data corrupt near compressed byte offset {consumed}: {exc}"))
            return b"".join(out), True, errors
        total += len(piece)
        if total > limit:
            raise _too_big(path, limit)
        out.append(piece)
        rest = d.unconsumed_tail
        consumed += len(pending) - len(rest) - (len(d.unused_data) if d.eof else 0)
        if d.eof:
            tail = d.unused_data + rest
            if not tail:
                tail = fh.read(_CHUNK)
            if not tail.startswith(GZIP_MAGIC[: len(tail)]) or not tail:
                return b"".join(out), True, errors  # the end (trailing bytes after a member are ignored)
            d = zlib.decompressobj(16 + zlib.MAX_WBITS)
            start = consumed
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
    return b"".join(out), True, errors


def read_packets(path: str | Path, max_bytes: int | None = None) -> RawPackets:
    """Parse a pcap or pcapng file (optionally gzip-compressed) into columns. Never raises for a bad
    file body: problems go to ``errors``; a file that is neither format, is not a regular file (``-``
    reads stdin), or holds more than ``max_bytes``, raises ValueError."""
    try:
        buf, compressed, errors = load_bytes(path, max_bytes)
    except OSError as exc:
        raise ValueError(f"cannot read capture {path}: {exc.strerror or exc}") from exc
    except (EOFError, gzip.BadGzipFile) as exc:
        raise ValueError(f"{path}: not a readable gzip file: {exc}") from exc
    head = buf[:4]
    if len(buf) >= 4 and struct.unpack("<I", head)[0] == PCAPNG_SHB:
        res = _walk_pcapng(buf)
    elif head in PCAP_MAGICS:
        res = _walk_pcap(buf)
    elif not buf and errors:
        res = RawPackets(buf, "unknown", compressed, [], *_Cols().result())
    else:
        raise ValueError(
            f"{path}: not a pcap or pcapng capture (starts with {buf[:8].hex(' ') or 'nothing'})"
        )
    res.compressed = compressed
    # A gzip error explains the pcap-level truncation that follows it, so it goes first.
    res.errors = errors + res.errors
    return res


_I64_MAX = (1 << 63) - 1


def _ts_to_ns(ts: int, ifc: Interface) -> int:
    """Nanoseconds, clamped to int64 (a corrupt timestamp must not overflow the columns)."""
    return min(ts * ifc.ts_num // ifc.ts_den, _I64_MAX)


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


def _walk_pcap(buf: bytes) -> RawPackets:
    e, unit_ns = PCAP_MAGICS[buf[:4]]
    cols = _Cols()
    errors: list[tuple[int, str]] = []
    if len(buf) < 24:
        errors.append((len(buf), f"pcap file header truncated at byte offset {len(buf)}"))
        return RawPackets(buf, "pcap", False, [], *cols.result(), errors=errors)
    linktype = struct.unpack_from(e + "I", buf, 20)[0] & 0x0FFFFFFF
    ifcs = [Interface(linktype & 0xFFFF, e, unit_ns, 1)]
    rec = struct.Struct(e + "IIII")
    frac_scale = unit_ns
    off, end = 24, len(buf)
    while off < end:
        if end - off < 16:
            errors.append(
                (off, f"pcap record header truncated at byte offset {off} ({end - off} of 16 bytes)")
            )
            break
        sec, frac, incl, _orig = rec.unpack_from(buf, off)
        if incl > 0x4000000:
            errors.append(
                (off, f"corrupt pcap record at byte offset {off}: captured length {incl} is impossible")
            )
            break
        if off + 16 + incl > end:
            errors.append(
                (
                    off,
                    f"pcap record truncated at byte offset {off} (needs {16 + incl} bytes, {end - off} left)",
                )
            )
            break
        cols.add(off + 16, incl, 0, sec * 1_000_000_000 + frac * frac_scale, off)
        off += 16 + incl
    return RawPackets(buf, "pcap", False, ifcs, *cols.result(), errors=errors)


def _walk_pcapng(buf: bytes) -> RawPackets:
    cols = _Cols()
    errors: list[tuple[int, str]] = []
    comments: list[str] = []
    ifcs: list[Interface] = []
    section: list[int] = []  # this section's interface ids -> global index
    e = "<"
    off, end = 0, len(buf)
    while off < end:
        if end - off < 12:
            errors.append(
                (off, f"pcapng block truncated at byte offset {off} ({end - off} bytes left, 12 needed)")
            )
            break
        btype = struct.unpack_from("<I", buf, off)[0]
        if btype == PCAPNG_SHB:
            if end - off < 28:
                errors.append((off, f"pcapng section header truncated at byte offset {off}"))
                break
            bom = buf[off + 8 : off + 12]
            if bom == b"\x4d\x3c\x2b\x1a":
                e = "<"
            elif bom == b"\x1a\x2b\x3c\x4d":
                e = ">"
            else:
                errors.append(
                    (
                        off,
                        f"corrupt pcapng section header at byte offset {off}: bad byte-order magic {bom.hex()}",
                    )
                )
                break
            section = []
        blen = struct.unpack_from(e + "I", buf, off + 4)[0]
        if blen < 12 or blen % 4:
            errors.append(
                (off, f"corrupt pcapng block at byte offset {off}: length {blen} (type {btype:#x})")
            )
            break
        if off + blen > end:
            errors.append(
                (
                    off,
                    f"pcapng block truncated at byte offset {off} (type {btype:#x} needs {blen} bytes, {end - off} left)",
                )
            )
            break
        btype = struct.unpack_from(e + "I", buf, off)[0]
        if struct.unpack_from(e + "I", buf, off + blen - 4)[0] != blen:
            errors.append(
                (off, f"corrupt pcapng block at byte offset {off}: trailing length does not match {blen}")
            )
            break
        if btype == PCAPNG_EPB:
            n = _epb_run(buf, off, blen, e, section, ifcs, cols) if blen >= 32 else 0
            if n:
                off += n * blen
                continue
            if blen < 32:
                errors.append((off, f"corrupt pcapng packet block at byte offset {off}: length {blen}"))
                break
            ifid, tsh, tsl, cap, _orig = struct.unpack_from(e + "IIIII", buf, off + 8)
            if ifid >= len(section) or 28 + cap > blen - 4:
                errors.append(
                    (off, f"corrupt pcapng packet block at byte offset {off}: interface {ifid}, length {cap}")
                )
                break
            gi = section[ifid]
            cols.add(off + 28, cap, gi, _ts_to_ns((tsh << 32) | tsl, ifcs[gi]), off)
        elif btype == PCAPNG_IDB:
            if blen < 20:
                errors.append((off, f"corrupt pcapng interface block at byte offset {off}"))
                break
            linktype = struct.unpack_from(e + "H", buf, off + 8)[0]
            ifc = Interface(linktype, e)
            for code, val in _options(buf, off + 16, off + blen - 4, e):
                if code == 9 and val:
                    resol = _parse_tsresol(val[0])
                    if resol is None:  # keep the default (microseconds), say so, read on
                        errors.append(
                            (
                                off,
                                f"interface block at byte offset {off}: if_tsresol {val[0]:#04x} is not a usable "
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
                cols.add(off + 12, min(cap, blen - 16), section[0], 0, off)
        elif btype == PCAPNG_OPB and blen >= 32:
            ifid = struct.unpack_from(e + "H", buf, off + 8)[0]
            tsh, tsl, cap = struct.unpack_from(e + "III", buf, off + 12)
            if ifid < len(section) and 28 + cap <= blen - 4:
                gi = section[ifid]
                cols.add(off + 28, cap, gi, _ts_to_ns((tsh << 32) | tsl, ifcs[gi]), off)
        elif btype == PCAPNG_SHB:
            for code, val in _options(buf, off + 24, off + blen - 4, e):
                if code == 1:
                    comments.append(val.decode("utf-8", "replace"))
        off += blen
    return RawPackets(buf, "pcapng", False, ifcs, *cols.result(), errors=errors, comments=comments)


def _options(buf: bytes, start: int, stop: int, e: str):
    pos = start
    while pos + 4 <= stop:
        code, length = struct.unpack_from(e + "HH", buf, pos)
        if code == 0:
            return
        val = buf[pos + 4 : pos + 4 + length]
        yield code, val
        pos += 4 + length + ((-length) % 4)


def _epb_run(buf, off, blen, e, section, ifcs, cols) -> int:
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
        base = off + n * blen
        cnt = take - n

        def col(delta, dt=e + "u4", base=base, cnt=cnt):
            return np.ndarray((cnt,), dt, buffer=buf, offset=base + delta, strides=(blen,))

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
    base = np.ndarray((n,), e + "u4", buffer=buf, offset=off + 12, strides=(blen,)).astype(np.int64)
    low = np.ndarray((n,), e + "u4", buffer=buf, offset=off + 16, strides=(blen,)).astype(np.int64)
    ts = (base << 32) | low
    # Split so a binary resolution (den = 2^v) does not overflow int64; clamp what a corrupt timestamp
    # at a coarse resolution (seconds: num = 10^9) would still overflow.
    whole, frac = np.divmod(ts, ifc.ts_den)
    if len(whole) and int(np.abs(whole).max()) > _I64_MAX // ifc.ts_num:
        cap = float(_I64_MAX - 1023)  # the largest float64 below 2^63
        t_ns = np.clip(whole.astype(np.float64) * ifc.ts_num, -cap, cap).astype(np.int64)
    else:
        t_ns = whole * ifc.ts_num + frac * ifc.ts_num // ifc.ts_den
    caps = np.ndarray((n,), e + "u4", buffer=buf, offset=off + 20, strides=(blen,)).astype(np.int64)
    blocks = off + np.arange(n, dtype=np.int64) * blen
    cols.add_arrays(blocks + 28, caps, np.full(n, gi, np.int32), t_ns, blocks)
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
