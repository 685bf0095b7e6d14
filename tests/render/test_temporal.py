"""Temporal accumulation (render/temporal.py, k_accum.glsl): the jitter sequence, the lens model's inverse
table, the state in the frame stats and its resets, determinism, convergence towards the box filter, and
a reprojection that follows the head."""

from __future__ import annotations

from collections.abc import Iterator

import moderngl
import numpy as np
import pytest
from numpy.typing import NDArray
from riftd.render.optics import Hmd
from riftd.render.raycaster import Raycaster
from riftd.render.scene import Scene, parse_scene
from riftd.render.settings import RenderSettings
from riftd.render.temporal import inverse_radius_table, jitter

from riftd.core import quat
from riftd.core.contracts import TemporalReport

TAA = RenderSettings(mode="full", chroma="resample", temporal="accumulate")
# The checker near the horizon and the ball's outline: where one ray per pixel aliases (rows, columns of
# the 1080 x 1920 panel; scaled for a panel at a render scale).
CROP = (slice(380, 700), slice(200, 760))


def test_jitter_is_a_low_discrepancy_sequence_of_the_frame_index() -> None:
    pts = np.array([jitter(k) for k in range(64)])
    assert ((pts >= -0.5) & (pts < 0.5)).all()
    assert jitter(0) == (0.0, 0.0)  # the first frame is the plain point-sampled one
    assert [jitter(k) for k in range(8)] == [jitter(k) for k in range(8)]  # no state, no clock
    # R2: every cell of a 4 x 4 grid over the pixel gets at least one of the first 16 offsets' neighbours
    cells = np.floor((pts[:32] + 0.5) * 4).astype(int)
    assert len({(int(a), int(b)) for a, b in cells}) == 16
    assert np.abs(pts.mean(axis=0)).max() < 0.02  # centred on the pixel: no drift of the average


def test_inverse_radius_table_maps_every_pixel_back_to_itself(hmd: Hmd) -> None:
    table, t_max = inverse_radius_table(hmd)
    vw, vh = hmd.viewport_size
    for eye in (0, 1):
        x0 = hmd.viewport_x0(eye)
        ys, xs = np.mgrid[0:vh:5, 0:vw:5] + 0.5
        xs = xs + x0
        tan = hmd.forward(xs, ys, eye)[..., 1, :]
        t = np.hypot(tan[..., 0], tan[..., 1])
        assert t.max() < t_max  # the farthest corner is inside the table
        r = np.interp(t / t_max * (len(table) - 1), np.arange(len(table)), table.astype(np.float64))
        cx, cy = hmd.model_centre_px(eye)
        err_px = np.abs(r - np.hypot(xs - cx, ys - cy) / hmd.px_per_tan) * hmd.px_per_tan
        assert err_px.max() < 0.02


def test_temporal_needs_the_full_one_ray_per_pixel_mode() -> None:
    for bad in (
        RenderSettings(mode="adaptive", chroma="resample", fov="sdk", temporal="accumulate"),
        RenderSettings(mode="foveated", reconstruct="cubic", temporal="accumulate"),
        RenderSettings(mode="full", min_spacing=2, temporal="accumulate"),
        RenderSettings(mode="full", chroma="rgb", temporal="accumulate"),
        RenderSettings(mode="full", chroma="resample", scale=2, temporal="accumulate"),
        RenderSettings(mode="full", temporal="sometimes"),
    ):
        with pytest.raises(ValueError, match="temporal"):
            bad.validate()


@pytest.fixture(scope="module")
def scene(cheap_scene_toml: str) -> Scene:
    return parse_scene(cheap_scene_toml, "cheap.toml")


@pytest.fixture(scope="module")
def taa(gl_ctx: moderngl.Context, hmd: Hmd, scene: Scene) -> Iterator[Raycaster]:
    r = Raycaster(gl_ctx, hmd, scene, TAA)
    yield r
    r.release()


