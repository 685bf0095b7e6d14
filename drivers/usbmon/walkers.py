"""Walk the blocks of pcap and pcapng containers into columns of usbmon packets.

A walker takes one window of the decompressed stream at a time and walks its complete blocks into
columns (where each packet's usbmon header starts in the window, its captured length, interface and
timestamp in integer nanoseconds); a block that straddles the window's end is left for the next
window (``need`` says how many bytes it takes). Runs of equal-sized pcapng packet blocks (what riftd
writes) are walked with numpy strides, anything else block by block. The walker's state (section
byte order, interfaces, if_tsresol, comments) lives across windows. A truncated or corrupt block
stops the walk and records its byte offset in the decompressed stream. Formats: the pcapng
specification (IETF draft-ietf-opsawg-pcapng) and libpcap's pcap file format.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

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
#: The largest pcapng block taken as real (64 MiB, the bound pcap records have below): a longer
#: declared length is corruption, reported at its byte offset, never a buffer of that size.
MAX_BLOCK_BYTES = 1 << 26
#: pcap records: captured length above this is corrupt (libpcap's own sanity bound is lower).
MAX_PCAP_CAPLEN = 0x4000000


@dataclass
class Interface:
    linktype: int
    byteorder: str  # "<" or ">"
    ts_num: int = 1000  # timestamp unit = ts_num / ts_den nanoseconds
    ts_den: int = 1


#: offset, caplen, iface, t_ns, block_offset
ColumnArrays = tuple[
    NDArray[np.int64], NDArray[np.int64], NDArray[np.int32], NDArray[np.int64], NDArray[np.int64]
]


class Columns:
    def __init__(self) -> None:
        self.parts: list[ColumnArrays] = []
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

    def add_arrays(
        self,
        off: NDArray[np.int64],
        cap: NDArray[np.int64],
        ifc: NDArray[np.int32],
        ts: NDArray[np.int64],
        blk: NDArray[np.int64],
    ) -> None:
        self.flush()
        self.parts.append((off, cap, ifc, ts, blk))

    def result(self) -> ColumnArrays:
        self.flush()
        if not self.parts:
            return (
                np.zeros(0, np.int64),
                np.zeros(0, np.int64),
                np.zeros(0, np.int32),
                np.zeros(0, np.int64),
                np.zeros(0, np.int64),
            )
        parts = self.parts
        return (
            np.concatenate([p[0] for p in parts]),
            np.concatenate([p[1] for p in parts]),
            np.concatenate([p[2] for p in parts]),
            np.concatenate([p[3] for p in parts]),
            np.concatenate([p[4] for p in parts]),
        )


class Walker:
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

    def walk(self, buf: bytes, base: int, eof: bool, cols: Columns) -> int:
        """Walk ``buf`` (stream offset ``base``); the bytes used (complete blocks). At ``eof`` a
        partial block is an error; before it, ``need`` says how many bytes the next block takes."""
        raise NotImplementedError

    def is_stopped(self) -> bool:
        """Whether an error ended the walk (read through a call: ``walk`` changes it)."""
        return self.stopped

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


class PcapWalker(Walker):
    container = "pcap"
    max_block = 16 + MAX_PCAP_CAPLEN

    def __init__(self, magic: bytes) -> None:
        super().__init__()
        self.e, self.unit_ns = PCAP_MAGICS[magic]
        self.rec = struct.Struct(self.e + "IIII")
        self.started = False

    def _truncated(self, off: int, left: int) -> str:
        return f"pcap record truncated at byte offset {off} (needs {self.need} bytes, {left} left)"

    def walk(self, buf: bytes, base: int, eof: bool, cols: Columns) -> int:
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


class PcapngWalker(Walker):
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

    def walk(self, buf: bytes, base: int, eof: bool, cols: Columns) -> int:
        off, end = 0, len(buf)
        while off < end:
            blen = self._whole_block(buf, off, base, eof)
            step = self._take(buf, off, blen, base, cols) if blen else 0
            if not step:
                return off
            off += step
        self.need = 0
        return off

    def _whole_block(self, buf: bytes, off: int, base: int, eof: bool) -> int:
        """The length of the block at ``off`` once it is whole in ``buf`` and well framed (a section
        header's byte order settled); 0 when the walk stops here: short (``need`` set) or corrupt."""
        at, left = base + off, len(buf) - off
        if left < 12:
            self._short(
                at,
                12,
                left,
                eof,
                f"pcapng block truncated at byte offset {at} ({left} bytes left, 12 needed)",
            )
            return 0
        btype = struct.unpack_from("<I", buf, off)[0]
        e = self.e
        if btype == PCAPNG_SHB:
            if left < 28:
                self._short(at, 28, left, eof, f"pcapng section header truncated at byte offset {at}")
                return 0
            bom = buf[off + 8 : off + 12]
            if bom == b"\x4d\x3c\x2b\x1a":
                e = "<"
            elif bom == b"\x1a\x2b\x3c\x4d":
                e = ">"
            else:
                self._error(
                    at, f"corrupt pcapng section header at byte offset {at}: bad byte-order magic {bom.hex()}"
                )
                return 0
        blen: int = struct.unpack_from(e + "I", buf, off + 4)[0]
        if blen < 12 or blen % 4:
            self._error(at, f"corrupt pcapng block at byte offset {at}: length {blen} (type {btype:#x})")
            return 0
        if blen > left:
            self.block_type = btype  # named by the truncation message
            self._short(at, blen, left, eof)
            return 0
        if btype == PCAPNG_SHB:  # the block is whole: its section begins
            self.e, self.section = e, []
        if struct.unpack_from(e + "I", buf, off + blen - 4)[0] != blen:
            self._error(
                at, f"corrupt pcapng block at byte offset {at}: trailing length does not match {blen}"
            )
            return 0
        return blen

    def _take(self, buf: bytes, off: int, blen: int, base: int, cols: Columns) -> int:
        """Take in the whole block at ``off``: the bytes to move on by (a run of packet blocks at once),
        0 when it is corrupt."""
        e, at, section = self.e, base + off, self.section
        btype = struct.unpack_from(e + "I", buf, off)[0]
        if btype == PCAPNG_EPB:
            return self._packet(buf, off, blen, base, cols)
        if btype == PCAPNG_IDB:
            return blen if self._interface(buf, off, blen, at) else 0
        if btype == PCAPNG_SPB:
            if section:
                cap = struct.unpack_from(e + "I", buf, off + 8)[0]
                cols.add(off + 12, min(cap, blen - 16), section[0], 0, at)
        elif btype == PCAPNG_OPB and blen >= 32:
            ifid = struct.unpack_from(e + "H", buf, off + 8)[0]
            tsh, tsl, cap = struct.unpack_from(e + "III", buf, off + 12)
            if ifid < len(section) and 28 + cap <= blen - 4:
                gi = section[ifid]
                cols.add(off + 28, cap, gi, _ts_to_ns((tsh << 32) | tsl, self.interfaces[gi]), at)
        elif btype == PCAPNG_SHB:
            for code, val in _options(buf, off + 24, off + blen - 4, e):
                if code == 1:
                    self.comments.append(val.decode("utf-8", "replace"))
        return blen

    def _packet(self, buf: bytes, off: int, blen: int, base: int, cols: Columns) -> int:
        """An enhanced packet block, or a run of them walked with strides."""
        e, at, section = self.e, base + off, self.section
        n = _epb_run(buf, off, blen, e, section, self.interfaces, cols, base) if blen >= 32 else 0
        if n:
            return n * blen
        if blen < 32:
            self._error(at, f"corrupt pcapng packet block at byte offset {at}: length {blen}")
            return 0
        ifid, tsh, tsl, cap, _orig = struct.unpack_from(e + "IIIII", buf, off + 8)
        if ifid >= len(section) or 28 + cap > blen - 4:
            self._error(
                at, f"corrupt pcapng packet block at byte offset {at}: interface {ifid}, length {cap}"
            )
            return 0
        gi = section[ifid]
        cols.add(off + 28, cap, gi, _ts_to_ns((tsh << 32) | tsl, self.interfaces[gi]), at)
        return blen

    def _interface(self, buf: bytes, off: int, blen: int, at: int) -> bool:
        """An interface description block: its link type and timestamp resolution (if_tsresol)."""
        e = self.e
        if blen < 20:
            self._error(at, f"corrupt pcapng interface block at byte offset {at}")
            return False
        linktype = struct.unpack_from(e + "H", buf, off + 8)[0]
        ifc = Interface(linktype, e)
        for code, val in _options(buf, off + 16, off + blen - 4, e):
            if code == 9 and val:
                resol = _parse_tsresol(val[0])
                if resol is None:  # keep the default (microseconds), say so, read on
                    self.errors.append(
                        (
                            at,
                            f"interface block at byte offset {at}: if_tsresol {val[0]:#04x} is not a usable "
                            "timestamp resolution; its timestamps are read as microseconds",
                        )
                    )
                else:
                    ifc.ts_num, ifc.ts_den = resol
        self.section.append(len(self.interfaces))
        self.interfaces.append(ifc)
        return True


I64_MAX = (1 << 63) - 1


def _ts_to_ns(ts: int, ifc: Interface) -> int:
    """Nanoseconds, clamped to int64 (a corrupt timestamp must not overflow the columns)."""
    return min(ts * ifc.ts_num // ifc.ts_den, I64_MAX)


def _ts_column_to_ns(ts: NDArray[np.uint64], ifc: Interface) -> NDArray[np.int64]:
    """``_ts_to_ns`` over a uint64 column, exactly (so a block's time never depends on whether it was
    walked in a strided run or alone): split so a binary resolution (den = 2^v) does not overflow,
    and the timestamps past int64 (corrupt ones, at a coarse unit) go through Python integers."""
    num, den = ifc.ts_num, ifc.ts_den
    whole, frac = np.divmod(ts, np.uint64(den))
    fits = whole <= np.uint64((I64_MAX - num) // num)
    if (den - 1) * num > I64_MAX:  # frac * num could overflow: every row the exact way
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
    buf: bytes,
    off: int,
    blen: int,
    e: str,
    section: list[int],
    ifcs: list[Interface],
    cols: Columns,
    base: int,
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

        def col(delta: int, at: int = at, cnt: int = cnt) -> NDArray[np.uint32]:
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
