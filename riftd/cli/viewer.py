"""`riftd view`'s body: a client of a running daemon (the socket API and the shared-memory pose channel)
that logs what they serve to a Rerun recording (rerun-sdk, the `view` extra).

It reads only what any client may read, on a connection of its own: the pose from the pose channel (a
memory copy, no system call on the daemon's side) whenever a notification wakes it, the frames and
status from their socket subscriptions, which keep only the newest unsent message (docs/api.md), so
however slow the viewer, it never slows the daemon or the sensor path. Entities (all on the timeline
``device``, the daemon's device seconds):

* ``world/head``: the head's orientation (``Transform3D``, head -> world, riftd's frame: +Y up, -Z
  forward) carrying a headset model (``world/head/model``: the DK2's shell as a box, its lenses, a view
  arrow); logged once per new pose.
* ``pose/angular_velocity/x|y|z``: the bias-corrected angular velocity (rad/s, head frame) fused with
  each pose; ``pose/yaw|pitch|roll`` (deg, docs/outputs.md's convention).
* ``imu/accel|gyro|mag/x|y|z`` and ``imu/temperature``: every sample the ``imu`` topic delivered, as
  fed to the tracker (m/s^2, rad/s, gauss, degC), at its own device time (columns, one call per entity
  per notification); ``fusion/bias/x|y|z`` (rad/s) and ``fusion/rest|mag_disturbed|gyro_saturated|
  accel_clipped`` (0 or 1): the filter's state each imu notification carries.
* ``frames/index`` (the frame slot; a gap is frames the API superseded), ``frames/rays``, ``frames/wall_ms``, ``frames/frame_ms``, ``frames/prediction_ms``, ``frames/gpu_ms``
  (where the GL driver times compute work), ``latency/motion_to_photon_ms`` (frames whose vsync was
  matched), ``frames/image`` (the rendered frame, every ``image_every_s`` seconds, via ``snapshot``).
* ``status/samples``, ``status/dropped_samples``, ``status/malformed_reports``, ``status/skipped_frames``
  and ``status/state`` (a text log of state changes).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import rerun as rr

from riftd.api.client import Client, RpcError
from riftd.api.pose_reader import PoseChannelError, PoseReader
from riftd.core import quat
from riftd.core.contracts import JsonObject

TIMELINE = "device"
#: The DK2's shell, m (Oculus DK2 product sheet: about 190 x 110 x 90 mm); its centre sits 45 mm in front
#: of the eyes, so the box spans z in [-0.09, 0] of the head frame (-Z forward).
SHELL_HALF = (0.095, 0.055, 0.045)
SHELL_CENTRE = (0.0, 0.0, -0.045)
LENS_X = 0.0635 / 2  # the DK2's fixed lens separation, 63.5 mm (configs/hmd/dk2.toml)


@dataclass
class Counts:
    """What the viewer logged, entity group by group; the recording holds exactly these."""

    poses: int = 0
    frames: int = 0
    images: int = 0
    statuses: int = 0
    latency: int = 0
    dropped_frames: int = 0  # frame notifications the API superseded before the viewer read them
    imu_samples: int = 0  # IMU samples logged (each in imu/accel|gyro|mag/x|y|z, imu/temperature)
    imu_missed: int = 0  # samples the imu topic let go before the viewer took them (its count)
    imu_offered: int = 0  # samples the topic had since the viewer subscribed (seq + n of the last)
    imu_bad: int = 0  # imu notifications of the wrong shape, not logged
    fusion: int = 0  # fusion states logged
    notifications: dict[str, int] = field(default_factory=dict)


class ApiCaller(Protocol):
    """What the viewer asks of its connection besides notifications (``riftd.api.client.Client``)."""

    def call(self, method: str, /, **params: object) -> object: ...


def log_headset_model(rec: rr.RecordingStream) -> None:
    """The headset model, static (it moves with ``world/head``)."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)
    rec.log(
        "world/head/model",
        rr.Boxes3D(centers=[SHELL_CENTRE], half_sizes=[SHELL_HALF], colors=[(60, 60, 70)]),
        static=True,
    )
    rec.log(
        "world/head/lenses",
        rr.Points3D([(-LENS_X, 0.0, -0.02), (LENS_X, 0.0, -0.02)], radii=0.012, colors=[(120, 180, 255)]),
        static=True,
    )
    rec.log("world/head/view", rr.Arrows3D(origins=[(0, 0, 0)], vectors=[(0, 0, -0.3)]), static=True)


#: The fusion state's flags (docs/api.md, the imu topic), each logged as 0 or 1.
FUSION_FLAGS = ("rest", "mag_disturbed", "gyro_saturated", "accel_clipped")


def _int(v: object) -> int:
    if isinstance(v, int) and not isinstance(v, bool) and v >= 0:
        return v
    raise ValueError(f"not a count: {v!r}")


