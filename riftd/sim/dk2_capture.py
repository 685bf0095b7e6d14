"""Synthetic DK2 captures from known head motion, with ground truth (tests, demo, benchmarks).

A motion is three smooth Euler angles (yaw about world +Y, pitch about +X, roll about +Z, applied in
that order), so orientation and body angular velocity are exact closed forms. From them the IMU
sees, in its own frame (DK2: +X right, +Y up, +Z toward the wearer; world +Y up, -Z forward):

* gyro  = body angular velocity (+ bias + noise),
* accel = R^T (a_lin + g_up): specific force, (0, +9.81, 0) at rest (+ noise),
* mag   = R^T m_earth, held at the magnetometer's 80 Hz output rate (+ noise).

Values are quantised to the report's 1e-4 units and packed into report-11 IN reports the way the
firmware does it (docs/dk2-protocol.md section 2): NumSamples 1 normally, 2 when the host misses a poll, an
averaged first slot after a USB stall (NumSamples > 2, with the 254-sample cap). The reports, the
feature GETs a driver makes at open and the keep-alive SETs are written as a usbmon pcapng capture.
``SynthResult.encoded`` holds, per sample row a decoder should produce, the exact integers encoded.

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

from riftd.drivers.dk2 import codec
from riftd.drivers.usbmon import CaptureWriter

GRAVITY = 9.80665  # m/s^2, standard gravity (the DK2 FW itself uses 9.7859 only in raw mode)
MAG_EARTH_WORLD = (0.0, -0.42, -0.21)  # gauss: ~0.47 G, pointing north (-Z) and down, mid-latitude
MAG_RATE_HZ = 80.0  # LIS3MDL output data rate in the DK2 FW (docs/dk2-protocol.md 2.1)
SAMPLE_RATE_HZ = 1000
HOST_EPOCH_NS = 1_767_225_600_000_000_000  # 2026-01-01T00:00:00Z: synthetic captures start here
TRIPLET_MAX = (1 << 20) - 1
CROCKFORD = "0123456789ABCDEFGHJKMNPQRSTVWXYZ"
DEMO_ARGS: dict[str, Any] = {"motion": "demo", "seconds": 10.0, "seed": 1}
DEFAULT_RANGE = (
    codec.Range()
)  # DK2 firmware defaults: +-4 g, +-2000 deg/s, +-4 gauss (docs/dk2-protocol.md 3.4)


# ---------------------------------------------------------------------------------------------------
# Motions


def _edge_integrals(s: np.ndarray, e: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raised-cosine step S(s) rising 0 -> 1 over [0, e], and its first and second integrals from 0."""
    x = np.clip(s, 0.0, e)
    c = np.cos(np.pi * x / e)
    step = (1.0 - c) / 2
    i1 = x / 2 - e / (2 * np.pi) * np.sin(np.pi * x / e)
    i2 = x * x / 4 + e * e / (2 * np.pi**2) * (c - 1.0)
    past = np.maximum(s - e, 0.0)  # beyond the edge S = 1: I1 grows linearly, I2 quadratically
    i1_e = e / 2
    return step, i1 + past, i2 + i1_e * past + past * past / 2


