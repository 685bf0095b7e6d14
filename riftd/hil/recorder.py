"""What a HIL run leaves in RUN_DIR, written as it happens so a run that stops early keeps what it had.

    run.json        what was run: profile, rig, headset, simulation parameters, clock offsets, outcome
    dk2.pcapng      the headset's IN reports and feature transfers (as `riftd record`)
    rig.csv         t_host, yaw, pitch, roll, state: every position the rig reported
    commands.csv    t_host, yaw, pitch, roll, rate_dps, t_plan_start, t_plan_end, step: every move sent, when
                    the schedule had it start and end, and its step's index
    segments.json   [{index, name, kind, t_start, t_end}] host times of each profile step
    frames.jsonl    one line per presented frame: index, frame_id, t_present, t_sample_device, t_sample_host, white
    probe.npz       t_probe_s, level, block_t_host, block_t_probe (the light probe's stream)

All host times share one clock: ``time.monotonic()``, or the clock of the bench's headset side
(``riftd.hil.bench.HeadsetSide.clock``: a simulated bench runs behind real time).
``riftd hil --replay RUN_DIR`` recomputes the report from these files.
"""

from __future__ import annotations

import csv
import json
import math
import threading
from pathlib import Path

import numpy as np

from riftd.drivers.probe import ProbeBlock
from riftd.drivers.rig import RigStatus


class RunRecorder:
    def __init__(self, out: Path):
        self.out = out
        out.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._rig = (out / "rig.csv").open("w", newline="", buffering=1)
        self._rig_csv = csv.writer(self._rig)
        self._rig_csv.writerow(["t_host", "yaw", "pitch", "roll", "state"])
        self._cmd = (out / "commands.csv").open("w", newline="", buffering=1)
        self._cmd_csv = csv.writer(self._cmd)
        self._cmd_csv.writerow(
            ["t_host", "yaw", "pitch", "roll", "rate_dps", "t_plan_start", "t_plan_end", "step"]
        )
        self._frames = (out / "frames.jsonl").open("w", buffering=1)
        self.segments: list[dict[str, object]] = []
        self.probe_blocks: list[ProbeBlock] = []
        self.rig_rows = 0
        #: (planned start, planned end, target, step) per leg sent, and (t, pos) per rig report: the
        #: following check at the end of a run reads them (``riftd.hil.following``)
        self.legs: list[tuple[float, float, tuple[float, float, float], int]] = []
        self.rig_t: list[float] = []
        self.rig_pos: list[tuple[float, float, float]] = []
        self.last_command_t = -math.inf
        self.frame_rows = 0
        self.meta: dict[str, object] = {}
        self._closed = False

    def rig_status(self, st: RigStatus) -> None:
        with self._lock:
            if self._closed:
                return
            self._rig_csv.writerow([f"{st.t_host:.6f}", *(f"{v:.4f}" for v in st.pos), st.state])
            self.rig_rows += 1
            self.rig_t.append(st.t_host)
            self.rig_pos.append(st.pos)

    def rig_track(self) -> tuple[np.ndarray, np.ndarray]:
        """The rig's reports so far: host times [N] and positions [N, 3] (deg)."""
        with self._lock:
            return np.array(self.rig_t, float), np.array(self.rig_pos, float).reshape(-1, 3)

    def command(
        self,
        t: float,
        target: tuple[float, float, float],
        rate: float,
        plan: tuple[float, float] = (math.nan, math.nan),
        step: int = 0,
    ) -> None:
        """One move sent at ``t``; ``plan``: when the schedule had it start and end."""
        with self._lock:
            self.last_command_t = t
            self.legs.append((plan[0], plan[1], target, step))
            if not self._closed:
                self._cmd_csv.writerow(
                    [
                        f"{t:.6f}",
                        *(f"{v:.4f}" for v in target),
                        f"{rate:.3f}",
                        f"{plan[0]:.6f}",
                        f"{plan[1]:.6f}",
                        step,
                    ]
                )

    def frame(self, row: dict[str, object]) -> None:
        with self._lock:
            if not self._closed:
                self._frames.write(json.dumps(row) + "\n")
                self.frame_rows += 1

    def segment(self, row: dict[str, object]) -> None:
        with self._lock:
            self.segments.append(row)
            (self.out / "segments.json").write_text(json.dumps(self.segments, indent=1))

    def segment_update(self) -> None:
        with self._lock:
            (self.out / "segments.json").write_text(json.dumps(self.segments, indent=1))

    def probe(self, blocks: list[ProbeBlock]) -> None:
        with self._lock:
            self.probe_blocks.extend(blocks)

    def write_meta(self) -> None:
        (self.out / "run.json").write_text(json.dumps(self.meta, indent=1, default=str))

    def close(self) -> None:
        with self._lock:
            self._closed = True
            for f in (self._rig, self._cmd, self._frames):
                f.close()
            (self.out / "segments.json").write_text(json.dumps(self.segments, indent=1))
            if self.probe_blocks:
                b = self.probe_blocks
                np.savez_compressed(
                    self.out / "probe.npz",
                    t_probe_s=np.concatenate([x.t_probe_s for x in b]),
                    level=np.concatenate([x.levels for x in b]),
                    block_t_host=np.array([x.t_host_s for x in b]),
                    block_t_probe=np.array([x.t_probe_s[-1] for x in b]),
                )
        self.write_meta()
