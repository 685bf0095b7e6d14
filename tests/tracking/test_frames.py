"""Frames and conventions: head = DK2 IMU frame, world y-up/-Z forward, q rotates head -> world."""

from __future__ import annotations

import math

import numpy as np
import pytest

from riftd.core import quat
from riftd.tracking import Tracker, frames
from riftd.tracking import evaluation as ev

from .helpers import G, angle_deg, still


def test_enu_world_mapping() -> None:
    # ENU east/north/up -> world +X / -Z / +Y
    assert np.allclose(quat.rotate(frames.Q_WORLD_FROM_ENU, np.array([1, 0, 0])), [1, 0, 0])
    assert np.allclose(quat.rotate(frames.Q_WORLD_FROM_ENU, np.array([0, 1, 0])), [0, 0, -1])
    assert np.allclose(quat.rotate(frames.Q_WORLD_FROM_ENU, np.array([0, 0, 1])), [0, 1, 0])
    q = quat.normalize(np.array([0.3, -0.2, 0.9, 0.1]))
    assert np.allclose(frames.enu_from_world(frames.world_from_enu(q)), q)


def test_upright_start_is_identity() -> None:
    trk = Tracker("6d")
    trk.update(still(500))
    assert angle_deg(trk.orientation, [1, 0, 0, 0]) < 0.05
    # forward (-Z head) points to world -Z, up to +Y
    assert np.allclose(quat.rotate(trk.orientation, np.array([0, 0, -1])), [0, 0, -1], atol=1e-3)


@pytest.mark.parametrize("pitch_deg", [30.0, -45.0, 80.0])
def test_head_pitched_up_gives_rotation_about_plus_x(pitch_deg: float) -> None:
    # Pitched up: the forward axis (-Z) rises, so world up seen from the head leans toward head -Z:
    # up_in_head = (0, cos θ, -sin θ)·g for a rotation +θ about head +X (what the accelerometer reads).
    q_true = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), math.radians(pitch_deg))
    up_in_head = quat.rotate(quat.conj(q_true), np.array([0.0, G, 0.0]))
    th = math.radians(pitch_deg)
    assert np.allclose(up_in_head, [0.0, G * math.cos(th), -G * math.sin(th)])
    trk = Tracker("6d")
    trk.update(still(2000, accel=up_in_head))
    q = trk.orientation
    fwd = quat.rotate(q, np.array([0.0, 0.0, -1.0]))
    assert math.degrees(math.asin(fwd[1])) == pytest.approx(pitch_deg, abs=0.1)  # gaze elevation
    assert angle_deg(q, q_true) < 0.1  # no heading either: VQF's inclination step is heading-free


def test_yaw_left_is_positive_rotation_about_plus_y() -> None:
    rate = math.radians(90.0)
    n = 1000  # 1 s at 1 kHz -> 90° left
    trk = Tracker("6d")
    trk.update(still(n, gyro=(0.0, rate, 0.0)))
    q = trk.orientation
    assert angle_deg(q, quat.from_axis_angle(np.array([0, 1, 0]), math.radians(90.0))) < 0.2
    fwd = quat.rotate(q, np.array([0.0, 0.0, -1.0]))
    assert np.allclose(fwd, [-1.0, 0.0, 0.0], atol=5e-3)  # looking left = world -X
    assert math.degrees(float(frames.yaw_of(q))) == pytest.approx(90.0, abs=0.2)


def test_9d_heading_points_minus_z_to_magnetic_north() -> None:
    # Field in world (east, up, south): north component 18 µT -> world -Z. Head yawed 30° left.
    q_true = quat.from_axis_angle(np.array([0, 1, 0]), math.radians(30.0))
    m_world = np.array([0.0, -0.46, -0.18])
    trk = Tracker("9d")
    trk.update(
        still(
            3000,
            accel=quat.rotate(quat.conj(q_true), np.array([0, G, 0])),
            mag=quat.rotate(quat.conj(q_true), m_world),
        )
    )
    assert math.degrees(float(frames.yaw_of(trk.orientation))) == pytest.approx(30.0, abs=0.5)


def test_yaw_of_is_continuous_through_gimbal() -> None:
    # Approaching straight up from below, the gimbal fallback (head +X) continues the forward-axis yaw.
    # (Past 90° the Y-X-Z yaw flips by 180° with roll: that is the decomposition, not a defect.)
    for pitch in (89.9999, 90.0 - 1e-9, 90.0):
        q = quat.mul(
            quat.from_axis_angle(np.array([0, 1, 0]), 0.5),
            quat.from_axis_angle(np.array([1, 0, 0]), math.radians(pitch)),
        )
        assert float(frames.yaw_of(q)) == pytest.approx(0.5, abs=1e-3)


def test_broad_head_mounting_round_trip() -> None:
    # A sensor orientation expressed as head->world and converted back must be unchanged.
    rng = np.random.default_rng(3)
    q_s = quat.normalize(rng.normal(size=(50, 4)))
    q_head = quat.mul(frames.world_from_enu(q_s), quat.conj(ev.Q_HEAD_FROM_SENSOR))
    back = ev.enu_sensor_from_world_head(q_head)
    assert np.all(quat.angle_between(back, q_s) < 1e-12)
    # the mounting maps sensor up (z) to head up (+Y) and sensor y to head -Z
    assert np.allclose(quat.rotate(ev.Q_HEAD_FROM_SENSOR, np.array([0, 0, 1])), [0, 1, 0])
    assert np.allclose(quat.rotate(ev.Q_HEAD_FROM_SENSOR, np.array([0, 1, 0])), [0, 0, -1])
