"""Temporal gap filling for the sampled modes (render/temporal.py cell_offset, k_accum.glsl SPARSE): the
offset order, ray counts equal to the analytic ones at every offset, convergence to the full mode's image
at a still pose, closer to the box reference than the bilinear frame by tier region, a history that
follows the head, identical replays and a reset on a settings change. On the DK2's optics at half
resolution per axis (``hmd.at_scale(2)``: a quarter of the rays)."""

from __future__ import annotations

import dataclasses

import moderngl
import numpy as np
import pytest
from numpy.typing import NDArray
from riftd.render import raycount
from riftd.render.optics import Hmd
from riftd.render.raycaster import Raycaster
from riftd.render.scene import Scene, parse_scene
from riftd.render.settings import RenderSettings
from riftd.render.temporal import cell_offset

from riftd.core import quat

SPARSE = RenderSettings(mode="adaptive", temporal="accumulate")
F64 = NDArray[np.float64]


def test_cell_offsets_cover_every_cell_and_stay_nested() -> None:
    offsets = [cell_offset(k) for k in range(32)]
    assert offsets[:16] == offsets[16:]  # a function of the frame index only
    assert offsets[0] == (0, 0)  # the first frame is the plain lattice
    assert len(set(offsets[:16])) == 16  # 16 frames: every pixel of a 4 x 4 cell
    for j in range(4):  # every run of 4 frames: every pixel of a 2 x 2 cell
        assert {(x % 2, y % 2) for x, y in offsets[4 * j : 4 * j + 4]} == {(0, 0), (0, 1), (1, 0), (1, 1)}


def test_sampled_modes_accumulate_on_the_panel_with_the_bilinear_fill_only() -> None:
    for mode in ("adaptive", "foveated", "matched"):
        for chroma in ("off", "resample"):
            assert RenderSettings(mode=mode, chroma=chroma, temporal="accumulate").validate().can_fill_gaps
    for bad in (
        RenderSettings(mode="adaptive", fov="sdk", temporal="accumulate"),
        RenderSettings(mode="foveated", reconstruct="cubic", temporal="accumulate"),
        RenderSettings(mode="matched", chroma="rgb", temporal="accumulate"),
        RenderSettings(mode="adaptive", scale=2, temporal="accumulate"),
    ):
        with pytest.raises(ValueError, match="temporal accumulate needs"):
            bad.validate()


@pytest.fixture(scope="module")
def scene(cheap_scene_toml: str) -> Scene:
    return parse_scene(cheap_scene_toml, "cheap.toml")


def _frame(ctx: moderngl.Context, hmd: Hmd, scene: Scene, s: RenderSettings, q: F64 | None = None) -> F64:
    rc = Raycaster(ctx, hmd, scene, s)
    rc.render(q)
    img = rc.read_image().astype(np.float64)
    rc.release()
    return img


def _pixel_tiers(rc: Raycaster) -> NDArray[np.int64]:
    """The tier of every grid pixel [h, 2 w] from the block tier map."""
    t = rc.tier_map().astype(np.int64)
    return np.concatenate([np.kron(t[e], np.ones((4, 4), np.int64)) for e in (0, 1)], axis=1)


@pytest.mark.gl
def test_still_frames_trace_every_pixel_with_the_analytic_counts(
    gl_ctx: moderngl.Context, hmd: Hmd, scene: Scene
) -> None:
    hmd = hmd.at_scale(2)
    expected = raycount.count_rays(hmd, "adaptive", "resample")  # the guard band's rays too
    rc = Raycaster(gl_ctx, hmd, scene, dataclasses.replace(SPARSE, chroma="resample"))
    first = None
    for k in range(16):  # every offset of the 4 x 4 and 2 x 2 cells
        stats = rc.render()
        assert stats.rays["primary"] == expected["primary"], k
        assert stats.rays["primary_by_tier"] == expected["primary_by_tier"], k
        assert stats.rays["primary_by_channel"] == expected["primary_by_channel"], k
        assert stats.pixels_reconstructed == expected["pixels_reconstructed"], k
        assert stats.holes == 0
        assert stats.temporal == {
            "history_valid": k > 0,
            "reset_reason": "start",
            "frames_accumulated": k + 1,
        }
        if first is None:
            first = rc.read_image().astype(np.float64)  # offset (0, 0): the bilinear frame
    assert first is not None
    converged = rc.read_image().astype(np.float64)
    tiers = _pixel_tiers(rc)
    full = _frame(gl_ctx, hmd, scene, RenderSettings(mode="full", chroma="resample"))
    # every pixel has its own ray (the history read in place): the full mode's image, but for the last
    # bit of the resolve's R / B taps of the history (the blend's float rounding, a few pixels)
    diff = np.abs(converged - full)
    assert diff.max() <= 1 and np.count_nonzero(diff) < 1e-4 * diff.size
    box = _frame(gl_ctx, hmd, scene, RenderSettings(mode="full", chroma="resample", spp=2))
    for t in (1, 2):  # the 2 x 2 and 4 x 4 regions: the point samples beat bilinear against the box
        m = tiers == t
        assert m.any()
        assert np.abs(converged - box)[m].mean() < 0.9 * np.abs(first - box)[m].mean(), t
    rc.update_settings(dataclasses.replace(SPARSE, chroma="resample"))  # the same: the history stays
    assert rc.render().temporal == {"history_valid": True, "reset_reason": "start", "frames_accumulated": 17}
    rc.update_settings(RenderSettings(mode="foveated", temporal="accumulate"))
    assert rc.render().temporal == {
        "history_valid": False,
        "reset_reason": "settings",
        "frames_accumulated": 1,
    }
    rc.release()


@pytest.mark.gl
def test_the_sparse_history_follows_the_head_and_replays_identically(
    gl_ctx: moderngl.Context, hmd: Hmd, scene: Scene
) -> None:
    """4 frames at pose A, then one at B (3 deg of yaw, 1 of pitch; the eyes move with the head): closer
    to the box reference at B than the bilinear frame at B in every sampled region (measured: 2.57
    against 4.08 8-bit steps at 2 x 2, 2.25 against 2.84 at 4 x 4), and nowhere near A's picture."""
    hmd = hmd.at_scale(2)
    a = quat.from_euler_yxz(0.0, 0.0, 0.0)
    b = quat.normalize(quat.from_euler_yxz(np.radians(3.0), np.radians(1.0), 0.0))
    moved = []
    for _ in range(2):
        rc = Raycaster(gl_ctx, hmd, scene, SPARSE)
        for _ in range(4):
            rc.render(a)
        stats = rc.render(b)
        assert stats.temporal is not None and stats.temporal["history_valid"]
        moved.append(rc.read_image().astype(np.float64))
        tiers = _pixel_tiers(rc)
        rc.release()
    assert np.array_equal(moved[0], moved[1])  # no clock, no randomness
    bilinear = _frame(gl_ctx, hmd, scene, RenderSettings(mode="adaptive"), b)
    box = _frame(gl_ctx, hmd, scene, RenderSettings(mode="full", spp=2), b)
    for t in (1, 2):
        m = tiers == t
        err, base = np.abs(moved[0] - box)[m].mean(), np.abs(bilinear - box)[m].mean()
        assert err < 0.95 * base, (t, err, base)
    at_a = _frame(gl_ctx, hmd, scene, RenderSettings(mode="full"), a)
    assert np.abs(moved[0] - box).mean() < 0.5 * np.abs(at_a - box).mean()
