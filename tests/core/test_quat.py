"""riftd.core.quat's Euler angles and elementary rotations (the rest is exercised by the tracker's tests)."""

from __future__ import annotations

import numpy as np
import pytest

from riftd.core import quat


def test_about_axis_rotates_the_frame_axes_right_handed() -> None:
    q = quat.about_axis(np.pi / 2, 1)  # a quarter turn about +Y takes +Z to +X
    assert quat.rotate(q, [0.0, 0.0, 1.0]) == pytest.approx([1.0, 0.0, 0.0])
    assert quat.about_axis(np.zeros((5, 2)), 0).shape == (5, 2, 4)
    with pytest.raises(ValueError, match="axis"):
        quat.about_axis(0.1, 3)


def test_euler_yxz_composes_yaw_then_pitch_then_roll_and_inverts() -> None:
    rng = np.random.default_rng(1)
    ypr = rng.uniform([-np.pi, -1.5, -np.pi], [np.pi, 1.5, np.pi], (200, 3))
    q = quat.from_euler_yxz(ypr[:, 0], ypr[:, 1], ypr[:, 2])
    expect = quat.mul(
        quat.mul(quat.about_axis(ypr[:, 0], 1), quat.about_axis(ypr[:, 1], 0)), quat.about_axis(ypr[:, 2], 2)
    )
    assert q == pytest.approx(expect)
    assert quat.to_euler_yxz(q) == pytest.approx(ypr, abs=1e-9)
    assert quat.to_euler_yxz(quat.from_euler_yxz(0.3, np.pi / 2, 0.0))[1] == pytest.approx(np.pi / 2)


def test_matrix_of_unit_is_to_matrix_without_renormalising() -> None:
    q = quat.normalize([0.9, 0.1, -0.3, 0.2])
    assert quat.matrix_of_unit(q) == pytest.approx(quat.to_matrix(q))
    assert quat.matrix_of_unit(q) @ [1.0, 2.0, 3.0] == pytest.approx(quat.rotate(q, [1.0, 2.0, 3.0]))


def test_average_is_the_mean_rotation_whatever_the_signs() -> None:
    rng = np.random.default_rng(2)
    centre = quat.normalize([0.8, 0.2, -0.5, 0.1])
    q = quat.mul(centre, quat.exp_map(rng.normal(0, 0.01, (500, 3))))
    q[::2] *= -1  # q and -q are one rotation
    assert float(quat.angle_between(quat.average(q), centre)) < 2e-3
    assert quat.average(q)[0] >= 0
