"""The field codecs DK2 report layouts are built from: each knows its byte size, how to read a value at
an offset and how to write one back (docs/dk2-protocol.md §2.2 for the packed triplets, §3.3 for the
calibration matrix; integers little-endian).

Floats derived from integers are ``(raw - bias) / scale`` and encode back as ``round(value * scale) +
bias``, which recovers the integer exactly (the float error is far below half a unit).
"""

from __future__ import annotations

import copy
import numbers
import struct
from collections.abc import Iterable
from typing import ClassVar, Protocol, Self, overload

__all__ = [
    "CENTI",
    "MICRO_U16",
    "MICRO_U32",
    "S16",
    "TENTH_MILLI_S16",
    "TRIPLET",
    "U8",
    "U16",
    "U32",
    "Bytes",
    "CalMatrix",
    "FieldCodec",
    "Flag",
    "Flags",
    "Int",
    "Layout",
    "Mat3",
    "ReportBase",
    "Seq",
    "Text",
    "Triplet",
    "Vec3",
    "pack21",
    "unpack21",
]

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]

_TRIPLET_MIN, _TRIPLET_MAX = -(1 << 20), (1 << 20) - 1
_CAL_SCALE = (1 << 20) - 1  # Calibrate matrix element scale S (§3.3)


def unpack21(b: bytes) -> tuple[int, int, int]:
    """Three signed 21-bit integers from 8 bytes packed MSB-first (the last bit is unused)."""
    w = int.from_bytes(b[:8], "big")
    x, y, z = (w >> 43) & 0x1FFFFF, (w >> 22) & 0x1FFFFF, (w >> 1) & 0x1FFFFF
    return (
        x - (1 << 21) if x & (1 << 20) else x,
        y - (1 << 21) if y & (1 << 20) else y,
        z - (1 << 21) if z & (1 << 20) else z,
    )


def pack21(x: int, y: int, z: int) -> bytes:
    """Inverse of :func:`unpack21`; raises ValueError for values outside the 21-bit range."""
    for v in (x, y, z):
        if not _TRIPLET_MIN <= v <= _TRIPLET_MAX:
            raise ValueError(f"{v} does not fit a signed 21-bit field")
    w = (x & 0x1FFFFF) << 43 | (y & 0x1FFFFF) << 22 | (z & 0x1FFFFF) << 1
    return w.to_bytes(8, "big")


class FieldCodec(Protocol):
    """One field of a report layout. ``encode_into`` raises ValueError, TypeError, OverflowError or
    struct.error for a value the field cannot hold."""

    @property
    def size(self) -> int: ...

    def decode(self, buf: bytes | bytearray | memoryview, off: int) -> object: ...
    def encode_into(self, buf: bytearray, off: int, value: object) -> None: ...


#: A report's layout: (field name, byte offset, codec) rows covering every byte after the ID.
Layout = tuple[tuple[str, int, FieldCodec], ...]


def _number(value: object) -> int | float:
    """A field value as a Python number (numpy scalars included)."""
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        return float(value)
    raise TypeError(f"expected a number, got {type(value).__name__}")


def _sequence(value: object) -> tuple[object, ...]:
    """A field value's items (tuples, lists, numpy rows)."""
    if isinstance(value, Iterable) and not isinstance(value, str | bytes | bytearray):
        return tuple(value)
    raise TypeError(f"expected a sequence, got {type(value).__name__}")


class Int:
    """Little-endian integer; with ``scale`` the value is the float ``(raw - bias) / scale``."""

    def __init__(self, fmt: str, scale: float | None = None, bias: int = 0):
        self.st = struct.Struct("<" + fmt)
        self.size = self.st.size
        self.scale, self.bias = scale, bias

    def decode(self, buf: bytes | bytearray | memoryview, off: int) -> int | float:
        raw: int = self.st.unpack_from(buf, off)[0]
        return raw if self.scale is None else (raw - self.bias) / self.scale

    def encode_into(self, buf: bytearray, off: int, value: object) -> None:
        v = _number(value)
        raw = int(v) if self.scale is None else round(v * self.scale) + self.bias
        self.st.pack_into(buf, off, raw)


class Triplet:
    """Packed 21-bit (x, y, z); values are ``raw / scale``."""

    size = 8

    def __init__(self, scale: float):
        self.scale = scale

    def decode(self, buf: bytes | bytearray | memoryview, off: int) -> Vec3:
        x, y, z = unpack21(bytes(buf[off : off + 8]))
        return (x / self.scale, y / self.scale, z / self.scale)

    def encode_into(self, buf: bytearray, off: int, value: object) -> None:
        x, y, z = (round(_number(v) * self.scale) for v in _sequence(value))
        buf[off : off + 8] = pack21(x, y, z)


