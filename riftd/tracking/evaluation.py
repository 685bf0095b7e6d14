"""Accuracy evaluation against BROAD ground truth (Laidig, Caruso, Cereatti, Seel, Data 6(7):72, 2021;
CC BY 4.0) and synthetic truth: loading, frame conversion into the DK2 head frame, and BROAD's metric.

Frames: BROAD gives IMU vectors in its sensor frame S (z up at rest) and truth q_ENU<-S. riftd mounts
that IMU on a virtual headset with S's z as head +Y and S's y (forward, about north) as head -Z:
v_head = R_HS v_S with q_HS = Rx(-90°). A riftd estimate q_world<-head is compared as
q_ENU<-S = Q_WORLD_FROM_ENU* ⊗ q_world<-head ⊗ q_HS, so the frame code is exercised end to end.

Metric (BROAD's): e = q_est ⊗ q_ref* in the earth frame; total = angle(e), heading = 2·atan(|e_z/e_w|),
inclination = 2·acos(sqrt(e_w² + e_z²)); RMSE over ``movement`` samples with finite truth. For 6D the
constant heading offset (circular mean of the signed heading error) is removed first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from riftd.core import quat
from riftd.core.sensor import SAMPLE_DTYPE
from riftd.tracking import frames
from riftd.tracking.params import BoolArray, FloatArray, SampleArray

BROAD_TRIALS = (
    "02_undisturbed_slow_rotation_B",
    "07_undisturbed_fast_rotation_B",
    "30_disturbed_stationary_magnet_C",
    "32_disturbed_attached_magnet_1cm",
)
DISTURBED = ("30_disturbed_stationary_magnet_C", "32_disturbed_attached_magnet_1cm")
BROAD_ATTRIBUTION = "BROAD dataset, Laidig, Caruso, Cereatti, Seel (2021), CC BY 4.0"
UT_TO_GAUSS = 0.01

Q_HEAD_FROM_SENSOR = frames.Q_WORLD_FROM_ENU.copy()  # same relabelling: (x, y, z) -> (x, -z, y)


@dataclass
class Trial:
    """One BROAD trial of N samples."""

    name: str
    rate_hz: float
    gyr: FloatArray  # [N, 3] sensor frame, rad/s
    acc: FloatArray  # [N, 3] m/s^2
    mag: FloatArray  # [N, 3] µT
    q_ref: FloatArray  # [N, 4] ENU <- sensor, NaN where untracked
    movement: BoolArray  # [N]

    def __len__(self) -> int:
        return len(self.gyr)

    def head(self, n: int) -> Trial:
        """The trial's first ``n`` samples (views, not copies)."""
        return Trial(
            self.name,
            self.rate_hz,
            self.gyr[:n],
            self.acc[:n],
            self.mag[:n],
            self.q_ref[:n],
            self.movement[:n],
        )


def load_broad(path: Path | str) -> Trial:
    """Read one BROAD HDF5 trial (h5py, a test/bench extra without type information: reached here only,
    each dataset converted to a typed array at once)."""
    import h5py

    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            return Trial(
                name=path.stem,
                rate_hz=float(f.attrs["sampling_rate"]),
                gyr=np.asarray(f["imu_gyr"][()], dtype=np.float64),
                acc=np.asarray(f["imu_acc"][()], dtype=np.float64),
                mag=np.asarray(f["imu_mag"][()], dtype=np.float64),
                q_ref=np.asarray(f["opt_quat"][()], dtype=np.float64),
                movement=np.asarray(f["movement"][()]).astype(bool),
            )
    except (OSError, KeyError) as exc:
        raise ValueError(f"{path}: not a readable BROAD trial ({exc})") from exc


def to_head_samples(trial: Trial, stop: int | None = None) -> SampleArray:
    """BROAD samples as SAMPLE_DTYPE in the DK2 head frame (mag in gauss, t = i / rate), the first
    ``stop`` (all by default)."""
    n = len(trial) if stop is None else min(stop, len(trial))
    s = np.zeros(n, SAMPLE_DTYPE)
    s["t_device_s"] = np.arange(n) / trial.rate_hz
    s["t_host_s"] = s["t_device_s"]
    s["sample_count"] = np.arange(n)
    s["gyro"] = quat.rotate(Q_HEAD_FROM_SENSOR, trial.gyr[:n])
    s["accel"] = quat.rotate(Q_HEAD_FROM_SENSOR, trial.acc[:n])
    s["mag"] = quat.rotate(Q_HEAD_FROM_SENSOR, trial.mag[:n]) * UT_TO_GAUSS
    s["temperature_c"] = 25.0
    return s


def enu_sensor_from_world_head(q_world_head: FloatArray) -> FloatArray:
    """A riftd estimate head -> world ([N, 4]) as BROAD's sensor -> ENU."""
    return quat.mul(frames.enu_from_world(q_world_head), Q_HEAD_FROM_SENSOR)


def heading_offset(q_est: FloatArray, q_ref: FloatArray, mask: BoolArray) -> float:
    """Circular mean of the earth-frame heading error (rad) of q_est against q_ref ([N, 4] each) over
    mask ([N])."""
    e = quat.mul(q_est[mask], quat.conj(q_ref[mask]))
    ang = 2.0 * np.arctan2(e[:, 3], e[:, 0])
    return float(np.arctan2(np.mean(np.sin(ang)), np.mean(np.cos(ang)))) if len(ang) else 0.0


def broad_errors(
    q_est: FloatArray, q_ref: FloatArray, movement: BoolArray, remove_heading: bool
) -> dict[str, float]:
    """BROAD's total / heading / inclination RMSE in degrees (both quaternions [N, 4] sensor -> ENU, over
    the ``movement`` samples [N] with finite truth), the heading offset removed (deg) and ``n`` (int), the
    samples scored."""
    q_est = np.asarray(q_est, dtype=np.float64)
    valid = np.asarray(movement, bool) & np.all(np.isfinite(q_ref), axis=1)
    finite = np.all(np.isfinite(q_est), axis=1)
    if not np.any(valid):
        raise ValueError("no movement samples with valid ground truth")
    if not np.all(finite[valid]):
        nan = float("nan")
        return {"total": nan, "heading": nan, "inclination": nan, "offset_deg": nan, "n": int(valid.sum())}
    off = heading_offset(q_est, q_ref, valid) if remove_heading else 0.0
    q_corr = quat.mul(quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), -off), q_est)
    e = quat.mul(q_corr[valid], quat.conj(q_ref[valid]))
    e = quat.normalize(e)
    w = np.abs(e[:, 0])
    total = 2.0 * np.arctan2(np.linalg.norm(e[:, 1:], axis=1), w)
    heading = 2.0 * np.arctan2(np.abs(e[:, 3]), w)
    incl = 2.0 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + e[:, 3] ** 2), 0.0, 1.0))

    def rmse(x: FloatArray) -> float:
        return float(np.degrees(np.sqrt(np.mean(x * x))))

    return {
        "total": rmse(total),
        "heading": rmse(heading),
        "inclination": rmse(incl),
        "offset_deg": math.degrees(off),
        "n": int(valid.sum()),
    }