@dataclass(frozen=True)
class Wave:
    """Sum of sines, sum(a * sin(2 pi f t + p)), times a smooth fade-in; value and derivatives.

    ``pulses`` add events sines cannot express (a spin burst, a drop and catch): each (start_s,
    duration_s, level) is a flat-top pulse in the SECOND derivative (rad/s^2 for angles, m/s^2 for a
    position) with raised-cosine edges of ``edge_s``; value and rate are its exact integrals, so truth
    stays closed-form. Build them with :func:`spin_pulses` and :func:`drop_pulses`.
    """

    terms: tuple[tuple[float, float, float], ...] = ()
    ramp: tuple[float, float] = (0.0, 0.0)  # fade in between these times (s); (0, 0) = always on
    rate: float = 0.0  # constant rate added (rad/s or m/s), not faded
    pulses: tuple[tuple[float, float, float], ...] = ()
    edge_s: float = 0.02

    def _env(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a, b = self.ramp
        if b <= a:
            one = np.ones_like(t)
            return one, 0 * t, 0 * t
        u = np.clip((t - a) / (b - a), 0.0, 1.0)
        inside = (t > a) & (t < b)
        k = 1.0 / (b - a)
        e = u * u * (3 - 2 * u)  # smoothstep
        de = np.where(inside, 6 * u * (1 - u) * k, 0.0)
        dde = np.where(inside, (6 - 12 * u) * k * k, 0.0)
        return e, de, dde

    def eval(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s, ds, dds = 0 * t, 0 * t, 0 * t
        for amp, f, ph in self.terms:
            w = 2 * np.pi * f
            s = s + amp * np.sin(w * t + ph)
            ds = ds + amp * w * np.cos(w * t + ph)
            dds = dds - amp * w * w * np.sin(w * t + ph)
        e, de, dde = self._env(t)
        val = e * s + self.rate * t
        d1, d2 = de * s + e * ds + self.rate, dde * s + 2 * de * ds + e * dds
        for start, dur, level in self.pulses:  # level * (S(t - a) - S(t - b)) in the second derivative
            on, off = _edge_integrals(t - start, self.edge_s), _edge_integrals(t - start - dur, self.edge_s)
            val = val + level * (on[2] - off[2])
            d1 = d1 + level * (on[1] - off[1])
            d2 = d2 + level * (on[0] - off[0])
        return val, d1, d2


def spin_pulses(
    start_s: float, seconds: float, rate: float, edge_s: float = 0.05
) -> tuple[tuple[float, float, float], ...]:
    """Pulses (for a Wave with ``edge_s``) of a spin: the rate rises from 0 to ``rate`` (rad/s) over
    [start, start + 2 edge], holds, and falls back to 0 over the 2 edge before start + seconds."""
    acc = rate / edge_s
    return ((start_s, edge_s, acc), (start_s + seconds - 2 * edge_s, edge_s, -acc))


def drop_pulses(
    start_s: float, fall_s: float, catch_s: float, g: float | None = None
) -> tuple[tuple[float, float, float], ...]:
    """Pulses (for the vertical position Wave) of a drop and catch: linear acceleration -g for
    ``fall_s`` (free fall: the accelerometer reads ~0), then the catch brakes the fall back to rest over
    ``catch_s`` (the specific force peaks at g (1 + fall_s / catch_s)). The areas cancel, so the head
    ends at rest, ``g fall_s^2 / 2 (1 + catch_s / fall_s)`` lower."""
    g = GRAVITY if g is None else g
    return ((start_s, fall_s, -g), (start_s + fall_s, catch_s, g * fall_s / catch_s))


@dataclass(frozen=True)
class Motion:
    yaw: Wave = Wave()
    pitch: Wave = Wave()
    roll: Wave = Wave()
    position: tuple[Wave, Wave, Wave] = (Wave(), Wave(), Wave())  # head translation, metres (world)


_RAMP = (1.0, 2.0)  # demo motions start still for a second (lets fusion settle), then fade in
MOTIONS: dict[str, Motion] = {
    "still": Motion(),
    "demo": Motion(  # looking around: slow yaw sweeps, glances, nods, a little head tilt and sway
        yaw=Wave(((0.8, 0.11, 0.0), (0.25, 0.37, 1.0), (0.05, 1.3, 0.3)), _RAMP),
        pitch=Wave(((0.25, 0.23, 0.5), (0.06, 0.9, 0.0)), _RAMP),
        roll=Wave(((0.08, 0.17, 2.0), (0.02, 0.7, 1.0)), _RAMP),
        position=(
            Wave(((0.02, 0.5, 0.0),), _RAMP),
            Wave(((0.01, 0.7, 0.4),), _RAMP),
            Wave(((0.02, 0.3, 1.1),), _RAMP),
        ),
    ),
    "yaw_sweep": Motion(yaw=Wave(((1.2, 0.2, 0.0),), (0.5, 1.0))),
    "nod": Motion(pitch=Wave(((0.35, 0.5, 0.0),), (0.5, 1.0))),
    "tilt": Motion(roll=Wave(((0.3, 0.4, 0.0),), (0.5, 1.0))),
    "spin": Motion(yaw=Wave(rate=1.0)),  # constant 1 rad/s yaw
    "fast": Motion(  # quick turns up to ~10 rad/s
        yaw=Wave(((1.0, 1.5, 0.0),), (0.2, 0.5)), pitch=Wave(((0.4, 2.1, 0.0),), (0.2, 0.5))
    ),
    # The tracker's extreme cases on one timeline (EXTREME_EVENTS): a tilted head (23 deg pitch, 9 deg
    # roll) looking around; a 1 s yaw spin at 2800 deg/s, beyond the +-2000 deg/s ramp (the tilt splits
    # it over body Y, clipped, and body Z, not clipped, so clipping bends the rate's direction and costs
    # inclination, not only heading); a drop: 0.3 s of free fall caught at ~6 g. The 0.5 Hz yaw term
    # peaks (45 deg/s) as EXTREME_ARGS' 2 s stall starts and has come full circle when it ends, so a
    # tracker integrating the gap with the stale rate would jump far beyond the true change.
    "extreme": Motion(
        yaw=Wave(
            ((0.3, 0.21, 0.0), (0.25, 0.5, 0.0)),
            (0.5, 1.5),
            pulses=spin_pulses(3.0, 1.0, np.radians(2800.0)),
            edge_s=0.05,
        ),
        pitch=Wave(((0.4, 0.0, np.pi / 2), (0.12, 0.33, 0.0)), (0.5, 1.5)),
        roll=Wave(((0.15, 0.0, np.pi / 2), (0.05, 0.27, 1.0)), (0.5, 1.5)),
        position=(Wave(), Wave(pulses=drop_pulses(6.0, 0.3, 0.06)), Wave()),
    ),
}
#: When "extreme" does what (device s): spin (rate > 0), fall (a_lin = -g), catch.
EXTREME_EVENTS = {"spin": (3.0, 4.0), "fall": (6.0, 6.3), "catch": (6.3, 6.38)}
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


# Deliberately independent of riftd.core.quat: this is the ground truth the tracker is tested against.
def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def _axis_quat(angle: np.ndarray, axis: int) -> np.ndarray:
    q = np.zeros((*angle.shape, 4))
    q[..., 0] = np.cos(angle / 2)
    q[..., 1 + axis] = np.sin(angle / 2)
    return q


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] for unit quaternions (w, x, y, z)."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


@dataclass
class ImuMotion:
    """Ground truth per IMU sample (1 kHz): device time (s since the first sample), orientation
    head->world (w, x, y, z), body angular velocity (rad/s), noise-free specific force (m/s^2) and
    magnetic field (gauss) in the IMU frame."""

    t: np.ndarray
    q: np.ndarray
    omega: np.ndarray
    accel: np.ndarray
    mag: np.ndarray

    def __len__(self) -> int:
        return len(self.t)


def imu_motion(
    motion: str | Motion, seconds: float, rate_hz: int = SAMPLE_RATE_HZ, linear: bool = True
) -> ImuMotion:
    m = MOTIONS[motion] if isinstance(motion, str) else motion
    n = max(1, round(seconds * rate_hz))
    t = np.arange(n, dtype=np.float64) / rate_hz
    (psi, dpsi, _), (th, dth, _), (ph, dph, _) = m.yaw.eval(t), m.pitch.eval(t), m.roll.eval(t)
    q = _quat_mul(_quat_mul(_axis_quat(psi, 1), _axis_quat(th, 0)), _axis_quat(ph, 2))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    # Body rates of R = Ry(psi) Rx(th) Rz(ph): w_b = Rz^T (Rx^T (0, psi', 0) + (th', 0, 0)) + (0, 0, ph').
    u0, u1, u2 = dth, dpsi * np.cos(th), -dpsi * np.sin(th)
    c, s = np.cos(ph), np.sin(ph)
    omega = np.stack([c * u0 + s * u1, -s * u0 + c * u1, u2 + dph], -1)
    rot = quat_to_matrix(q)
    a_world = np.stack([w.eval(t)[2] for w in m.position], -1) if linear else np.zeros((n, 3))
    f_world = a_world + np.array([0.0, GRAVITY, 0.0])
    accel = np.einsum("nji,nj->ni", rot, f_world)  # R^T f
    mag = np.einsum("nji,j->ni", rot, np.array(MAG_EARTH_WORLD))
    return ImuMotion(t, q, omega, accel, mag)


# ---------------------------------------------------------------------------------------------------
# Report packing (vectorised, firmware layout; cross-checked against codec.encode_report in tests)

_REPORT11 = np.dtype(
    [
        ("id", "u1"),
        ("command_id", "<u2"),
        ("num_samples", "u1"),
        ("sample_count", "<u2"),
        ("temperature", "<i2"),
        ("timestamp", "<u4"),
        ("accel0", ">u8"),
        ("gyro0", ">u8"),
        ("accel1", ">u8"),
        ("gyro1", ">u8"),
        ("mag", "<i2", (3,)),
        ("frame_count", "<u2"),
        ("frame_timestamp", "<u4"),
        ("frame_id", "u1"),
        ("tracking_pattern", "u1"),
        ("tracking_count", "<u2"),
        ("tracking_timestamp", "<u4"),
    ]
)
assert _REPORT11.itemsize == 64


def pack21_array(v: np.ndarray) -> np.ndarray:
    """[N, 3] signed ints -> [N] uint64 words (x << 43 | y << 22 | z << 1), 21 bits each (docs/dk2-protocol.md 2.2)."""
    u = v.astype(np.int64) & 0x1FFFFF
    return (
        (u[:, 0].astype(np.uint64) << np.uint64(43))
        | (u[:, 1].astype(np.uint64) << np.uint64(22))
        | (u[:, 2].astype(np.uint64) << np.uint64(1))
    )


def pack_tracker_reports(fields: dict[str, np.ndarray]) -> np.ndarray:
    """uint8 [N, 64] report-11 bytes from integer columns (accel/gyro: [N, 2, 3] in 1e-4 units)."""
    n = len(fields["num_samples"])
    rec = np.zeros(n, _REPORT11)
    rec["id"] = 11
    for name in (
        "command_id",
        "num_samples",
        "sample_count",
        "temperature",
        "timestamp",
        "mag",
        "frame_count",
        "frame_timestamp",
        "frame_id",
        "tracking_pattern",
        "tracking_count",
        "tracking_timestamp",
    ):
        if name in fields:
            rec[name] = fields[name]
    for slot in (0, 1):
        rec[f"accel{slot}"] = pack21_array(fields["accel"][:, slot])
        rec[f"gyro{slot}"] = pack21_array(fields["gyro"][:, slot])
    return rec.view(np.uint8).reshape(n, 64)


# ---------------------------------------------------------------------------------------------------
# Capture synthesis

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
    encoded: np.ndarray  # ENCODED_DTYPE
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
    report_bytes: np.ndarray | None = None  # uint8 [R, 64] of the valid reports, in order
    extra: dict = field(default_factory=dict)
    #: per device sample: some gyro / accel axis sat at the sensor's range limit (None: no range applied)
    gyro_clipped: np.ndarray | None = None
    accel_clipped: np.ndarray | None = None

    @property
    def samples(self) -> int:
        return len(self.encoded)

    @property
    def gyro_clipped_samples(self) -> int:
        return 0 if self.gyro_clipped is None else int(self.gyro_clipped.sum())

    @property
    def accel_clipped_samples(self) -> int:
        return 0 if self.accel_clipped is None else int(self.accel_clipped.sum())


def _uuid(rng: np.random.Generator) -> str:
    return "".join(CROCKFORD[i] for i in rng.integers(0, 32, 20))


def _feature_answers(serial: str, uuid: str, sensor_range: codec.Range) -> dict[int, bytes]:
    rep = codec.default_feature_reports()
    rep[4] = codec.encode_report(sensor_range)
    rep[10] = codec.encode_report(codec.Serial(serial=serial[:12].ljust(12, "\0")))
    rep[19] = codec.encode_report(codec.Uuid(uuid=uuid[:20].ljust(20, "\0")))
    return rep


def synth_capture(
    path: str | os.PathLike | None,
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
    n = len(truth)
    # Measured values: truth + bias + white noise, quantised to the report units (1e-4, 0.01 degC).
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
    q_acc = np.clip(q_acc, -TRIPLET_MAX - 1, TRIPLET_MAX)
    q_gyr = np.clip(q_gyr, -TRIPLET_MAX - 1, TRIPLET_MAX)
    q_mag = np.clip(np.rint(mag_m * 1e4), -32768, 32767).astype(np.int64)
    q_tmp = np.rint(temp_m * 100).astype(np.int64)
    ts_us = timestamp_start_us + np.arange(n, dtype=np.int64) * 1000  # sample k's device time, unwrapped

    # Poll schedule: a report after every sample unless stalled or a poll is missed.
    stalled = np.zeros(n, bool)
    for start, dur in stalls:
        stalled[(truth.t >= start) & (truth.t < start + dur)] = True
    groups: list[list[int]] = []
    pending: list[int] = []
    dropped_by_cap = cap_events = 0
    for k in range(n):
        if len(pending) >= codec.MAX_NUM_SAMPLES:  # FW cap: throw the accumulation away, keep the new one
            dropped_by_cap += len(pending)
            cap_events += 1
            pending = []
        pending.append(k)
        missed = double_every and (k % double_every == double_every - 1) and len(pending) == 1
        if not stalled[k] and not missed:
            groups.append(pending)
            pending = []
    if pending:
        groups.append(pending)
    r = len(groups)
    first = np.array([g[0] for g in groups], np.int64)
    last = np.array([g[-1] for g in groups], np.int64)
    nums = np.array([len(g) for g in groups], np.int64)
    acc = np.zeros((r, 2, 3), np.int64)
    gyr = np.zeros((r, 2, 3), np.int64)
    acc[:, 0], gyr[:, 0] = q_acc[first], q_gyr[first]
    two = nums == 2
    acc[two, 1], gyr[two, 1] = q_acc[last[two]], q_gyr[last[two]]
    many = np.nonzero(nums > 2)[0]
    for i in many.tolist():  # FW averages the first n-1 samples with integer division (truncates toward zero)
        g = groups[i]
        for dst, src in ((acc, q_acc), (gyr, q_gyr)):
            s = src[g[:-1]].sum(0)
            dst[i, 0] = np.sign(s) * (np.abs(s) // (len(g) - 1))
            dst[i, 1] = src[g[-1]]
    # Display vsync at 75 Hz and camera exposures at 60 Hz, on the device clock.
    t_last_us = ts_us[last]
    frame_n = (t_last_us - timestamp_start_us) * 75 // 1_000_000
    track_n = (t_last_us - timestamp_start_us) * 60 // 1_000_000
    fields = {
        "command_id": np.zeros(r, np.int64),
        "num_samples": nums,
        "sample_count": (sample_count_start + first) & 0xFFFF,
        "temperature": q_tmp[last],
        "timestamp": t_last_us & 0xFFFFFFFF,
        "accel": acc,
        "gyro": gyr,
        "mag": q_mag[last],
        "frame_count": (100 + frame_n) & 0xFFFF,
        "frame_timestamp": (timestamp_start_us + frame_n * 1_000_000 // 75) & 0xFFFFFFFF,
        "frame_id": frame_n & 0xFF,
        "tracking_pattern": track_n % 10,
        "tracking_count": (7 + track_n) & 0xFFFF,
        "tracking_timestamp": (timestamp_start_us + track_n * 1_000_000 // 60) & 0xFFFFFFFF,
    }
    reports = pack_tracker_reports(fields)
    jitter = rng.uniform(0, 150, r) if noise else np.zeros(r)
    host_ns = (
        HOST_EPOCH_NS
        + (t_last_us - timestamp_start_us) * 1000
        + np.rint((host_latency_us + jitter) * 1000).astype(np.int64)
    )
    host_ns = np.maximum.accumulate(host_ns)

    # Rows a decoder should output: one per slot that holds a sample.
    rows = []
    for i in range(r):
        g = groups[i]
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
                    (ts_us[k] - timestamp_start_us) * 1e-6,
                    host_ns[i],
                    acc[i, slot],
                    gyr[i, slot],
                    q_mag[g[-1]],
                    q_tmp[g[-1]],
                )
            )
    encoded = np.array(rows, ENCODED_DTYPE) if rows else np.zeros(0, ENCODED_DTYPE)

    # Event list: (host ns, order, kind, payload).
    events: list[tuple[int, int, str, bytes]] = [
        (int(host_ns[i]), 1, "in", reports[i].tobytes()) for i in range(r)
    ]
    dup_at = sorted(rng.choice(r, size=min(duplicates, r), replace=False).tolist()) if duplicates else []
    for i in dup_at:
        events.append((int(host_ns[i]) + 30_000, 2, "in", reports[i].tobytes()))
    garbage_kinds: dict[str, int] = {}
    kinds = ("wrong_id", "short", "bad_num_samples", "unknown_id", "empty")
    for j, i in enumerate(
        sorted(rng.choice(r, size=min(garbage, r), replace=False).tolist()) if garbage else []
    ):
        kind = kinds[j % len(kinds)]
        base = bytearray(reports[i].tobytes())
        if kind == "wrong_id":
            pkt = bytes([1]) + bytes(base[1:])  # DK1 id on a 64-byte DK2 layout
        elif kind == "short":
            pkt = bytes(base[:23])
        elif kind == "bad_num_samples":
            base[3] = 0
            pkt = bytes(base)
        elif kind == "unknown_id":
            pkt = bytes([0xEE]) + rng.integers(0, 256, 63, dtype=np.uint8).tobytes()
        else:
            pkt = b""
        garbage_kinds[kind] = garbage_kinds.get(kind, 0) + 1
        events.append((int(host_ns[i]) + 60_000, 3, "in", pkt))
    uuid = _uuid(rng)
    serial = uuid[:12]
    answers = _feature_answers(serial, uuid, sensor_range) if features else {}
    t_open = HOST_EPOCH_NS - 80_000_000
    if features:
        for j, rid in enumerate((10, 19, 9, 2, 4, 3, 22, 20, 21)):
            events.append((t_open + j * 2_000_000, 0, "get", answers[rid]))
    keepalive = codec.encode_report(codec.KeepAliveMux(in_report=11, interval_ms=10_000))
    n_keep = 0
    if keepalive_s:
        t_end = int(host_ns[-1]) if r else HOST_EPOCH_NS
        t_k = HOST_EPOCH_NS - 10_000_000
        while t_k <= t_end:
            events.append((t_k, 0, "set", keepalive))
            n_keep += 1
            t_k += round(keepalive_s * 1e9)
    events.sort(key=lambda e: (e[0], e[1]))

    if path is not None:
        meta = comment or (
            f"riftd synthetic DK2 capture: motion={motion if isinstance(motion, str) else 'custom'} seconds={seconds} "
            f"seed={seed} noise={noise} stalls={list(stalls)} duplicates={duplicates} garbage={garbage}"
        )
        with CaptureWriter(path, comment=meta) as w:
            for t, _, kind, payload in events:
                if kind == "in":
                    w.write_in(t_ns=t, data=payload)
                elif kind == "get":
                    w.write_get(t_ns=t, report_id=payload[0], data=payload)
                else:
                    w.write_set(t_ns=t, data=payload)
    return SynthResult(
        path=Path(path) if path is not None else None,
        truth=truth,
        encoded=encoded,
        reports=r,
        duplicates=len(dup_at),
        garbage=sum(garbage_kinds.values()),
        garbage_kinds=garbage_kinds,
        stall_reports=[int(i) for i in many],
        dropped_by_cap=dropped_by_cap,
        cap_events=cap_events,
        features=answers,
        keepalives=n_keep,
        serial=serial,
        uuid=uuid,
        timestamp_start_us=timestamp_start_us,
        sample_count_start=sample_count_start,
        host_epoch_ns=HOST_EPOCH_NS,
        clipped=clipped,
        report_bytes=reports,
        gyro_clipped=gyro_clip,
        accel_clipped=accel_clip,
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

__all__ = [
    "DEMO_ARGS",
    "EXTREME_ARGS",
    "EXTREME_EVENTS",
    "MOTIONS",
    "ImuMotion",
    "Motion",
    "SynthResult",
    "Wave",
    "drop_pulses",
    "imu_motion",
    "spin_pulses",
    "synth_capture",
]
