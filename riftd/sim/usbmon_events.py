"""The transfers of a synthetic DK2 capture, as usbmon sees a driver reading the headset, and their
writing as a pcapng (``riftd.drivers.usbmon.CaptureWriter``): the IN reports (with duplicates and
malformed packets where asked), the feature GETs a driver makes at open, the keep-alive SETs.
"""

from __future__ import annotations

import os

import numpy as np
from numpy.typing import NDArray

from riftd.drivers.dk2 import codec
from riftd.drivers.usbmon import CaptureWriter

HOST_EPOCH_NS = 1_767_225_600_000_000_000  # 2026-01-01T00:00:00Z: synthetic captures start here
GARBAGE_KINDS = ("wrong_id", "short", "bad_num_samples", "unknown_id", "empty")
#: The feature reports a driver GETs at open, in order (riftd.drivers.dk2.link)
OPEN_GETS = (10, 19, 9, 2, 4, 3, 22, 20, 21)


#: (host ns, order at equal times, kind: "in" / "get" / "set", payload)
Event = tuple[int, int, str, bytes]


def _garbage_packet(kind: str, report: bytes, rng: np.random.Generator) -> bytes:
    base = bytearray(report)
    if kind == "wrong_id":
        return bytes([1]) + bytes(base[1:])  # DK1 id on a 64-byte DK2 layout
    if kind == "short":
        return bytes(base[:23])
    if kind == "bad_num_samples":
        base[3] = 0
        return bytes(base)
    if kind == "unknown_id":
        return bytes([0xEE]) + rng.integers(0, 256, 63, dtype=np.uint8).tobytes()
    return b""


def in_events(
    reports: NDArray[np.uint8],
    host_ns: NDArray[np.int64],
    rng: np.random.Generator,
    duplicates: int,
    garbage: int,
) -> tuple[list[Event], int, dict[str, int]]:
    """The IN transfers: every report, ``duplicates`` of them sent twice, ``garbage`` malformed packets
    (each kind in turn) after randomly chosen ones. Returns (events, duplicates made, garbage by kind)."""
    r = len(reports)
    events: list[Event] = [(int(host_ns[i]), 1, "in", reports[i].tobytes()) for i in range(r)]
    dup_at = sorted(rng.choice(r, size=min(duplicates, r), replace=False).tolist()) if duplicates else []
    for i in dup_at:
        events.append((int(host_ns[i]) + 30_000, 2, "in", reports[i].tobytes()))
    garbage_kinds: dict[str, int] = {}
    at = sorted(rng.choice(r, size=min(garbage, r), replace=False).tolist()) if garbage else []
    for j, i in enumerate(at):
        kind = GARBAGE_KINDS[j % len(GARBAGE_KINDS)]
        pkt = _garbage_packet(kind, reports[i].tobytes(), rng)
        garbage_kinds[kind] = garbage_kinds.get(kind, 0) + 1
        events.append((int(host_ns[i]) + 60_000, 3, "in", pkt))
    return events, len(dup_at), garbage_kinds


def control_events(
    answers: dict[int, bytes], keepalive_s: float | None, t_end_ns: int
) -> tuple[list[Event], int]:
    """The feature GETs a driver makes at open (when ``answers``) and the keep-alive SETs every
    ``keepalive_s`` until ``t_end_ns``. Returns (events, keep-alives sent)."""
    events: list[Event] = []
    t_open = HOST_EPOCH_NS - 80_000_000
    if answers:
        for j, rid in enumerate(OPEN_GETS):
            events.append((t_open + j * 2_000_000, 0, "get", answers[rid]))
    keepalive = codec.encode_report(codec.KeepAliveMux(in_report=11, interval_ms=10_000))
    n_keep = 0
    if keepalive_s:
        t_k = HOST_EPOCH_NS - 10_000_000
        while t_k <= t_end_ns:
            events.append((t_k, 0, "set", keepalive))
            n_keep += 1
            t_k += round(keepalive_s * 1e9)
    return events, n_keep


def write_capture(path: str | os.PathLike[str], events: list[Event], comment: str) -> None:
    with CaptureWriter(path, comment=comment) as w:
        for t, _, kind, payload in sorted(events, key=lambda e: (e[0], e[1])):
            if kind == "in":
                w.write_in(t_ns=t, data=payload)
            elif kind == "get":
                w.write_get(t_ns=t, report_id=payload[0], data=payload)
            else:
                w.write_set(t_ns=t, data=payload)
