"""``riftd bench fusion`` through the replay path: decode + fusion throughput, and BROAD's motion written
as a 1 kHz DK2 capture and replayed through the decoder, stream, replay source and tracker."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from riftd.cli.bench.fusion_estimators import F64, progress
from riftd.core import quat
from riftd.core.sensor import STANDARD_GRAVITY
from riftd.tracking import Tracker
from riftd.tracking import evaluation as ev


def bench_throughput(seconds: float, repeats: int = 3) -> dict[str, Any]:
    """Replay path as fast as possible: capture decode (ReplaySource, speed 0) + fusion, 6D and 9D.
    Best of ``repeats`` (the machine is shared; the best run is the least disturbed one)."""
    from riftd.drivers.dk2.replay import ReplaySource
    from riftd.sim import dk2_capture as synth
    from riftd.tracking.trace import batches_from, write_trace

    def replay_once(cap: Path, mode: str, trace: bool) -> tuple[int, float, float]:
        src = ReplaySource(cap, speed=0)
        src.open()
        trk = Tracker(mode, device=src.device)
        n, t_fuse = 0, 0.0
        w0 = time.perf_counter()
        if trace:
            n = write_trace(batches_from(src), trk, os.devnull)
        else:
            for b in batches_from(src):
                f0 = time.perf_counter()
                trk.update(b.samples)
                t_fuse += time.perf_counter() - f0
                n += len(b)
        wall = time.perf_counter() - w0
        src.close()
        return n, wall, t_fuse

    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as d:
        cap = Path(d) / "bench.pcapng"
        synth.synth_capture(cap, "demo", seconds, seed=2)
        replay_once(cap, "6d", False)  # warm-up: imports, page cache
        for mode in ("6d", "9d"):
            runs = [replay_once(cap, mode, False) for _ in range(repeats)]
            n = runs[0][0]
            wall = min(r[1] for r in runs)
            fuse = min(r[2] for r in runs)
            trace = min(replay_once(cap, mode, True)[1] for _ in range(repeats))
            out[mode] = {
                "samples": n,
                "decode_plus_fusion_samples_per_s": n / wall,
                "fusion_only_samples_per_s": n / fuse if fuse > 0 else None,
                "with_trace_csv_samples_per_s": n / trace,
            }
            progress(
                f"throughput {mode}: decode+fusion {n / wall:,.0f} samples/s, "
                f"fusion alone {n / fuse:,.0f}/s, with CSV trace {n / trace:,.0f}/s"
            )
    return out


def broad_to_capture(
    trial: ev.Trial, path: Path, rate_hz: float = 1000.0, clip_g: float | None = None
) -> dict[str, F64]:
    """Write BROAD's IMU motion as a DK2 usbmon capture at 1 kHz (head mounting, 1e-4 report units,
    one sample per report) and return the truth on that 1 kHz grid: {t, q_enu_sensor, movement}.

    ``clip_g``: the accelerometer saturates at +-clip_g g before it is quantised, as the MPU-6500's ADC
    does at its full scale; where that is one of the DK2's ramps (2, 4, 8, 16 g) the capture's Range
    report (id 4) states it, as the firmware would.

    The resampling interpolates gyro/acc/mag linearly and slerps the optical truth (NaN where either
    neighbour is untracked). This is riftd's own version of the "independently generated capture of
    real BROAD motion" check: the decoder, stream, replay and tracker all run as in ``riftd replay``."""
    from riftd.drivers.dk2 import codec
    from riftd.drivers.usbmon import CaptureWriter
    from riftd.sim.dk2_reports import pack_tracker_reports
    from riftd.sim.usbmon_events import HOST_EPOCH_NS

    t_src = np.arange(len(trial)) / trial.rate_hz
    n = int(t_src[-1] * rate_hz)
    t = np.arange(n) / rate_hz
    head = ev.to_head_samples(trial)

    def interp(x: F64, at: F64) -> F64:
        return np.stack([np.interp(at, t_src, x[:, k]) for k in range(3)], axis=-1)

    # A gyro sample is integrated over the interval before it (VQF, LibOVR), so it stands for the rate
    # half a sample earlier: 1.75 ms in BROAD, 0.5 ms at 1 kHz. Resampling without this shift delays the
    # motion by 1.25 ms, which alone costs ~0.4° of inclination RMSE on the fast trials (measured).
    shift = 0.5 * (1.0 / trial.rate_hz - 1.0 / rate_hz)
    gyr = interp(head["gyro"], np.minimum(t + shift, t_src[-1]))
    acc, mag = interp(head["accel"], t), interp(head["mag"], t)
    if clip_g is not None:
        acc = np.clip(acc, -clip_g * STANDARD_GRAVITY, clip_g * STANDARD_GRAVITY)
    k = np.minimum(np.searchsorted(t_src, t, side="right") - 1, len(t_src) - 2)
    u = (t - t_src[k]) / (t_src[k + 1] - t_src[k])
    q_ref = quat.slerp(trial.q_ref[k], trial.q_ref[k + 1], u)
    q_ref[~(np.all(np.isfinite(trial.q_ref[k]), 1) & np.all(np.isfinite(trial.q_ref[k + 1]), 1))] = np.nan
    movement = trial.movement[k] & trial.movement[k + 1]
    slot = np.zeros((n, 2, 3), np.int64)
    lim = (1 << 20) - 1
    fields = {
        "num_samples": np.ones(n, np.int64),
        "sample_count": np.arange(n) & 0xFFFF,
        "temperature": np.full(n, 3000),
        "timestamp": (1_000_000 + np.arange(n) * 1000) & 0xFFFFFFFF,
        "accel": slot.copy(),
        "gyro": slot.copy(),
        "mag": np.clip(np.rint(mag * 1e4), -32768, 32767).astype(np.int64),
    }
    fields["accel"][:, 0] = np.clip(np.rint(acc * 1e4), -lim - 1, lim)
    fields["gyro"][:, 0] = np.clip(np.rint(gyr * 1e4), -lim - 1, lim)
    reports = pack_tracker_reports(fields)
    with CaptureWriter(path, comment=f"BROAD {trial.name} resampled to 1 kHz ({ev.BROAD_ATTRIBUTION})") as w:
        w.write_get(t_ns=HOST_EPOCH_NS - 1_000_000, report_id=2, data=codec.encode_report(codec.Config()))
        if clip_g is not None and clip_g in (2, 4, 8, 16):
            rng = codec.encode_report(codec.Range(accel_range_g=int(clip_g)))
            w.write_get(t_ns=HOST_EPOCH_NS - 900_000, report_id=4, data=rng)
        for i in range(n):
            w.write_in(t_ns=HOST_EPOCH_NS + i * 1_000_000 + 350_000, data=reports[i].tobytes())
    return {"t": t, "q_ref": q_ref, "movement": movement}


