"""The one typed wrapper of the image-metric packages: scikit-image's metrics (unannotated functions)
and flip-evaluator (no type information).

Both belong to the ``bench`` extra and are imported here lazily, inside the functions, so the runtime
never needs them; a missing one raises ``MetricUnavailable`` naming the package and the extra. Images
are float32 H x W x 3 in [0, 1] (render/metrics.py checks them).
"""

from __future__ import annotations

import importlib
from types import ModuleType

import numpy as np
from numpy.typing import NDArray

BENCH_HINT = "install the bench extra: pip install 'riftd[bench]' (or: make test)"

F32 = NDArray[np.float32]


class MetricUnavailable(ImportError):
    """A metric's package is missing; the message names the `bench` extra."""


def _require(module: str, package: str) -> ModuleType:
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MetricUnavailable(
            f"{package} is needed for this image metric but is not installed; {BENCH_HINT}"
        ) from exc


def peak_signal_noise_ratio(ref: F32, img: F32) -> float:
    """scikit-image's PSNR in dB (data range 1)."""
    skm = _require("skimage.metrics", "scikit-image")
    return float(skm.peak_signal_noise_ratio(ref, img, data_range=1.0))


def structural_similarity(ref: F32, img: F32) -> tuple[float, NDArray[np.float64]]:
    """scikit-image's SSIM (7x7 window, colour channels): (the mean, the map [H, W, 3])."""
    skm = _require("skimage.metrics", "scikit-image")
    mean, full = skm.structural_similarity(ref, img, channel_axis=-1, data_range=1.0, full=True)
    return float(mean), np.asarray(full, dtype=np.float64)


def flip_error_map(ref: F32, img: F32, ppd: float) -> tuple[F32, float]:
    """flip-evaluator's LDR FLIP error map [H, W] and the ppd it says it used."""
    fe = _require("flip_evaluator", "flip-evaluator")
    err, _, params = fe.evaluate(
        ref, img, "LDR", inputsRGB=True, applyMagma=False, parameters={"ppd": float(ppd)}
    )
    used = params.get("ppd", ppd) if isinstance(params, dict) else ppd
    return np.asarray(err, dtype=np.float32).reshape(ref.shape[:2]), float(used)
