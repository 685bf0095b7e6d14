"""Synthetic DK2 captures from known head motion, with ground truth (tests, demo, benchmarks).

Three steps: the motion's truth per 1 kHz sample (``riftd.sim.head_motion``); the measurement, packed
into report-11 IN reports the way the firmware does it (docs/dk2-protocol.md section 2: bias, noise,
range clipping and 1e-4 quantisation; NumSamples 1 normally, 2 when the host misses a poll, an averaged
first slot after a USB stall (NumSamples > 2, with the 254-sample cap); ``riftd.sim.dk2_reports`` packs
the bytes); and the capture: those reports, the feature GETs a driver makes at open and the keep-alive
SETs, written as a usbmon pcapng (``riftd.sim.usbmon_events``). ``SynthResult.encoded`` holds, per
sample row a decoder should produce, the exact integers encoded.

Regenerate the bundled demo capture with ``python -m riftd.sim.dk2_capture riftd/data/demo.pcapng``.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from riftd.drivers.dk2 import codec
from riftd.sim.dk2_reports import pack_tracker_reports
from riftd.sim.head_motion import (
    MOTIONS,
    ImuMotion,
    Motion,
    imu_motion,
)
from riftd.sim.usbmon_events import HOST_EPOCH_NS, control_events, in_events, write_capture

I64 = NDArray[np.int64]

MAG_RATE_HZ = 80.0  # LIS3MDL output data rate in the DK2 FW (docs/dk2-protocol.md 2.1)
TRIPLET_MAX = (1 << 20) - 1
CROCKFORD = "0123456789ABCDEFGHJKMNPQRSTVWXYZ"
DEMO_ARGS: dict[str, Any] = {"motion": "demo", "seconds": 10.0, "seed": 1}
DEFAULT_RANGE = (
    codec.Range()
)  # DK2 firmware defaults: +-4 g, +-2000 deg/s, +-4 gauss (docs/dk2-protocol.md 3.4)
#: synth_capture arguments that put every capture-level extreme case into one 13 s "extreme" capture:
#: a 2 s USB stall (the 254-sample cap strikes, the next report is averaged), the 32-bit us timestamp
#: and the 16-bit sample counter wrapping inside, duplicated reports, garbage packets of each kind,
#: missed polls (NumSamples 2), and an 8 g accelerometer ramp (set in the Range report) so the catch
#: is measured in range while free fall reads ~0.
EXTREME_ARGS: dict[str, Any] = {
    "motion": "extreme",
    "seconds": 13.0,
    "seed": 3,
    "stalls": ((8.0, 2.0),),
    "timestamp_start_us": (1 << 32) - 2_500_000,
    "sample_count_start": 65536 - 5000,
    "duplicates": 25,
    "garbage": 25,
    "double_every": 13,
    "accel_range_g": 8,
}

#: One row per sample a decoder should output, with the exact integers that were encoded.
ENCODED_DTYPE = np.dtype(
    [
        ("report", "i8"),  # index among the valid (non-duplicate, non-garbage) IN reports
        ("slot", "u1"),
        ("averaged", "?"),
        ("num_samples", "i4"),
        ("sample_index", "i8"),  # device sample index since the start (newest represented sample for slot 1)
        ("sample_count", "i8"),  # unwrapped counter (first_count + sample_index) of the slot's sample
        ("first_sample_index", "i8"),  # index of the report's first sample
        ("t_device_s", "f8"),  # device time of the slot's sample (unwrapped, since the first sample)
        ("t_host_ns", "i8"),
        ("accel", "i4", (3,)),
        ("gyro", "i4", (3,)),
        ("mag", "i4", (3,)),
        ("temperature", "i4"),  # 0.01 degC
    ]
)


@dataclass
class SynthResult:
    """What was written: ground truth per device sample and the encoded rows per decoded sample."""

    path: Path | None
    truth: ImuMotion
    encoded: NDArray[np.void]  # ENCODED_DTYPE
    reports: int  # valid IN reports written (without duplicates and garbage)
    duplicates: int
    garbage: int
    garbage_kinds: dict[str, int]
    stall_reports: list[int]  # indices of reports with NumSamples > 2
    dropped_by_cap: int  # samples the 254-sample cap threw away
    cap_events: int  # times the cap struck (each a counter gap)
    features: dict[int, bytes]  # feature GET answers written (Range, id 4, holds the ranges clipped at)
    keepalives: int
    serial: str
    uuid: str
    timestamp_start_us: int
    sample_count_start: int
    host_epoch_ns: int
    clipped: int = 0  # values beyond the report's 21-bit triplet (clipped there too)
    report_bytes: NDArray[np.uint8] | None = None  # uint8 [R, 64] of the valid reports, in order
    extra: dict[str, object] = field(default_factory=dict)
    #: per device sample: some gyro / accel axis sat at the sensor's range limit (None: no range applied)
    gyro_clipped: NDArray[np.bool_] | None = None
    accel_clipped: NDArray[np.bool_] | None = None

    @property
    def samples(self) -> int:
        return len(self.encoded)

    @property
    def gyro_clipped_samples(self) -> int:
        return 0 if self.gyro_clipped is None else int(self.gyro_clipped.sum())

    @property
    def accel_clipped_samples(self) -> int:
        return 0 if self.accel_clipped is None else int(self.accel_clipped.sum())


# ---------------------------------------------------------------------------------------------------
# The measurement: what the sensors read, in the report's integer units


@dataclass
class _Measured:
    """Per device sample [N]: accel and gyro [N, 3] in 1e-4 units (clipped to the 21-bit triplet), mag
    [N, 3] in 1e-4 gauss, temperature in 0.01 degC; and what clipping struck."""

    accel: I64
    gyro: I64
    mag: I64
    temperature: I64
    sensor_range: codec.Range
    clipped: int
    gyro_clipped: NDArray[np.bool_] | None
    accel_clipped: NDArray[np.bool_] | None


def _measure(
    truth: ImuMotion,
    seconds: float,
    rng: np.random.Generator,
    noise: bool,
    gyro_bias: tuple[float, float, float],
    gyro_range_dps: int | None,
    accel_range_g: int | None,
) -> _Measured:
    """Truth + bias + white noise, clipped at the sensor's range and quantised to the report units."""
    n = len(truth)
    gyro_m = truth.omega + np.asarray(gyro_bias) + (rng.normal(0, 0.004, (n, 3)) if noise else 0)
    accel_m = truth.accel + (rng.normal(0, 0.015, (n, 3)) if noise else 0)
    sensor_range = codec.Range(
        accel_range_g=DEFAULT_RANGE.accel_range_g if accel_range_g is None else int(accel_range_g),
        gyro_range_dps=DEFAULT_RANGE.gyro_range_dps if gyro_range_dps is None else int(gyro_range_dps),
    )
    gyro_clip = accel_clip = None
    if gyro_range_dps is not None:
        lim = sensor_range.gyro_range_rad_s
        gyro_clip = np.any(np.abs(gyro_m) >= lim, axis=1)
        gyro_m = np.clip(gyro_m, -lim, lim)  # a no-op (same floats) where the motion stays in range
    if accel_range_g is not None:
        lim = sensor_range.accel_range_m_s2
        accel_clip = np.any(np.abs(accel_m) >= lim, axis=1)
        accel_m = np.clip(accel_m, -lim, lim)
    mag_idx = np.floor(truth.t * MAG_RATE_HZ).astype(np.int64)
    first_of_mag = np.searchsorted(mag_idx, mag_idx)  # the sample that started each 80 Hz mag period
    mag_m = truth.mag[first_of_mag] + (rng.normal(0, 0.0015, (n, 3))[first_of_mag] if noise else 0)
    temp_m = 28.0 + 0.4 * truth.t / max(seconds, 1e-9) + (rng.normal(0, 0.01, n) if noise else 0)
    q_acc = np.rint(accel_m * 1e4).astype(np.int64)
    q_gyr = np.rint(gyro_m * 1e4).astype(np.int64)
    clipped = int((np.abs(q_acc) > TRIPLET_MAX).sum() + (np.abs(q_gyr) > TRIPLET_MAX).sum())
    return _Measured(
        accel=np.clip(q_acc, -TRIPLET_MAX - 1, TRIPLET_MAX),
        gyro=np.clip(q_gyr, -TRIPLET_MAX - 1, TRIPLET_MAX),
        mag=np.clip(np.rint(mag_m * 1e4), -32768, 32767).astype(np.int64),
        temperature=np.rint(temp_m * 100).astype(np.int64),
        sensor_range=sensor_range,
        clipped=clipped,
        gyro_clipped=gyro_clip,
        accel_clipped=accel_clip,
    )


