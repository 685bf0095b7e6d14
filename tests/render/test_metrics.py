"""Image metrics: sanity on known pairs, masking, input validation, the bench-extra hint."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
from numpy.typing import NDArray
from riftd.render import metric_libs, metrics
from riftd.render.optics import Hmd

#: A reference image and a noisy copy, float32 [96, 128, 3] in [0, 1].
Pair = tuple[NDArray[np.float32], NDArray[np.float32]]


@pytest.fixture(scope="module")
def pair() -> Pair:
    rng = np.random.default_rng(3)
    y, x = np.mgrid[0:96, 0:128]
    ref = np.stack([(x % 16 < 8) * 0.8 + 0.1, y / 96.0, 0.5 + 0.4 * np.sin(x / 7.0)], axis=-1).astype(
        np.float32
    )
    noisy = np.clip(ref + rng.normal(0, 0.05, ref.shape), 0, 1).astype(np.float32)
    return ref, noisy


def test_identical_images(pair: Pair) -> None:
    ref, _ = pair
    assert metrics.psnr(ref, ref) == math.inf
    assert metrics.ssim(ref, ref) == pytest.approx(1.0)
    assert metrics.flip(ref, ref) == 0.0


def test_noise_lowers_quality_monotonically(pair: Pair) -> None:
    ref, noisy = pair
    worse = np.clip(ref + 2 * (noisy - ref), 0, 1)
    p1, p2 = metrics.psnr(ref, noisy), metrics.psnr(ref, worse)
    assert 20 < p1 < 32 and p2 < p1
    assert metrics.ssim(ref, worse) < metrics.ssim(ref, noisy) < 1.0
    assert 0 < metrics.flip(ref, noisy) < metrics.flip(ref, worse) < 1.0


def test_psnr_matches_its_definition(pair: Pair) -> None:
    ref, noisy = pair
    mse = np.mean((ref.astype(np.float64) - noisy) ** 2)
    assert metrics.psnr(ref, noisy) == pytest.approx(10 * np.log10(1.0 / mse), rel=1e-5)


def test_uint8_and_float_agree(pair: Pair) -> None:
    ref, noisy = pair
    r8, n8 = (np.round(a * 255).astype(np.uint8) for a in (ref, noisy))
    assert metrics.psnr(r8, n8) == pytest.approx(metrics.psnr(r8 / 255.0, n8 / 255.0), rel=1e-6)


def test_mask_restricts_the_error(pair: Pair) -> None:
    ref, noisy = pair
    img = ref.copy()
    img[:, 64:] = noisy[:, 64:]  # only the right half differs
    left = np.zeros(ref.shape[:2], bool)
    left[:, :40] = True
    assert metrics.psnr(ref, img, mask=left) == math.inf
    assert metrics.flip(ref, img, mask=left) < 0.2 * metrics.flip(ref, img)
    assert metrics.ssim(ref, img, mask=left) > metrics.ssim(ref, img)


def test_ppd_changes_flip(pair: Pair) -> None:
    ref, noisy = pair
    assert metrics.flip(ref, noisy, ppd=10) != metrics.flip(ref, noisy, ppd=67)


def test_dk2_viewing_condition() -> None:
    vc = metrics.dk2_viewing_condition(Hmd.load())
    assert vc["ppd"] == pytest.approx(9.5926, abs=1e-3)
    assert vc["vc"] == [0.036, 1920, 0.12576]


def test_bad_inputs_are_named(pair: Pair) -> None:
    ref, _ = pair
    with pytest.raises(ValueError, match="differ in shape"):
        metrics.psnr(ref, ref[:-1])
    with pytest.raises(ValueError, match="img has 1 non-finite"):
        bad = ref.copy()
        bad[0, 0, 0] = np.nan
        metrics.ssim(ref, bad)
    with pytest.raises(ValueError, match=r"ref must lie in \[0, 1\]"):
        metrics.flip(ref * 255, ref)
    with pytest.raises(ValueError, match="H x W x 3"):
        metrics.psnr(ref[..., 0], ref[..., 0])


def test_missing_package_names_the_bench_extra(pair: Pair, monkeypatch: pytest.MonkeyPatch) -> None:
    ref, noisy = pair
    monkeypatch.setitem(sys.modules, "flip_evaluator", None)  # makes `import flip_evaluator` fail
    with pytest.raises(metric_libs.MetricUnavailable, match=r"flip-evaluator.*riftd\[bench\]"):
        metrics.flip(ref, noisy)
