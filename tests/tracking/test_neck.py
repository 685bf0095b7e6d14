"""The neck model: eye positions from head orientation (LibOVR's defaults)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from riftd.core import quat
from riftd.tracking import NeckModel, Tracker


def test_neck_model_eye_positions() -> None:
    neck = NeckModel()
    left, right = neck.eye_positions(np.array([1.0, 0, 0, 0]))
    assert np.allclose(left, [-0.032, 0.075, -0.0805]) and np.allclose(right, [0.032, 0.075, -0.0805])
    # yawed 90° left: the eyes are now toward world -X, the right eye in front (-Z side is... -X forward)
    q = quat.from_axis_angle(np.array([0, 1, 0]), math.pi / 2)
    left, right = Tracker("6d", neck=NeckModel(ipd_m=0.07)).eye_positions(q)
    assert np.allclose(0.5 * (left + right), [-0.0805, 0.075, 0.0])
    assert np.linalg.norm(right - left) == pytest.approx(0.07)
    assert np.allclose(right - left, [0, 0, -0.07])
    l2, _ = neck.eye_positions(q, ipd_m=0.06)
    assert np.linalg.norm(l2 - 0.5 * (left + right)) == pytest.approx(0.03)
    with pytest.raises(ValueError):
        neck.eye_positions(q, ipd_m=float("nan"))