def bench_broad_capture(broad_dir: Path, max_samples: int | None) -> dict[str, Any]:
    """Each BROAD trial as a 1 kHz DK2 capture -> ReplaySource -> Tracker (6D and 9D) -> trace."""
    from riftd.drivers.dk2.replay import ReplaySource
    from riftd.tracking.trace import batches_from, read_trace, write_trace

    res: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as d:
        for name in ev.BROAD_TRIALS:
            path = broad_dir / f"{name}.hdf5"
            if not path.exists():
                continue
            trial = ev.load_broad(path)
            if max_samples:
                trial = trial.head(max_samples)
            cap = Path(d) / f"{name}.pcapng"
            truth = broad_to_capture(trial, cap)
            res[name] = {}
            for mode in ("6d", "9d"):
                src = ReplaySource(cap, speed=0)
                src.open()
                trace = Path(d) / f"{name}_{mode}.csv"
                write_trace(batches_from(src), Tracker(mode, device=src.device), trace)
                src.close()
                data = read_trace(trace)
                idx = np.rint(data[:, 0] * 1000).astype(int)
                q = ev.enu_sensor_from_world_head(data[:, 1:])
                err = ev.broad_errors(q, truth["q_ref"][idx], truth["movement"][idx], remove_heading=True)
                res[name][mode] = err
                progress(
                    f"BROAD-as-DK2-capture {name[:2]} {mode}: incl {err['inclination']:.2f}°, "
                    f"heading after offset {err['heading']:.2f}°, total {err['total']:.2f}°"
                )
    return res
