"""The daemon's seams: ray counts normalised at the renderer boundary, the frame object the API serves."""

from __future__ import annotations

import numpy as np
import pytest

from riftd.core.contracts import FrameRecord, PoseSnapshot, empty_rays, pose_json, ray_counts


def test_ray_counts_become_plain_ints_and_missing_ones_are_zero() -> None:
    rays = ray_counts(
        {
            "primary": np.int64(12),
            "primary_by_eye": [np.int32(5), 7],
            "primary_by_tier": {"1x1": np.uint32(12)},
            "shadow": 3,
        }
    )
    assert rays == {
        "primary": 12,
        "primary_by_eye": [5, 7],
        "primary_by_tier": {"1x1": 12},
        "primary_by_channel": {},
        "shadow": 3,
        "reflection": 0,
    }
    assert all(type(v) is int for v in (rays["primary"], *rays["primary_by_eye"], rays["shadow"]))
    assert ray_counts({}) == empty_rays()


@pytest.mark.parametrize(
    ("rays", "what"),
    [
        ({"primary": 1.5}, "primary"),
        ({"shadow": True}, "shadow"),
        ({"primary_by_eye": 3}, "primary_by_eye"),
        ({"primary_by_tier": {"1x1": "many"}}, "primary_by_tier"),
        ({"primary_by_channel": [1, 2]}, "primary_by_channel"),
    ],
)
def test_a_ray_count_that_is_not_a_count_is_named(rays: dict[str, object], what: str) -> None:
    with pytest.raises(TypeError, match=what):
        ray_counts(rays)


def test_frame_record_json_leaves_out_what_a_frame_did_not_have() -> None:
    rec = FrameRecord(index=3, t=1.5)
    out = rec.to_json()
    assert out["index"] == 3 and out["rays"] == empty_rays() and out["presented"] is None
    for key in ("t_latch_host", "t_present", "frame_id", "governor", "first_pixel_green"):
        assert key not in out
    rec.update({"frame_id": 3, "t_present": 2.0})
    assert rec.to_json()["frame_id"] == 3
    with pytest.raises(KeyError, match="no field 'colour'"):
        rec.update({"colour": "red"})
    rec.rays["primary"], rec.rays["shadow"], rec.rays["reflection"] = 5, 2, 1
    assert rec.rays_total == 8


def test_pose_json_is_plain_floats() -> None:
    snap = PoseSnapshot(10.0, 1.25, (1.0, 0.0, 0.0, 0.0), (0.0, 0.5, 0.0), 7, "connected")
    assert snap.to_json() == {
        "t": 1.25,
        "q": [1.0, 0.0, 0.0, 0.0],
        "angular_velocity": [0.0, 0.5, 0.0],
        "predicted": False,
    }
    out = pose_json(np.float64(2.0), np.array([1.0, 0, 0, 0]), np.zeros(3), True)
    assert out["predicted"] is True and type(out["t"]) is float