# ---------------------------------------------------------------------------------------------------
# The reports: which samples each carries, and their fields


@dataclass
class _Polls:
    """The samples each IN report carries (``groups``, in order) and what the firmware's cap dropped."""

    groups: list[list[int]]
    dropped_by_cap: int
    cap_events: int


def _poll_schedule(
    t: NDArray[np.float64], stalls: tuple[tuple[float, float], ...], double_every: int
) -> _Polls:
    """A report after every sample unless stalled (USB polls stop) or a poll is missed (every
    ``double_every``-th); the firmware holds at most ``codec.MAX_NUM_SAMPLES`` pending samples: when a
    sample arrives with 254 pending, it discards the average of the first 253, keeps the newest
    unaveraged one and adds the new one, the report's SampleCount then being that kept sample's
    (firmware in_report.c ``in_report_update_mpu``: num_samples = 1, count = mpu->count - 1)."""
    n = len(t)
    stalled = np.zeros(n, bool)
    for start, dur in stalls:
        stalled[(t >= start) & (t < start + dur)] = True
    groups: list[list[int]] = []
    pending: list[int] = []
    dropped_by_cap = cap_events = 0
    for k in range(n):
        if len(pending) >= codec.MAX_NUM_SAMPLES:  # FW cap: the average goes, the last sample stays
            dropped_by_cap += len(pending) - 1
            cap_events += 1
            pending = pending[-1:]
        pending.append(k)
        missed = double_every and (k % double_every == double_every - 1) and len(pending) == 1
        if not stalled[k] and not missed:
            groups.append(pending)
            pending = []
    if pending:
        groups.append(pending)
    return _Polls(groups, dropped_by_cap, cap_events)


