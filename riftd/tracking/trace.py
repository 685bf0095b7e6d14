"""Orientation trace: one CSV line per IMU sample, the filter's estimate after that sample.

Used by ``riftd replay CAPTURE --speed 0 --trace trace.csv`` (wired by the daemon) and by the tests and
benchmark. Columns: ``t_device_s,qw,qx,qy,qz``; t_device_s is the sample's device time exactly as the
stream delivers it (as in ``riftd dump``), q is head -> world (recentered frame; see docs/tracking.md).
"""

from __future__ import annotations

import contextlib
import io
import os
from collections.abc import Iterable, Iterator
from typing import Protocol

import numpy as np

from riftd.core.sensor import EndOfStream, SampleBatch, SensorSource
from riftd.tracking.params import FloatArray, SampleArray

HEADER = "t_device_s,qw,qx,qy,qz"
_FMT = "%.6f,%.9f,%.9f,%.9f,%.9f\n"


class OrientationProcessor(Protocol):
    """What a trace needs of a tracker (``riftd.tracking.Tracker.process``): the orientation [N, 4]
    (w, x, y, z) after each of N samples."""

    def process(self, samples: SampleArray) -> FloatArray: ...


class TextSink(Protocol):
    """Where a trace's lines go when it is not a path: an open text file, or anything that writes text."""

    def write(self, text: str, /) -> int: ...


def batches_from(source: SensorSource, timeout_s: float = 0.1) -> Iterator[SampleBatch]:
    """Every batch of an opened source until EndOfStream (None results, i.e. timeouts, are skipped)."""
    while True:
        try:
            b = source.read(timeout_s)
        except EndOfStream:
            return
        if b is not None:
            yield b


def write_trace(
    batches: Iterable[SampleBatch | SampleArray],
    tracker: OrientationProcessor,
    out: str | os.PathLike[str] | TextSink,
) -> int:
    """Feed each batch (a ``SampleBatch`` or SAMPLE_DTYPE samples) to ``tracker`` and write its
    per-sample orientation to ``out`` (a path or a text file object). Returns the number of sample lines
    written."""
    if isinstance(out, str | os.PathLike):
        fh: TextSink = open(out, "w", newline="")
        own = True
    else:
        fh, own = out, False
    rows = 0
    try:
        fh.write(HEADER + "\n")
        for batch in batches:
            samples = batch.samples if isinstance(batch, SampleBatch) else batch
            if len(samples) == 0:
                continue
            q = tracker.process(samples)
            table = np.column_stack([samples["t_device_s"], q]).tolist()
            fh.write("".join(map(_FMT.__mod__, map(tuple, table))))  # ~1.4x np.savetxt
            rows += len(samples)
    finally:
        if own and isinstance(fh, io.TextIOBase):
            with contextlib.suppress(OSError):
                fh.close()
    return rows


def read_trace(path: str | os.PathLike[str]) -> FloatArray:
    """[N, 5] float array of a trace file (header checked)."""
    with open(path) as fh:
        head = fh.readline().strip()
        if head != HEADER:
            raise ValueError(f"{path}: not a riftd trace (header {head!r}, expected {HEADER!r})")
        data: FloatArray = np.loadtxt(fh, delimiter=",", ndmin=2)
    return data.reshape(-1, 5)
