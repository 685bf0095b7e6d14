"""Latency histograms (matplotlib, from the ``bench`` extra)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from riftd.latency.panel import ScanTiming


def plot_histogram(matches: NDArray[np.void], path: str | Path, timing: ScanTiming | None = None) -> None:
    """Histograms (matplotlib, bench extra) of ``matches`` (MATCH_DTYPE rows): motion-to-photon on top, the
    stages it is made of below.

    Each panel shares one set of bins up to the 99.5th percentile, so a narrow peak stays visible; what
    lies beyond is counted in the legend, not dropped silently.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise RuntimeError("the latency plot needs matplotlib: pip install 'riftd[bench]'") from exc
    panels = (
        (("imu_to_midscan_s", "IMU sample -> mid scan-out"), ("imu_to_vsync_s", "IMU sample -> vsync")),
        (
            ("present_to_vsync_s", "present -> vsync"),
            ("dispatch_to_present_s", "dispatch -> present"),
            ("imu_to_pose_s", "IMU sample -> pose read"),
            ("pose_to_dispatch_s", "pose read -> dispatch"),
        ),
    )
    fig, axes = plt.subplots(2, 1, figsize=(8, 6.5))
    for ax, series in zip(axes, panels, strict=True):
        data = [(label, matches[name][np.isfinite(matches[name])] * 1e3) for name, label in series]
        data = [(label, v) for label, v in data if v.size]
        if not data:
            ax.set_visible(False)
            continue
        allv = np.concatenate([v for _, v in data])
        lo = min(0.0, float(np.min(allv)))
        hi = float(np.percentile(allv, 99.5)) * 1.1 + 0.5
        bins = np.linspace(lo, hi, 80)
        for label, v in data:
            beyond = int(np.count_nonzero(v > hi))
            extra = f", {beyond} beyond {hi:.0f} ms" if beyond else ""
            ax.hist(
                np.clip(v, lo, hi), bins=bins, alpha=0.6, label=f"{label} (p50 {np.median(v):.2f} ms{extra})"
            )
        ax.set_xlabel("ms")
        ax.set_ylabel("frames")
        ax.legend(fontsize=8)
    title = f"riftd latency, {len(matches)} matched frames"
    if timing is not None:
        title += f" ({timing.refresh_hz:g} Hz panel, mid scan-out = vsync + {timing.mid_scan_s * 1e3:.2f} ms)"
    axes[0].set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
