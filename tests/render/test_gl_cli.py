"""`riftd render` end to end (AOV file layout, PNG, error messages) and the bench report's bookkeeping."""

from __future__ import annotations

import numpy as np
import pytest

from riftd.cli import main


@pytest.mark.gl
def test_render_writes_the_raydir_aov_and_a_png(tmp_path, capsys, flat_scene_toml):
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
    assert '"primary": 2073600' in capsys.readouterr().out


def test_render_reports_bad_input(tmp_path, capsys, flat_scene_toml):
    bad = tmp_path / "bad.toml"
    bad.write_text(flat_scene_toml.replace("radius = 1.0", "radius = -1.0"))
    assert main(["render", "--scene", str(bad), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert "bad.toml:7" in err and "spheres[0].radius" in err
    assert main(["render", "--scene", str(bad), "--aov", "raydir", "--out", str(tmp_path / "x.png")]) == 2
    assert ".npy" in capsys.readouterr().err
    assert main(["render", "--scene", "no-such-scene", "--out", str(tmp_path / "x.png")]) == 2
    assert "no such scene file" in capsys.readouterr().err


def test_bench_render_targets_and_report():
    from riftd.bench import render as bench

    rows = bench.configurations(True, {"adaptive_radii_deg": [30.0, 45.0], "falloff_deg": 8.0})
    fake = []
    for i, r in enumerate(rows):
        primary = 3_453_804 if r["group"] == "conventional" else 700_000
        fake.append(
            {
                **r,
                "rays": {"primary": primary, "shadow": 0, "reflection": 0},
                "wall_ms": 100.0 + i,
                "gpu_ms": None,
                "psnr": 20.0,
                "ssim": 0.9,
                "flip": 0.05 if r["group"] != "conventional" else 0.08,
            }
        )
    res = {
        "rows": fake,
        "scene": "t",
        "frames": 1,
        "reference": {"spp": 4, "rays": {"primary": 1}, "wall_ms": 1.0},
        "machine": {"renderer": "x", "gl_version": "y", "cpus": 2, "platform": "z"},
    }
    t = bench.targets(res)
    assert t["baseline"] == "conventional d=1 rgb"
    assert t["adaptive_off_ray_ratio"] == round(700_000 / 3_453_804, 3) and t["adaptive_off_meets"]
    assert not t["direct_resample_meets"]  # 100+ ms vs ~100 ms: ratio ~1
    res["targets"] = t
    text = bench.report(res)
    assert "| conventional d=1 rgb |" in text and "not met" in text