@dataclass
class _Reports:
    """The valid IN reports: their bytes [R, 64], slot values [R, 2, 3] as encoded, and the device time
    (us, unwrapped) of each report's newest sample and of every sample."""

    fields: dict[str, I64]
    acc: I64
    gyr: I64
    t_last_us: I64
    ts_us: I64
    many: I64  # indices of the reports with NumSamples > 2

    @property
    def count(self) -> int:
        return len(self.t_last_us)


def _fw_average(accel: I64, gyro: I64) -> tuple[I64, I64]:
    """The firmware's averaged slot of [n, 3] samples (in_report.c ``in_report_compute_average``): the
    accel sum is int32 and divided as integers (C truncates toward zero); the gyro is float, summed in
    float32 one sample at a time, divided by n as float and packed with ``lroundf`` (report_helper.h
    ``OFFSET_TO_INT``), which rounds half away from zero."""
    n = len(accel)
    s = accel.sum(0)
    acc: I64 = np.sign(s) * (np.abs(s) // n)
    g = np.cumsum(gyro.astype(np.float32), axis=0, dtype=np.float32)[-1] / np.float32(n)
    gyr: I64 = (np.sign(g) * np.floor(np.abs(g).astype(np.float64) + 0.5)).astype(np.int64)
    return acc, gyr


def _report_fields(polls: _Polls, m: _Measured, timestamp_start_us: int, sample_count_start: int) -> _Reports:
    groups = polls.groups
    r = len(groups)
    ts_us = timestamp_start_us + np.arange(len(m.temperature), dtype=np.int64) * 1000  # sample k, unwrapped
    first = np.array([g[0] for g in groups], np.int64)
    last = np.array([g[-1] for g in groups], np.int64)
    nums = np.array([len(g) for g in groups], np.int64)
    acc = np.zeros((r, 2, 3), np.int64)
    gyr = np.zeros((r, 2, 3), np.int64)
    acc[:, 0], gyr[:, 0] = m.accel[first], m.gyro[first]
    two = nums == 2
    acc[two, 1], gyr[two, 1] = m.accel[last[two]], m.gyro[last[two]]
    many = np.nonzero(nums > 2)[0]
    for i in many.tolist():
        g = groups[i]
        acc[i, 0], gyr[i, 0] = _fw_average(m.accel[g[:-1]], m.gyro[g[:-1]])
        acc[i, 1], gyr[i, 1] = m.accel[g[-1]], m.gyro[g[-1]]
    # Display vsync at 75 Hz and camera exposures at 60 Hz, on the device clock.
    t_last_us = ts_us[last]
    frame_n = (t_last_us - timestamp_start_us) * 75 // 1_000_000
    track_n = (t_last_us - timestamp_start_us) * 60 // 1_000_000
    fields = {
        "command_id": np.zeros(r, np.int64),
        "num_samples": nums,
        "sample_count": (sample_count_start + first) & 0xFFFF,
        "temperature": m.temperature[last],
        "timestamp": t_last_us & 0xFFFFFFFF,
        "accel": acc,
        "gyro": gyr,
        "mag": m.mag[last],
        "frame_count": (100 + frame_n) & 0xFFFF,
        "frame_timestamp": (timestamp_start_us + frame_n * 1_000_000 // 75) & 0xFFFFFFFF,
        "frame_id": frame_n & 0xFF,
        "tracking_pattern": track_n % 10,
        "tracking_count": (7 + track_n) & 0xFFFF,
        "tracking_timestamp": (timestamp_start_us + track_n * 1_000_000 // 60) & 0xFFFFFFFF,
    }
    return _Reports(fields, acc, gyr, t_last_us, ts_us, many)


def _arrivals(
    reps: _Reports, rng: np.random.Generator, noise: bool, host_latency_us: float, timestamp_start_us: int
) -> I64:
    """Host arrival (ns) of each report: its newest sample plus the USB and driver latency (with a
    uniform 0-150 us jitter), never out of order."""
    r = reps.count
    jitter = rng.uniform(0, 150, r) if noise else np.zeros(r)
    host_ns = (
        HOST_EPOCH_NS
        + (reps.t_last_us - timestamp_start_us) * 1000
        + np.rint((host_latency_us + jitter) * 1000).astype(np.int64)
    )
    out: I64 = np.maximum.accumulate(host_ns)
    return out


def _encoded_rows(
    polls: _Polls,
    reps: _Reports,
    m: _Measured,
    host_ns: I64,
    timestamp_start_us: int,
    sample_count_start: int,
) -> NDArray[np.void]:
    """One ENCODED_DTYPE row per slot that holds a sample, as a decoder should output it."""
    rows = []
    for i, g in enumerate(polls.groups):
        slots = [(0, g[0], False)] if len(g) == 1 else [(0, g[0], len(g) > 2), (1, g[-1], False)]
        for slot, k, avg in slots:
            rows.append(
                (
                    i,
                    slot,
                    avg,
                    len(g),
                    k,
                    sample_count_start + k,
                    g[0],
                    (reps.ts_us[k] - timestamp_start_us) * 1e-6,
                    host_ns[i],
                    reps.acc[i, slot],
                    reps.gyr[i, slot],
                    m.mag[g[-1]],
                    m.temperature[g[-1]],
                )
            )
    return np.array(rows, ENCODED_DTYPE) if rows else np.zeros(0, ENCODED_DTYPE)


def _uuid(rng: np.random.Generator) -> str:
    return "".join(CROCKFORD[i] for i in rng.integers(0, 32, 20))


def _feature_answers(serial: str, uuid: str, sensor_range: codec.Range) -> dict[int, bytes]:
    rep = codec.default_feature_reports()
    rep[4] = codec.encode_report(sensor_range)
    rep[10] = codec.encode_report(codec.Serial(serial=serial[:12].ljust(12, "\0")))
    rep[19] = codec.encode_report(codec.Uuid(uuid=uuid[:20].ljust(20, "\0")))
    return rep


def synth_capture(
    path: str | os.PathLike[str] | None,
    motion: str | Motion = "demo",
    seconds: float = 10.0,
    *,
    seed: int = 0,
    noise: bool = True,
    linear: bool = True,
    gyro_bias: tuple[float, float, float] = (0.004, -0.003, 0.002),
    features: bool = True,
    keepalive_s: float | None = 3.0,
    timestamp_start_us: int = 5_000_000,
    sample_count_start: int = 1000,
    double_every: int = 0,
    stalls: tuple[tuple[float, float], ...] = (),
    duplicates: int = 0,
    garbage: int = 0,
    host_latency_us: float = 350.0,
    comment: str | None = None,
    gyro_range_dps: int | None = DEFAULT_RANGE.gyro_range_dps,
    accel_range_g: int | None = DEFAULT_RANGE.accel_range_g,
) -> SynthResult:
    """Write a synthetic DK2 capture of ``motion`` and return its ground truth.

    ``stalls``: (start_s, duration_s) periods with no USB polls; the next report carries all the
    pending samples (NumSamples > 2, averaged slot 0; more than 254 hits the firmware cap).
    ``double_every``: every n-th poll is missed, so the next report carries 2 samples.
    ``duplicates`` / ``garbage``: that many duplicated reports and malformed packets at random places.
    ``timestamp_start_us`` / ``sample_count_start`` near 2**32 / 2**16 put the wraparounds inside.
    ``gyro_range_dps`` / ``accel_range_g``: the sensor's full scale (MPU-6500; defaults = the DK2's, as
    in its Range report). Each measured axis is clipped at +-range before quantising, as the ADC
    saturates, so a spin faster than the range reads as a plateau at the limit (what the tracker's
    saturation recovery must handle); the capture's Range report (id 4) states the same values so a
    driver sees the ramp the data was clipped at. None: no range limit (Range report keeps its default).
    ``path=None`` builds everything without writing a file; a path ending in .gz is gzip-compressed.
    """
    rng = np.random.default_rng(seed)
    truth = imu_motion(motion, seconds, linear=linear)
    m = _measure(truth, seconds, rng, noise, gyro_bias, gyro_range_dps, accel_range_g)
    polls = _poll_schedule(truth.t, stalls, double_every)
    reps = _report_fields(polls, m, timestamp_start_us, sample_count_start)
    reports = pack_tracker_reports(reps.fields)
    r = reps.count
    host_ns = _arrivals(reps, rng, noise, host_latency_us, timestamp_start_us)
    encoded = _encoded_rows(polls, reps, m, host_ns, timestamp_start_us, sample_count_start)
    events, n_dup, garbage_kinds = in_events(reports, host_ns, rng, duplicates, garbage)
    uuid = _uuid(rng)
    serial = uuid[:12]
    answers = _feature_answers(serial, uuid, m.sensor_range) if features else {}
    control, n_keep = control_events(answers, keepalive_s, int(host_ns[-1]) if r else HOST_EPOCH_NS)
    if path is not None:
        meta = comment or (
            f"riftd synthetic DK2 capture: motion={motion if isinstance(motion, str) else 'custom'} seconds={seconds} "
            f"seed={seed} noise={noise} stalls={list(stalls)} duplicates={duplicates} garbage={garbage}"
        )
        write_capture(path, events + control, meta)
    return SynthResult(
        path=Path(path) if path is not None else None,
        truth=truth,
        encoded=encoded,
        reports=r,
        duplicates=n_dup,
        garbage=sum(garbage_kinds.values()),
        garbage_kinds=garbage_kinds,
        stall_reports=[int(i) for i in reps.many],
        dropped_by_cap=polls.dropped_by_cap,
        cap_events=polls.cap_events,
        features=answers,
        keepalives=n_keep,
        serial=serial,
        uuid=uuid,
        timestamp_start_us=timestamp_start_us,
        sample_count_start=sample_count_start,
        host_epoch_ns=HOST_EPOCH_NS,
        clipped=m.clipped,
        report_bytes=reports,
        gyro_clipped=m.gyro_clipped,
        accel_clipped=m.accel_clipped,
    )


def _main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m riftd.sim.dk2_capture",
        description="Write a synthetic DK2 usbmon capture (defaults: the bundled demo capture).",
    )
    p.add_argument("out", help="output .pcapng (e.g. riftd/data/demo.pcapng)")
    p.add_argument("--motion", default=DEMO_ARGS["motion"], choices=sorted(MOTIONS))
    p.add_argument("--seconds", type=float, default=DEMO_ARGS["seconds"])
    p.add_argument("--seed", type=int, default=DEMO_ARGS["seed"])
    p.add_argument("--no-noise", action="store_true")
    p.add_argument(
        "--stall", action="append", default=[], metavar="START:DUR", help="USB stall (s), repeatable"
    )
    p.add_argument("--duplicates", type=int, default=0)
    p.add_argument("--garbage", type=int, default=0)
    p.add_argument(
        "--near-wrap", action="store_true", help="start the us timestamp and sample counter near wrap"
    )
    p.add_argument(
        "--extreme", action="store_true", help="the extreme-case capture (EXTREME_ARGS; other flags ignored)"
    )
    a = p.parse_args(argv)
    if a.extreme:
        res = synth_capture(a.out, **EXTREME_ARGS)
        print(
            f"wrote {a.out}: {res.reports} reports, {res.samples} samples, {res.gyro_clipped_samples} gyro-clipped"
        )
        return 0
    kw: dict[str, Any] = {}
    if a.near_wrap:
        kw = {
            "timestamp_start_us": (1 << 32) - round(a.seconds * 5e5),
            "sample_count_start": 65536 - round(a.seconds * 300),
        }
    try:
        stalls: tuple[tuple[float, float], ...] = tuple(
            (float(start), float(dur)) for start, dur in (s.split(":") for s in a.stall)
        )
    except ValueError:
        p.error(f"--stall wants START:DUR in seconds, got {a.stall}")
    res = synth_capture(
        a.out,
        a.motion,
        a.seconds,
        seed=a.seed,
        noise=not a.no_noise,
        stalls=stalls,
        duplicates=a.duplicates,
        garbage=a.garbage,
        **kw,
    )
    size = os.path.getsize(a.out)
    print(
        f"wrote {a.out}: {res.reports} reports, {res.samples} samples, {size / 1e6:.2f} MB, serial {res.serial}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(_main())

__all__ = ["DEMO_ARGS", "ENCODED_DTYPE", "EXTREME_ARGS", "SynthResult", "synth_capture"]
