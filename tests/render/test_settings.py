"""RenderSettings: every field's range refused with its name, the sampled modes, and the frame stats
built from the GPU's counter layout (no GL needed)."""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np
import pytest
from riftd.render.frame_stats import CTR_HOLES, CTR_PER_EYE, CTR_RECONSTRUCTED, FrameInfo, frame_stats
from riftd.render.settings import DENSITY_RANGE, RENDER_SCALES, RenderSettings


@pytest.mark.parametrize(
    ("changes", "words"),
    [
        ({"mode": "wide"}, "mode must be one of"),
        ({"chroma": "cmy"}, "chroma must be one of"),
        ({"fov": "huge"}, "fov must be one of"),
        ({"density": DENSITY_RANGE[1] * 2}, "density must be in"),
        ({"density": math.nan}, "density must be in"),
        ({"baseline": "wrap"}, "baseline must be one of"),
        ({"tiers": (30.0, 10.0)}, "tiers must be 2 ascending"),
        ({"fovea_deg": -1.0}, "fovea_deg must be >= 0"),
        ({"falloff_deg": 0.0}, "falloff_deg must be > 0"),
        ({"spp": 9}, "spp must be 1..8"),
        ({"spp": 2, "mode": "adaptive"}, "spp > 1 only in full mode"),
        ({"min_spacing": 3}, "min_spacing must be 1, 2 or 4"),
        ({"scale": 3}, f"scale must be one of {RENDER_SCALES}"),
        ({"shader": "some"}, "shader must be 'scene' or 'all'"),
        ({"bvh": "maybe"}, "bvh must be one of"),
        ({"ipd_m": 0.5}, "ipd_m out of range"),
        ({"gaze": ((0.0, math.inf), (0.0, 0.0))}, "gaze must be"),
    ],
)
def test_out_of_range_fields_are_named(changes: dict[str, Any], words: str) -> None:
    with pytest.raises(ValueError, match="^RenderSettings: " + re.escape(words)):
        RenderSettings(**changes).validate()


def test_defaults_validate_and_the_sampled_modes() -> None:
    assert RenderSettings().validate() == RenderSettings()
    assert not RenderSettings().sampled and not RenderSettings(mode="conventional").sampled
    assert RenderSettings(mode="adaptive").sampled and RenderSettings(mode="foveated").sampled
    assert RenderSettings(min_spacing=2).sampled  # full mode on a coarser lattice: tiers and reconstruction


def _counts() -> np.ndarray:
    c = np.zeros((2, CTR_PER_EYE), np.int64)
    c[0, :9] = np.arange(1, 10)  # eye 0: tier-major (1x1 r g b, 2x2 r g b, 4x4 r g b)
    c[1, :9] = 10 * np.arange(1, 10)
    c[:, 9], c[:, 10] = (3, 4), (5, 6)  # shadow, reflection
    c[:, CTR_RECONSTRUCTED], c[:, CTR_HOLES] = (7, 8), (0, 1)
    return c


def test_frame_stats_sum_the_counters_by_eye_tier_and_channel() -> None:
    info = FrameInfo(frame=5, mode="adaptive", chroma="rgb", fov="sdk", scale=2, sampled=True)
    s = frame_stats(_counts(), info, math.nan, 2.5)
    assert s.rays["primary"] == 45 + 450 and s.rays["primary_by_eye"] == [45, 450]
    assert s.rays["primary_by_tier"] == {"1x1": 66, "2x2": 165, "4x4": 264}
    assert s.rays["primary_by_channel"] == {"r": 132, "g": 165, "b": 198}
    assert (s.rays["shadow"], s.rays["reflection"], s.pixels_reconstructed, s.holes) == (7, 11, 15, 1)
    assert (s.frame, s.mode, s.chroma, s.fov, s.scale) == (5, "adaptive", "rgb", "sdk", 2)
    d = s.as_dict()
    assert d["gpu_ms"] is None and d["wall_ms"] == 2.5  # NaN times are not JSON


def test_frame_stats_of_unsampled_and_conventional_frames_fold_tiers_and_channels() -> None:
    full = frame_stats(_counts(), FrameInfo(1, "full", "off", "panel", 1, False), 1.0, 1.0)
    assert full.rays["primary_by_tier"] == {"1x1": 66} and full.rays["primary_by_channel"] == {"rgb": 495}
    conv = frame_stats(_counts(), FrameInfo(1, "conventional", "rgb", "panel", 1, False), 1.0, 1.0)
    assert conv.rays["primary_by_channel"] == {"rgb": 495}  # the warp's taps are not rays


def test_frame_stats_of_matched_frames_read_the_supersampled_tier() -> None:
    c = _counts()
    c[:, 13:16] = ((0, 4, 0), (0, 8, 0))  # tier 3 (2x2 rays per pixel), green only
    s = frame_stats(c, FrameInfo(1, "matched", "off", "panel", 1, True), 1.0, 1.0)
    assert s.rays["primary_by_tier"] == {"1x1": 66, "2x2": 165, "4x4": 264, "ss2x2": 12}
    assert s.rays["primary"] == 495 + 12 and s.rays["primary_by_eye"] == [49, 458]
    adaptive = frame_stats(c, FrameInfo(1, "adaptive", "off", "panel", 1, True), 1.0, 1.0)
    assert "ss2x2" not in adaptive.rays["primary_by_tier"]  # only matched mode has the tier


def test_matched_settings_validate() -> None:
    assert RenderSettings(mode="matched", quality=0.5).validate().sampled
    bad = (
        RenderSettings(mode="matched", quality=0.0),
        RenderSettings(mode="matched", quality=math.inf),
        RenderSettings(mode="matched", min_spacing=2),
        RenderSettings(mode="matched", reconstruct="nearest"),
    )
    for s in bad:
        with pytest.raises(ValueError, match=r"quality|min_spacing|reconstruct"):
            s.validate()
