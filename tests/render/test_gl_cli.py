"""`riftd render` end to end (AOV file layout, PNG, error messages) and the bench report's bookkeeping."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from riftd.cli.main import main


@pytest.mark.gl
def test_render_writes_the_raydir_aov_and_a_png(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flat_scene_toml: str
) -> None:
    scene = tmp_path / "flat.toml"
    scene.write_text(flat_scene_toml)
    out = tmp_path / "raydir.npy"
    assert (
        main(
            [
                "render",
                "--scene",
                str(scene),
                "--aov",
                "raydir",
                "--mode",
                "adaptive",
                "--fov",
                "sdk",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    a = np.load(out)
    assert a.shape == (1080, 1920, 3, 3) and a.dtype == np.float32
    traced = ~np.isnan(a).any(axis=(2, 3))
    assert 0.1 < traced.mean() < 0.5  # adaptive inside the SDK FOV
    assert np.allclose(np.linalg.norm(a[traced], axis=-1), 1.0, atol=1e-5)
    assert np.abs(a[traced][:, 0] - a[traced][:, 1]).max() > 1e-3  # AOVs default to chroma rgb: R != G
    png = tmp_path / "frame.png"
    assert main(["render", "--scene", str(scene), "--chroma", "resample", "--out", str(png), "--stats"]) == 0
    from PIL import Image

    img = np.asarray(Image.open(png))
    assert img.shape == (1080, 1920, 3) and img.max() > 0
    printed = capsys.readouterr().out
    assert '"g": 2073600' in printed  # one green ray per pixel (plus the guard band's own blue rays)


def test_render_reports_bad_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flat_scene_toml: str
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(flat_scene_toml.replace("radius = 1.0", "radius = -1.0"))
    assert main(["render", "--scene", str(bad), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert "bad.toml:7" in err and "spheres[0].radius" in err
    assert main(["render", "--scene", str(bad), "--aov", "raydir", "--out", str(tmp_path / "x.png")]) == 2
    assert ".npy" in capsys.readouterr().err
    assert main(["render", "--scene", "no-such-scene", "--out", str(tmp_path / "x.png")]) == 2
    assert "no such scene file" in capsys.readouterr().err


def test_bench_render_targets_and_report() -> None:
    from riftd.cli.bench import render as bench
    from riftd.cli.bench import render_report

    samp = {"adaptive_radii_deg": [30.0, 45.0], "falloff_deg": 8.0, "matched_quality": 1.0}
    rows = bench.configurations(True, samp)
    labels = [r["label"] for r in rows]
    assert "matched q=1 resample" in labels and "matched q=1 resample cubic" in labels
    assert "adaptive 30/45 resample cubic" in labels
    assert "adaptive 30/45 resample taa" in labels and "foveated falloff 8 resample taa" in labels
    rounds = 5
    fake = []
    for i, r in enumerate(rows):
        conv = r["group"].startswith("conventional")
        flip = 0.08 if conv else 0.05
        region = {"pixels": 10, "flip": flip, "psnr": 30.0, "ssim": 0.9, "mae_rgb": [1.0, 1.0, 1.0]}
        # conventional ~100 ms with a wide spread; direct rows 60-69 ms, tight
        walls = (
            [100.0 + 10 * k for k in range(rounds)] if conv else [60.0 + i * 0.5 + k for k in range(rounds)]
        )
        fake.append(
            {
                **r,
                "rays": {"primary": 3_453_804 if conv else 700_000, "shadow": 0, "reflection": 0},
                "wall_ms_rounds": walls,
                "cpu_ms_rounds": walls,
                "wall_ms": render_report.spread(walls),
                "cpu_ms": render_report.spread(walls),
                "gpu_ms": None,
                "errors": {
                    ref: {n: dict(region) for n in ("all", "ecc<30", "edge12px")}
                    for ref in render_report.REFS
                },
                "flip": flip,
                "psnr": 30.0,
                "ssim": 0.9,
            }
        )
    res = {
        "rows": fake,
        "scene": "t",
        "rounds": rounds,
        "gpu_timer": False,
        "regions": ["all", "ecc<30", "edge12px"],
        "reference": {"box": {"spp": 4, "rays": {"primary": 1}}, "exact": {"spp": 1, "rays": {"primary": 1}}},
        "machine": {"renderer": "x", "gl_version": "y", "cpus": 2, "platform": "z"},
    }
    t = render_report.targets(res)
    assert t["baseline"] == render_report.BASELINE
    # paired per-round ratios: direct off (row 3: 61.5 + k) over conventional (100 + 10 k)
    r = t["direct_off_time_ratio"]
    assert r["min"] == pytest.approx(65.5 / 140) and r["max"] == pytest.approx(61.5 / 100)
    assert not t["direct_off_meets"]  # 0.615 at the worse end misses <= 0.6, though the median meets it
    assert r["median"] < 0.6
    assert t["adaptive_ray_ratio"] == pytest.approx(700_000 / 3_453_804) and t["adaptive_meets"]
    # every conventional point is beaten: lower FLIP and slowest direct round <= fastest conventional
    assert all(b["beaten_by"] for b in t["beaten"]["box"])
    assert t["matched"]["matched q=1 resample"]["ray_ratio"] == pytest.approx(700_000 / 3_453_804)
    res["targets"] = t
    text = render_report.report(res)
    assert f"| {render_report.BASELINE} |" in text and "not met" in text and "[" in text
    # each cubic row against its bilinear twin, by region
    recon = text.split("## Reconstruction by region")[1].split("##")[0]
    assert "| adaptive 30/45 resample | " in recon and "| matched q=1 resample | " in recon
    assert "0.0500 -> 0.0500" in recon and "30.00 -> 30.00" in recon
    # each sparse row with temporal gap filling against its bilinear twin, by region
    taa = text.split("## Reconstruction by region: bilinear -> taa")[1].split("##")[0]
    assert "| adaptive 30/45 resample | " in taa and "| matched q=1 resample | " in taa
    assert "matched q=1 resample taa" in t["temporal"]


@pytest.mark.gl
def test_render_accumulates_frames_with_temporal(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], cheap_scene_toml: str
) -> None:
    """``--temporal accumulate --frames N``: N jittered frames at the pose, the last written, its state
    in --stats; frame 0 of an accumulation is the pixel-centre frame, so one frame equals --temporal off;
    and the option is refused (one line) where the settings cannot accumulate."""
    scene = tmp_path / "cheap.toml"
    scene.write_text(cheap_scene_toml)
    import json

    from PIL import Image

    def render(*extra: str) -> tuple[np.ndarray, dict[str, object]]:
        out = tmp_path / "f.png"
        assert main(["render", "--scene", str(scene), "--out", str(out), "--stats", *extra]) == 0
        printed = capsys.readouterr().out
        return np.asarray(Image.open(out)), json.loads(printed)

    plain, st0 = render()
    one, st1 = render("--temporal", "accumulate")
    four, st4 = render("--temporal", "accumulate", "--frames", "4")
    assert st0["temporal"] is None
    assert st1["temporal"] == {"history_valid": False, "reset_reason": "start", "frames_accumulated": 1}
    assert st4["temporal"] == {"history_valid": True, "reset_reason": "start", "frames_accumulated": 4}
    assert np.array_equal(one, plain)
    assert not np.array_equal(four, plain)  # the checker's edges averaged over 4 sub-pixel offsets
    assert (
        main(
            [
                "render",
                "--scene",
                str(scene),
                "--out",
                str(tmp_path / "x.png"),
                "--temporal",
                "accumulate",
                "--mode",
                "adaptive",
                "--fov",
                "sdk",
            ]
        )
        == 2
    )
    assert "temporal accumulate needs" in capsys.readouterr().err
    assert main(["render", "--scene", str(scene), "--out", str(tmp_path / "x.png"), "--frames", "0"]) == 2
    assert "--frames must be" in capsys.readouterr().err