class CalMatrix:
    """Calibrate 3x3 matrix: three packed rows, m_ii = 1 + v/S and m_ij = v/S (§3.3)."""

    size = 24

    def decode(self, buf: bytes | bytearray | memoryview, off: int) -> Mat3:
        def row(i: int) -> Vec3:
            v = unpack21(bytes(buf[off + 8 * i : off + 8 * i + 8]))
            x, y, z = ((1.0 if i == j else 0.0) + v[j] / _CAL_SCALE for j in range(3))
            return (x, y, z)

        return (row(0), row(1), row(2))

    def encode_into(self, buf: bytearray, off: int, value: object) -> None:
        for i, row in enumerate(_sequence(value)):
            cells = _sequence(row)
            x, y, z = (round((_number(cells[j]) - (1.0 if i == j else 0.0)) * _CAL_SCALE) for j in range(3))
            buf[off + 8 * i : off + 8 * i + 8] = pack21(x, y, z)


class Seq:
    """``count`` copies of an inner codec, ``stride`` bytes apart; the value is a tuple."""

    def __init__(self, inner: FieldCodec, count: int, stride: int | None = None):
        self.inner, self.count = inner, count
        self.stride = inner.size if stride is None else stride
        self.size = self.stride * (count - 1) + inner.size

    def decode(self, buf: bytes | bytearray | memoryview, off: int) -> tuple[object, ...]:
        return tuple(self.inner.decode(buf, off + k * self.stride) for k in range(self.count))

    def encode_into(self, buf: bytearray, off: int, value: object) -> None:
        values = _sequence(value)
        if len(values) != self.count:
            raise ValueError(f"expected {self.count} values, got {len(values)}")
        for k, v in enumerate(values):
            self.inner.encode_into(buf, off + k * self.stride, v)


class Bytes:
    def __init__(self, size: int):
        self.size = size

    def decode(self, buf: bytes | bytearray | memoryview, off: int) -> bytes | str:  # str in Text
        return bytes(buf[off : off + self.size])

    def encode_into(self, buf: bytearray, off: int, value: object) -> None:
        if not isinstance(value, bytes | bytearray | memoryview):
            raise TypeError(f"expected bytes, got {type(value).__name__}")
        if len(value) != self.size:
            raise ValueError(f"expected {self.size} bytes, got {len(value)}")
        buf[off : off + self.size] = value


class Text(Bytes):
    """Fixed-size text; latin-1 maps every byte to one character, so any content round-trips."""

    def decode(self, buf: bytes | bytearray | memoryview, off: int) -> str:
        return bytes(buf[off : off + self.size]).decode("latin-1")

    def encode_into(self, buf: bytearray, off: int, value: object) -> None:
        if not isinstance(value, str):
            raise TypeError(f"expected text, got {type(value).__name__}")
        super().encode_into(buf, off, value.encode("latin-1"))


U8, U16, S16, U32 = Int("B"), Int("H"), Int("h"), Int("I")
CENTI = Int("h", 100.0)  # 0.01 degC
TENTH_MILLI_S16 = Int("h", 1e4)  # 1e-4 SI units (gauss)
MICRO_U16, MICRO_U32 = Int("H", 1e6), Int("I", 1e6)  # microseconds or micrometres -> SI
TRIPLET = Triplet(1e4)  # 1e-4 m/s^2 or 1e-4 rad/s


class ReportBase:
    """What every report dataclass declares: its ID byte and its layout."""

    REPORT_ID: ClassVar[int]
    LAYOUT: ClassVar[Layout]


class Flags(ReportBase):
    """A report with a ``flags`` word whose bits are :class:`Flag` views."""

    flags: int

    def with_flags(self, **bits: bool) -> Self:
        """A copy with the named flag bits set or cleared, e.g. ``display.with_flags(read_pixel=True)``."""
        flags = self.flags
        for name, on in bits.items():
            flag = getattr(type(self), name, None)
            if not isinstance(flag, Flag):
                raise AttributeError(f"{type(self).__name__} has no flag {name!r}")
            flags = flags | (1 << flag.bit) if on else flags & ~(1 << flag.bit)
        new = copy.copy(self)
        object.__setattr__(new, "flags", flags)  # the reports are frozen dataclasses
        return new


class Flag:
    """A bool view of one bit of a report's ``flags`` field (not a dataclass field: no annotation)."""

    def __init__(self, bit: int):
        self.bit = bit
        self.__doc__ = f"flags bit {bit}"

    @overload
    def __get__(self, obj: None, owner: type[Flags]) -> Flag: ...
    @overload
    def __get__(self, obj: Flags, owner: type[Flags]) -> bool: ...
    def __get__(self, obj: Flags | None, owner: type[Flags]) -> Flag | bool:
        if obj is None:
            return self
        return bool(obj.flags >> self.bit & 1)
