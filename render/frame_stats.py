"""One frame's accounting: the GPU's atomic counters read back into ``FrameStats``.

The counter layout is shaders/counter_slots.glsl's: per eye 16 uints, slots 0-8 the primary rays by
(tier, channel), then shadow and reflection rays, reconstructed pixels and holes; slots 13-15 the matched
mode's supersampled tier by channel.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import TypedDict

import numpy as np
from numpy.typing import NDArray

from riftd.core.contracts import JsonObject, TemporalReport

# Counter slots, as in shaders/counters.glsl: per eye 16 uints.
CTR_PER_EYE, CTR_SHADOW, CTR_REFLECTION, CTR_RECONSTRUCTED, CTR_HOLES = 16, 9, 10, 11, 12
CTR_SS = 13  # slots 13-15: the supersampled tier (matched mode, 2x2 rays per pixel) by channel
TIER_NAMES = ("1x1", "2x2", "4x4")
SS_TIER_NAME = "ss2x2"


class RayCounts(TypedDict):
    """``FrameStats.rays``: the names riftd.render.raycount.count_rays gives its expectations."""

    primary: int
    primary_by_eye: list[int]
    primary_by_tier: dict[str, int]
    primary_by_channel: dict[str, int]
    shadow: int
    reflection: int


@dataclass
class FrameStats:
    """One frame's exact accounting (GPU atomics) and timing.

    ``gpu_ms`` is the timer-query time (NaN where the driver cannot time compute work, e.g. llvmpipe);
    ``wall_ms`` the host time of render() including the counter read-back (a full sync).
    ``holes``: displayed pixels without a value (always 0 unless reconstruction is broken).
    ``temporal``: temporal accumulate's state after the frame (render/temporal.py TemporalReport:
    history_valid, reset_reason, frames_accumulated), else None.
    """

    rays: RayCounts
    pixels_reconstructed: int
    gpu_ms: float
    wall_ms: float
    holes: int = 0
    frame: int = 0
    mode: str = ""
    chroma: str = ""
    fov: str = ""
    scale: int = 1  # grid scale the frame was traced at (counts refer to that grid)
    extra: dict[str, object] = field(default_factory=dict)
    temporal: TemporalReport | None = None

    def as_dict(self) -> JsonObject:
        """Plain JSON-able dict (NaN times become None)."""
        d = asdict(self)
        for k in ("gpu_ms", "wall_ms"):
            if not math.isfinite(d[k]):
                d[k] = None
        return d


@dataclass(frozen=True)
class FrameInfo:
    """What a frame was rendered with, for its stats: the settings' names and the grid it traced."""

    frame: int
    mode: str
    chroma: str
    fov: str
    scale: int
    sampled: bool  # tiered lattices (the by-tier counts mean something)


def read_counters(raw: bytes) -> NDArray[np.int64]:
    """The counter buffer's bytes as int64 [2 eyes, CTR_PER_EYE]."""
    return np.frombuffer(raw, dtype=np.uint32).reshape(2, CTR_PER_EYE).astype(np.int64)


def frame_stats(counts: NDArray[np.int64], info: FrameInfo, gpu_ms: float, wall_ms: float) -> FrameStats:
    """FrameStats from the counters [2 eyes, CTR_PER_EYE] (read_counters)."""
    prim = counts[:, :9].reshape(2, 3, 3)  # eye, tier, channel
    names: tuple[str, ...] = TIER_NAMES
    if info.mode == "matched":
        prim = np.concatenate([prim, counts[:, None, CTR_SS : CTR_SS + 3]], axis=1)
        names = (*TIER_NAMES, SS_TIER_NAME)
    by_eye = [int(v) for v in prim.sum(axis=(1, 2))]
    total = sum(by_eye)
    by_tier = {name: int(prim[:, i].sum()) for i, name in enumerate(names)}
    by_channel: dict[str, int]
    if info.mode == "conventional" or not info.sampled:
        by_tier = {"1x1": by_tier["1x1"]}
    if info.chroma in ("rgb", "resample") and info.mode != "conventional":
        # resample: g = the traced green rays, r / b = the guard band's own rays
        by_channel = {c: int(prim[:, :, i].sum()) for i, c in enumerate("rgb")}
    else:
        by_channel = {"rgb": total}
    rays: RayCounts = {
        "primary": total,
        "primary_by_eye": by_eye,
        "primary_by_tier": by_tier,
        "primary_by_channel": by_channel,
        "shadow": int(counts[:, CTR_SHADOW].sum()),
        "reflection": int(counts[:, CTR_REFLECTION].sum()),
    }
    return FrameStats(
        rays=rays,
        pixels_reconstructed=int(counts[:, CTR_RECONSTRUCTED].sum()),
        gpu_ms=gpu_ms,
        wall_ms=wall_ms,
        holes=int(counts[:, CTR_HOLES].sum()),
        frame=info.frame,
        mode=info.mode,
        chroma=info.chroma,
        fov=info.fov,
        scale=info.scale,
    )