def _mae(a: NDArray[np.uint8], b: NDArray[np.uint8]) -> float:
    k = max(1, 1080 // a.shape[0])  # 1 on the panel, 2 on the half-resolution one
    crop = tuple(slice(c.start // k, c.stop // k) for c in CROP)
    return float(np.abs(a[crop].astype(np.float64) - b[crop].astype(np.float64)).mean())


@pytest.mark.gl
def test_state_is_reported_and_reset_on_a_settings_change(taa: Raycaster) -> None:
    first = taa.render()
    assert first.temporal == {"history_valid": False, "reset_reason": "start", "frames_accumulated": 1}
    second = taa.render()
    assert second.temporal == {"history_valid": True, "reset_reason": "start", "frames_accumulated": 2}
    assert second.holes == 0
    taa.update_settings(TAA)  # the same settings keep the history
    assert taa.render().temporal == {"history_valid": True, "reset_reason": "start", "frames_accumulated": 3}
    taa.update_settings(RenderSettings(mode="full", chroma="resample"))
    assert taa.render().temporal is None
    taa.update_settings(TAA)
    assert taa.render().temporal == {
        "history_valid": False,
        "reset_reason": "settings",
        "frames_accumulated": 1,
    }
    assert taa.render().as_dict()["temporal"] == {
        "history_valid": True,
        "reset_reason": "settings",
        "frames_accumulated": 2,
    }


@pytest.mark.gl
def test_still_frames_converge_towards_the_box_filter_and_replay_identically(
    gl_ctx: moderngl.Context, hmd: Hmd, scene: Scene
) -> None:
    hmd = hmd.at_scale(2)  # the DK2's optics on a half-resolution panel: a quarter of the rays
    ref_rc = Raycaster(gl_ctx, hmd, scene, RenderSettings(mode="full", chroma="resample", spp=3))
    ref_rc.render()
    box = ref_rc.read_image()
    ref_rc.release()
    images = []
    for _ in range(2):  # two renderers, the same frames: the same images (no clock, no randomness)
        rc = Raycaster(gl_ctx, hmd, scene, TAA)
        rc.render()
        point = rc.read_image()  # frame 0: jitter (0, 0), the point-sampled frame
        for _ in range(5):
            rc.render()
        images.append(rc.read_image())
        rc.release()
    assert np.array_equal(images[0], images[1])
    # 6 jittered frames average the pixel's footprint: closer to the 9-sample box than one ray (which
    # without accumulation they would equal, ratio 1)
    assert _mae(images[0], box) < 0.75 * _mae(point, box)


@pytest.mark.gl
def test_the_history_follows_the_head(gl_ctx: moderngl.Context, hmd: Hmd, scene: Scene) -> None:
    """Accumulated at pose A, then one frame at pose B (3 deg of yaw and 1 of pitch; the eyes move with
    the head): nearer a history accumulated at B itself than one point-sampled frame at B is, and far
    nearer it than to A's picture (a history left in place would drag A's checker and ball edge along:
    measured with 6 frames: 3.3 8-bit steps against 1.45). On the DK2's optics at half resolution per
    axis (a quarter of the rays): the footprints double, the reprojection is the same."""
    hmd = hmd.at_scale(2)
    a = quat.from_euler_yxz(0.0, 0.0, 0.0)
    b = quat.normalize(quat.from_euler_yxz(np.radians(3.0), np.radians(1.0), 0.0))
    settled = {}
    moving = Raycaster(gl_ctx, hmd, scene, TAA)
    for key, q in (("a", a), ("b", b)):
        rc = Raycaster(gl_ctx, hmd, scene, TAA)
        for _ in range(4):
            rc.render(q)
        settled[key] = rc.read_image()
        rc.release()
    for _ in range(4):
        moving.render(a)
    stats = moving.render(b)
    moved = moving.read_image()
    moving.release()
    assert stats.temporal is not None and stats.temporal["history_valid"]
    plain = Raycaster(gl_ctx, hmd, scene, RenderSettings(mode="full", chroma="resample"))
    plain.render(b)
    point_b = plain.read_image()
    plain.release()
    reprojected = _mae(moved, settled["b"])
    assert reprojected < 0.85 * _mae(point_b, settled["b"]), (reprojected, _mae(point_b, settled["b"]))
    assert reprojected < 0.5 * _mae(settled["a"], settled["b"])


@pytest.mark.gl
def test_aov_retrace_is_not_jittered(taa: Raycaster, hmd: Hmd) -> None:
    taa.update_settings(TAA)
    for _ in range(2):
        before = taa.render().temporal  # jittered frames (k >= 1 is off the pixel centre)
    assert before is not None and before["frames_accumulated"] >= 2
    d = taa.aov("raydir")[..., 1, :]  # green, eye frame
    ref = hmd.raydir()[..., 1, :]
    angle = np.degrees(np.arctan2(np.linalg.norm(np.cross(d, ref), axis=-1), (d * ref).sum(-1)))
    assert angle.max() < 0.01
    after = taa.render()
    assert after.temporal is not None  # the re-trace left the history alone: one frame more, still valid
    assert after.temporal["frames_accumulated"] == before["frames_accumulated"] + 1
    assert after.temporal["history_valid"]


def test_the_frame_record_carries_the_state_only_when_there_is_one() -> None:
    from riftd.core.contracts import FrameRecord, RenderResult, empty_rays

    state: TemporalReport = {"history_valid": True, "reset_reason": "settings", "frames_accumulated": 7}
    result = RenderResult(empty_rays(), 0, 0.0, 1.0, temporal=state)
    assert RenderResult.of(result).temporal == state  # a presenting wrapper keeps it
    record = FrameRecord(index=3, t=0.04)
    assert "temporal" not in record.to_json()  # not accumulating: the API's frame object is unchanged
    record.temporal = result.temporal
    assert record.to_json()["temporal"] == state


def test_motion_sequence_bookkeeping() -> None:
    from riftd.cli.bench.render_motion import head_path, motion_report, motion_targets

    q = head_path(4)
    assert np.allclose(q[0], [1.0, 0.0, 0.0, 0.0])
    step = np.degrees(quat.angle_between(q[0], q[1]))
    assert 0.7 < float(step) < 0.9  # 60 deg/s of yaw and 15 of pitch at 75 Hz: 0.82 deg per frame

    def row(
        label: str, group: str, flips: list[float], flicker: float, cpu: list[float]
    ) -> dict[str, object]:
        return {
            "label": label,
            "group": group,
            "settings": {},
            "flip_frames": flips,
            "flip_mean": float(np.mean(flips)),
            "flip_worst": max(flips),
            "flicker": flicker,
            "cpu_ms_frames": cpu,
            "cpu_ms": {"median": float(np.median(cpu)), "min": min(cpu), "max": max(cpu), "n": len(cpu)},
        }

    motion = {
        "fps": 75.0,
        "yaw_dps": 60.0,
        "pitch_dps": 15.0,
        "warmup": 2,
        "frames": 2,
        "rows": [
            row("conv", "conventional", [0.05, 0.06], 3.0, [100.0, 110.0]),
            row("good", "temporal", [0.04, 0.05], 2.5, [80.0, 95.0]),
            row("slow", "temporal", [0.03, 0.04], 2.0, [90.0, 101.0]),  # slowest frame > conv's fastest
            row("flickers", "direct", [0.04, 0.05], 3.5, [60.0, 61.0]),
            row("worse frame", "direct", [0.03, 0.065], 2.0, [60.0, 61.0]),
        ],
    }
    t = motion_targets(motion, "conv")
    assert t["beaten_by"] == ["good"]
    text = "\n".join(motion_report(motion, t))
    assert "| good | 88 [80-95] | 0.0450 | 0.0500 | 2.500 |" in text and "in motion" in text
