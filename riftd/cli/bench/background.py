"""``--background N`` of the benchmarks: N other CPU-bound programs running beside what is measured.

Each is a process of its own that spins in a loop at the default priority (nice 0, SCHED_OTHER), as a
compile or a game would: what riftd's priorities are meant to share the machine with. Their CPU time
is read back at the end (each one's ``time.process_time``, through a pipe), so a report can show
that they really ran.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing.connection import Connection


def _spin(conn: Connection) -> None:
    """A CPU-bound program: spin until told to stop (a poll every ~1 ms of work), then say how much
    CPU it used."""
    t0 = time.process_time()
    while not conn.poll():
        x = 0
        for i in range(20_000):
            x += i
    conn.send(time.process_time() - t0)


@dataclass
class Background:
    """What the background processes did while they ran."""

    processes: int
    wall_s: float = 0.0
    cpu_s: list[float] | None = None

    def as_dict(self) -> dict[str, object]:
        cpu = self.cpu_s or []
        return {
            "processes": self.processes,
            "wall_s": round(self.wall_s, 2),
            "cpu_s": [round(c, 2) for c in cpu],
            # the share of one core each got: 1.0 = it never waited
            "cpu_share": [round(c / self.wall_s, 2) if self.wall_s > 0 else None for c in cpu],
        }


@contextmanager
def cpu_bound(n: int) -> Iterator[Background]:
    """Run ``n`` CPU-bound processes for the duration of the block (none for n = 0)."""
    if n < 0:
        raise ValueError(f"--background must be >= 0, got {n}")
    ctx = mp.get_context("spawn")
    procs: list[tuple[mp.process.BaseProcess, Connection]] = []
    bg = Background(n)
    t0 = time.monotonic()
    try:
        for _ in range(n):
            ours, theirs = ctx.Pipe()
            child = ctx.Process(target=_spin, args=(theirs,), name="riftd-bench-background", daemon=True)
            child.start()
            theirs.close()
            procs.append((child, ours))
        yield bg
    finally:
        bg.wall_s = time.monotonic() - t0
        cpu: list[float] = []
        for p, conn in procs:
            try:
                conn.send("stop")
                cpu.append(float(conn.recv()) if conn.poll(5.0) else float("nan"))
            except (OSError, EOFError):
                cpu.append(float("nan"))
            p.join(2.0)
            if p.is_alive():
                p.kill()
                p.join(2.0)
            conn.close()
        bg.cpu_s = cpu


def load_average() -> tuple[float, float, float] | None:
    try:
        return os.getloadavg()
    except OSError:
        return None