def _ypr_deg(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    yaw, pitch, roll = (math.degrees(float(v)) for v in quat.to_euler_yxz(q))
    return yaw, pitch, roll


class Viewer:
    """Logs poses, frames and status of one daemon into ``rec``; :meth:`step` handles one notification."""

    def __init__(
        self,
        rec: rr.RecordingStream,
        client: ApiCaller,
        reader: PoseReader | None,
        *,
        image_every_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.rec, self.client, self.reader = rec, client, reader
        self.counts = Counts()
        self._last_pose_index = -1
        self._last_pose_t = -math.inf
        self._last_frame = -1
        self._first_frame = -1
        self._state = ""
        self._fusion_t = -math.inf
        self.image_every_s = image_every_s
        self._clock = clock
        self._next_image = clock() + image_every_s if image_every_s > 0 else math.inf
        self.ended = False

    def step(self, msg: JsonObject) -> None:
        method = str(msg.get("method"))
        params = msg.get("params")
        self.counts.notifications[method] = self.counts.notifications.get(method, 0) + 1
        if not isinstance(params, dict):
            return
        if method == "pose":  # woken at the pose rate: the newest pose, from the channel where served
            if self.reader is not None:
                self._pose_from_channel()
            if self.reader is None:
                self._pose_from_socket(params)
        elif method == "frame":
            self._frame(params)
        elif method == "status":
            self._status(params)
        elif method == "imu":
            self._imu(params)
        if self._clock() >= self._next_image:
            self._next_image = self._clock() + self.image_every_s
            self._image()

    # -- pose --------------------------------------------------------------------------------------
    def poll_channel(self) -> None:
        self._pose_from_channel()

    def _pose_from_channel(self) -> None:
        if self.reader is None:
            return
        try:
            p = self.reader.latest()
        except PoseChannelError:  # the daemon closed it (stopped): the socket says the rest
            self.reader = None
            return
        if p is None or p.index == self._last_pose_index:
            return
        self._last_pose_index = p.index
        self._pose(p.t, p.q, p.angular_velocity)

    def _pose_from_socket(self, params: JsonObject) -> None:
        q, w, t = params.get("q"), params.get("angular_velocity"), params.get("t")
        if not (isinstance(q, list) and len(q) == 4 and isinstance(w, list) and len(w) == 3):
            return
        if not isinstance(t, int | float) or t <= self._last_pose_t:
            return
        qf = (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
        self._pose(float(t), qf, (float(w[0]), float(w[1]), float(w[2])))

    def _pose(
        self, t: float, q: tuple[float, float, float, float], omega: tuple[float, float, float]
    ) -> None:
        self._last_pose_t = t
        w, x, y, z = (float(v) for v in quat.normalize(q))
        rec = self.rec
        rec.set_time(TIMELINE, duration=t)
        rec.log("world/head", rr.Transform3D(quaternion=rr.Quaternion(xyzw=[x, y, z, w])))
        for axis, v in zip("xyz", omega, strict=True):
            rec.log(f"pose/angular_velocity/{axis}", rr.Scalars(v))
        for name, v in zip(("yaw", "pitch", "roll"), _ypr_deg((w, x, y, z)), strict=True):
            rec.log(f"pose/{name}", rr.Scalars(v))
        self.counts.poses += 1

    # -- IMU samples and the fusion state ----------------------------------------------------------
    def _imu(self, params: JsonObject) -> None:
        c = self.counts
        try:
            seq, n, missed = (_int(params.get(k)) for k in ("seq", "n", "missed"))
            t = np.asarray(params.get("t_device_s"), dtype=np.float64).reshape(n)
            chans = {
                k: np.asarray(params.get(k), dtype=np.float64).reshape(n, 3) for k in ("accel", "gyro", "mag")
            }
            temp = np.asarray(params.get("temperature_c"), dtype=np.float64).reshape(n)
        except (TypeError, ValueError):
            c.imu_bad += 1
            return
        times = [rr.TimeColumn(TIMELINE, duration=t)]
        for name, v in chans.items():
            for i, axis in enumerate("xyz"):
                self.rec.send_columns(f"imu/{name}/{axis}", times, rr.Scalars.columns(scalars=v[:, i]))
        self.rec.send_columns("imu/temperature", times, rr.Scalars.columns(scalars=temp))
        c.imu_samples += n
        c.imu_missed, c.imu_offered = missed, seq + n
        fusion = params.get("fusion")
        if isinstance(fusion, dict):
            self._fusion(fusion)

    def _fusion(self, f: JsonObject) -> None:
        t, bias = f.get("t"), f.get("bias")
        if not isinstance(t, int | float) or not t > self._fusion_t:
            return  # the same state again (no sample fused since), or no time
        if not (isinstance(bias, list) and len(bias) == 3 and all(isinstance(b, int | float) for b in bias)):
            return
        self._fusion_t = float(t)
        rec = self.rec
        rec.set_time(TIMELINE, duration=float(t))
        for axis, b in zip("xyz", bias, strict=True):
            rec.log(f"fusion/bias/{axis}", rr.Scalars(float(b)))
        for flag in FUSION_FLAGS:
            rec.log(f"fusion/{flag}", rr.Scalars(1.0 if f.get(flag) is True else 0.0))
        self.counts.fusion += 1

    # -- frames and status ---------------------------------------------------------------------------
    def _frame(self, f: JsonObject) -> None:
        index, t = f.get("index"), f.get("t_display")
        if not isinstance(index, int) or index <= self._last_frame or not isinstance(t, int | float):
            return
        if not math.isfinite(t):
            t = f.get("t_sample")
            if not isinstance(t, int | float) or not math.isfinite(t):
                return
        if self._first_frame < 0:
            self._first_frame = index
        else:  # frames the API superseded before the viewer read them (it keeps only the newest)
            self.counts.dropped_frames += index - self._last_frame - 1
        self._last_frame = index
        rec = self.rec
        rec.set_time(TIMELINE, duration=float(t))
        rec.log("frames/index", rr.Scalars(float(index)))
        rays = f.get("rays")
        primary = rays.get("primary") if isinstance(rays, dict) else None
        rec.log("frames/rays", rr.Scalars(float(primary) if isinstance(primary, int | float) else 0.0))
        for key in ("wall_ms", "frame_ms", "gpu_ms"):
            v = f.get(key)
            if isinstance(v, int | float) and (key != "gpu_ms" or v > 0):
                rec.log(f"frames/{key}", rr.Scalars(float(v)))
        pred = f.get("prediction_s")
        if isinstance(pred, int | float):
            rec.log("frames/prediction_ms", rr.Scalars(1e3 * float(pred)))
        lat = f.get("latency")
        mtp = lat.get("motion_to_photon_ms") if isinstance(lat, dict) else None
        if isinstance(mtp, int | float):
            rec.log("latency/motion_to_photon_ms", rr.Scalars(float(mtp)))
            self.counts.latency += 1
        self.counts.frames += 1

    def _status(self, st: JsonObject) -> None:
        t = st.get("t_device")
        if isinstance(t, int | float) and math.isfinite(t):
            self.rec.set_time(TIMELINE, duration=float(t))
        for key in ("samples", "dropped_samples", "malformed_reports", "skipped_frames"):
            v = st.get(key)
            if isinstance(v, int | float):
                self.rec.log(f"status/{key}", rr.Scalars(float(v)))
        state = str(st.get("state"))
        if state != self._state:
            self._state = state
            self.rec.log("status/state", rr.TextLog(f"state {state}: {st.get('state_reason') or ''}".strip()))
        self.counts.statuses += 1
        self.ended = state == "ended"

    def _image(self) -> None:
        """The newest rendered frame as the panel shows it (the API's snapshot PNG), at a reduced rate."""
        try:
            snap = self.client.call("snapshot", name="riftd-view.png")
        except RpcError:  # rendering is off, or no frame yet
            return
        path = snap.get("path") if isinstance(snap, dict) else None
        if isinstance(path, str) and Path(path).is_file():
            self.rec.log("frames/image", rr.EncodedImage(path=path))
            self.counts.images += 1


def open_recording(save: str | None) -> rr.RecordingStream:
    """A recording that goes to ``save`` (an .rrd file) or to a spawned Rerun viewer."""
    rec = rr.RecordingStream("riftd")
    if save:
        rec.save(save)
    else:
        rec.spawn()
    log_headset_model(rec)
    return rec


FRAME_RATE_HZ = 1000.0  # every frame the API has (it sends a frame only when new)
IMU_RATE_HZ = 20.0  # about 50 samples per imu notification at 1000 Hz (the ring holds 2 s)
STATUS_RATE_HZ = 2.0


def _pose_channel(client: Client) -> PoseReader | None:
    """The daemon's pose channel, as its status names it; None where it serves none."""
    st = client.call("status")
    ch = st.get("pose_channel") if isinstance(st, dict) else None
    path = ch.get("path") if isinstance(ch, dict) else None
    if not isinstance(path, str):
        return None
    try:
        return PoseReader(path)
    except PoseChannelError:
        return None


def view(
    rec: rr.RecordingStream, client: Client, pose_rate: float, images_every: float, seconds: float | None
) -> Counts:
    """Follow the daemon until its replay ends, ``seconds`` pass, the connection closes or Ctrl-C."""
    reader = _pose_channel(client)
    viewer = Viewer(rec, client, reader, image_every_s=images_every)
    client.call("subscribe", topic="status", rate_hz=STATUS_RATE_HZ)
    client.call("subscribe", topic="pose", rate_hz=pose_rate)
    client.call("subscribe", topic="frames", rate_hz=FRAME_RATE_HZ)
    client.call("subscribe", topic="imu", rate_hz=IMU_RATE_HZ)
    viewer.poll_channel()  # the newest pose at once (a replay that has ended sends no new one)
    deadline = time.monotonic() + seconds if seconds else math.inf
    try:
        for msg in client.notifications():
            viewer.step(msg)
            if viewer.ended or time.monotonic() > deadline:
                break
    except (KeyboardInterrupt, ConnectionError, OSError):
        pass
    if reader is not None:
        reader.close()
    return viewer.counts
